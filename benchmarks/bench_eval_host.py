"""Training's evaluations on the host CPU (`--eval-on-host on`) against on the device (`off`).

    python benchmarks/bench_eval_host.py --env walker2d --steps 300000 --out $OUT/eval_host.json
    python benchmarks/bench_eval_host.py --quick --out /tmp/eval_host_quick.json   # CPU smoke test

An evaluation plays 16 episodes of up to 1000 steps per seed from d0: 1000 sequential MJX
steps of a small batch, latency-bound on a GPU. For each mode this runs `python -m
relayjax.train` (the same config and seeds, one after the other, after a warm-up run that put
every program in a shared compile cache) and reads its metrics.jsonl: the wall time from its
first to its last training chunk (evaluations included, compilation and start-up left out) and
the env steps between them. "speedup" is on's env steps/s over off's. The evaluations' returns
of both are reported too: the same policies at the same steps (training does not depend on
where the evaluations play), evaluated on two backends, so they agree up to rounding where the
devices differ.

Size it for the host: an on-host run waits for each evaluation that is still playing when the
next falls due. On an H200's host (2026-12-23) one took 82 s of MJX on its CPU, against 15 s on
the card and ~50 s of training between two of a 2M-step run's evaluations, so `--steps 200000`
with 6 evaluations was killed at a 600 s call's limit before it printed a figure, and the
feature is off by default (docs/results.md).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_jobs import seed_evaluations, steady_rate, train_cmd, train_parser  # noqa: E402
from common import device_info, print_table, write_json  # noqa: E402

SCRIPT = "benchmarks/bench_eval_host.py"


def timed_run(a: argparse.Namespace, out: Path, mode: str, steps: float) -> dict[str, Any]:
    cmd = [*train_cmd(a, out, a.seed, steps), "--evals", str(a.evals), "--eval-on-host", mode]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    t0 = time.monotonic()
    with open(out.with_suffix(".log"), "w") as log:
        subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=log)
    total = time.monotonic() - t0
    rate = steady_rate(out, a.seeds)  # training chunks only: on-host evaluations have no wall_s
    evals = seed_evaluations(out, a.seed)
    return {
        "eval_on_host": mode,
        "steps_per_s": rate["steps_per_s"],
        "span_s": rate["span_s"],
        "process_s": total,
        "evals_seed0": evals,
    }


def main(argv: list[str] | None = None) -> int:
    p = train_parser(__doc__.split("\n")[0], env="walker2d")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--evals", type=int, default=6, help="evaluations per run")
    a = p.parse_args(argv)
    if a.quick:
        a.env, a.preset, a.seeds, a.steps, a.evals = "hopper", "tiny", 2, 4_000, 4
    os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"  # before device_info starts a backend
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        a.compile_cache = a.compile_cache or str(root / "cache")
        info = device_info()
        print(f"device: {info['device']} ({info['platform']}); {a.env} {a.algo} x{a.seeds}")
        # both modes' programs into the cache (the host's CPU programs too), then timed runs
        for mode in ("off", "on"):
            timed_run(a, root / f"warmup_{mode}", mode, a.steps / 10)
        rows = [timed_run(a, root / f"run_{mode}", mode, a.steps) for mode in ("off", "on")]
    off = rows[0]["steps_per_s"]
    for r in rows:
        r["speedup"] = r["steps_per_s"] / off
    print_table(rows, ["eval_on_host", "steps_per_s", "speedup", "span_s", "process_s"])
    for r in rows:
        print(f"evaluations ({r['eval_on_host']}), seed {a.seed}: {r['evals_seed0']}")
    write_json(
        a.out,
        {
            "device": info,
            "command": " ".join(["python", SCRIPT, *(argv or sys.argv[1:])]),
            "settings": {
                k: getattr(a, k)
                for k in ("env", "algo", "preset", "seeds", "steps", "evals", "set")
            },
            "rows": rows,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
