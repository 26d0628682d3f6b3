"""The quick start: train SAC and SAC+STA briefly on Hopper, then relay-evaluate them.

    python -m relayjax.quickstart --out runs/quickstart          # (what `make quickstart` runs)

CPU-sized: a few minutes on two cores. The agents are far from converged at this budget, so the
numbers show the pipeline working, not the paper's findings; `--steps` and `--seeds` scale it up
(and on a GPU, `--preset default`).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from relayjax import compile_cache, relay_matrix, train
from relayjax.relay import Protocol


def main(argv: Sequence[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", default="runs/quickstart", help="everything is written under here")
    p.add_argument("--env", default="hopper")
    p.add_argument("--seeds", type=int, default=2, help="agents per method")
    p.add_argument("--steps", type=int, default=20_000, help="env steps per agent")
    p.add_argument("--preset", default="cpu", help="config preset of relayjax.train")
    p.add_argument("--episodes", type=int, default=8, help="M: stranger episodes")
    p.add_argument("--horizon", type=int, default=300, help="T: steps per stranger episode")
    p.add_argument("--length", type=int, default=100, help="L: steps after the take-over")
    compile_cache.add_argument(p)
    args = p.parse_args(argv)
    compile_cache.enable(args.compile_cache)

    out = Path(args.out)
    t0 = time.perf_counter()
    runs = []
    for name, source in (("sac", {}), ("sta", {"sta": True})):
        run = out / "runs" / name
        if (run / train.RUN_FILE).exists():
            print(f"[quickstart] {run} exists; continuing it", file=sys.stderr)
            train.resume(run)
        else:
            print(f"[quickstart] training {name}: {args.seeds} seeds x {args.steps} steps")
            train.train(
                args.env,
                "sac",
                seeds=args.seeds,
                steps=args.steps,
                out=run,
                preset=args.preset,
                source_args=source,
            )
        runs.append(run)

    protocol = Protocol(
        episodes=args.episodes,
        horizon=args.horizon,
        length=args.length,
        lengths=tuple(x for x in (25, 50, 100, 200, 500) if x <= args.length),
        states_per_episode=5,
    )
    print("[quickstart] relay evaluation between every pair of agents")
    # rows / columns by `method`: "sac" and "sta" (both SAC, trained with different resets)
    result = relay_matrix.relay_matrix(runs, out / "relay", protocol)
    print(result.failure.markdown())
    print(f"[quickstart] done in {time.perf_counter() - t0:.0f} s; results under {out}/")
    return out


if __name__ == "__main__":
    main()
