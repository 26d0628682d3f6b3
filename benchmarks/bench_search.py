"""Searched controllable states against random ones, per test agent and search method (the
results page's "Beyond the paper: searched controllable states").

    python benchmarks/bench_search.py --reference STUDY/runs/sac/policies/sac_s1.policy \\
        --seeds STUDY/matrix/states/sac_s1.*.npz --tests A.policy B.policy \\
        --methods cem grad --max-seeds 500 --length 500 --out results/search.json \\
        --states-out results/search_states

For each test agent and each method, `relayjax.search` looks near the seeds (a stranger's
controllable states; the reference is that stranger) for states where the test agent falls
within L steps and the reference survives them, one state per seed at most. A row reports:

- `suite`: the states found, and the reference's survival on them (its own separate replay,
  as the state file records);
- `replay_failure`: the test agent played again on the suite in a separate evaluation (the
  search's own evaluation saw it fail on each; on a GPU two evaluations are not bitwise equal);
- `random_failure`: the test agent's failure rate on as many of the stranger's random
  controllable states (a seeded sample of the seeds), and `seeds_failure` on all of them;
- `seconds` (compile included; `first_of_method` marks the row that compiled the method's
  programs), `env_steps`, and `found_per_s`.

Each row is written as soon as it is measured, and a second call with the same --out goes on
where the first stopped (rows measured on another device are refused). The suites are written
as state files (`relay.load_states`, `train --init-states`) to --states-out.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_info, previous_payload, print_table, write_json  # noqa: E402

from relayjax import checkpoint, evaluate, relay, search  # noqa: E402
from relayjax.envs import make_env  # noqa: E402


def ci95(failures: int, n: int) -> tuple[float, float]:
    """The 95% Wilson interval of `failures` in `n` (`evaluate.wilson_interval`); nan, nan
    for an empty suite."""
    return evaluate.wilson_interval(failures, n) if n else (math.nan, math.nan)


def random_sample_failure(seed_failed: np.ndarray, n: int, seed: int = 0) -> tuple[int, int]:
    """(failures, states) of `n` of the seeds drawn without replacement (a fixed seed), from
    the test agent's per-seed outcomes `seed_failed` [N] bool."""
    n = min(int(n), len(seed_failed))
    pick = np.random.default_rng(seed).choice(len(seed_failed), size=n, replace=False)
    return int(np.asarray(seed_failed)[pick].sum()), n


def row_of(
    test: str,
    method: str,
    result: search.SearchResult,
    reference_failed: np.ndarray,
    replay_failed: np.ndarray,
) -> dict[str, Any]:
    """A row from one search: its suite, and the reference's [n] and the test agent's [n]
    separate replays of the suite; the test agent's outcomes on the seeds [N] are the
    search's own (`result.seeds_test_failed`)."""
    n = result.found
    seed_failed = result.seeds_test_failed
    ref_fail, rep_fail = int(np.sum(reference_failed)), int(np.sum(replay_failed))
    rand_fail, rand_n = random_sample_failure(seed_failed, n)
    return {
        "test": test,
        "method": method,
        "seeds": int(len(seed_failed)),
        "suite": n,
        "reference_survival": 1 - ref_fail / n if n else math.nan,
        "replay_failure": rep_fail / n if n else math.nan,
        "replay_failure_ci95": ci95(rep_fail, n),
        "random_failure": rand_fail / rand_n if rand_n else math.nan,
        "random_failure_ci95": ci95(rand_fail, rand_n),
        "seeds_failure": float(np.mean(seed_failed)) if len(seed_failed) else math.nan,
        "evaluated": result.evaluated,
        "env_steps": result.env_steps,
        "seconds": result.seconds,
        "found_per_s": n / result.seconds if result.seconds > 0 else math.nan,
    }


def _config(args: argparse.Namespace, method: str) -> search.SearchConfig:
    """The method, and every SearchConfig field this CLI takes (the others: their defaults)."""
    given = {f.name: getattr(args, f.name, None) for f in dataclasses.fields(search.SearchConfig)}
    return search.SearchConfig(**{k: v for k, v in given.items() if v is not None}, method=method)


def measure(args: argparse.Namespace, rows: list[dict], record) -> None:
    ref = checkpoint.load_policy(args.reference)
    env = make_env(str(ref.meta["env"]))
    seeds = search.seed_states(args.seeds, args.max_seeds)
    done = {(r["test"], r["method"]) for r in rows}
    compiled: set[str] = {r["method"] for r in rows}
    for spec in args.tests:
        test = checkpoint.load_policy(spec)
        if test.meta["env"] != ref.meta["env"]:
            raise ValueError(
                f"{spec} is a {test.meta['env']} agent, the reference a {ref.meta['env']} one"
            )
        for method in [m for m in args.methods if (test.name, m) not in done]:
            cfg = _config(args, method)
            tag = f"[{test.name} {method}]"
            log = lambda m, tag=tag: print(f"{tag} {m}", file=sys.stderr)  # noqa: E731
            res = search.search(env, test, ref, seeds, cfg, max_batch=args.max_batch, log=log)
            states = search.to_state_set(env, res, ref, test, cfg)
            t0 = time.perf_counter()
            again = np.zeros((0,), bool)
            if res.found:
                again = relay.relay_evaluate([test], res.states, args.length, env=env)[0]
                again = np.asarray(again.terminated)
            replay_s = time.perf_counter() - t0
            row = row_of(test.name, method, res, states.reference.terminated, again)
            row.update(first_of_method=method not in compiled, replay_s=replay_s)
            compiled.add(method)
            if args.states_out:
                out = Path(args.states_out) / f"{test.name}.{method}.npz"
                relay.save_states(out, states)
                row["states_file"] = str(out)
            record(row)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--reference", required=True, help="the stranger whose states are the seeds")
    p.add_argument("--seeds", nargs="+", required=True, help="its state files or zoo:ENV/AGENT")
    p.add_argument("--tests", nargs="+", required=True, help="the test agents")
    p.add_argument("--methods", nargs="+", default=list(search.METHODS), choices=search.METHODS)
    p.add_argument("--max-seeds", type=int, default=500)
    p.add_argument("--length", type=int, default=500, help="L")
    p.add_argument("--perturb-steps", type=int, default=10, help="k")
    p.add_argument("--epsilon", type=float, default=0.5)
    p.add_argument("--candidates", type=int, default=32)
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--grad-steps", type=int, default=5)
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-batch", type=int, default=8192)
    p.add_argument("--states-out", help="folder for the suites' state files")
    p.add_argument("--out", help="the JSON of rows (a second call goes on from it)")
    return p


COLUMNS = ("test", "method", "seeds", "suite", "reference_survival", "replay_failure")
COLUMNS += ("random_failure", "seeds_failure", "seconds", "found_per_s")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    info = device_info()
    try:
        rows = list(previous_payload(args.out, info).get("rows", []))

        def record(row: dict[str, Any]) -> None:
            rows.append(row)
            print_table([row], COLUMNS)
            write_json(args.out, {**info, "command": " ".join(sys.argv), "rows": rows})

        measure(args, rows, record)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {' '.join(str(e).split())}") from None
    print_table(rows, COLUMNS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
