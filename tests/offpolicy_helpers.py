"""Checks shared by the SAC and TD3 tests (imported from tests/, which pytest puts on sys.path)."""

import numpy as np

from relayjax.train import read_metrics


def assert_learned(run_dir, random_steps: int, seeds=(0, 1)) -> None:
    """Each seed's final deterministic return >> the return of uniform random actions (the
    warm-up chunks of the same run) and >> its own untrained policy (the evaluation at step 0)."""
    rows = read_metrics(run_dir)
    for s in seeds:
        mine = [r for r in rows if r["seed"] == s]
        warm = [r["return"] for r in mine if r.get("return") and r["step"] <= random_steps]
        evals = [r for r in mine if r.get("eval_return") is not None]
        assert warm and len(evals) >= 2, (s, len(warm), len(evals))
        random_return = float(np.mean(warm))
        first, last = evals[0]["eval_return"], evals[-1]["eval_return"]
        assert last > 10 * random_return, (s, random_return, last)
        assert last > 5 * first, (s, first, last)
