"""Seeds gone non-finite in a training run: which ones, and what the run says when it stops
for them (--on-nonfinite, relayjax.nonfinite)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from relayjax import checkpoint, nonfinite
from relayjax.train.spec import RunSpec


def nonfinite_seeds(
    rows: list[dict[str, Any]], flags: dict[str, np.ndarray], dropped: dict[str, str]
) -> dict[int, str]:
    """Mark the chunk's `rows` (`nonfinite.mark_rows`) and return {seed: why} for the seeds not
    yet dropped whose losses, gradient norms or parameters (`flags`, [N] each) are not finite."""
    nonfinite.mark_rows(rows)
    broken = {}
    for i, r in enumerate(rows):
        what = nonfinite.problems(r, {k: v[i] for k, v in flags.items()})
        if what and str(r["seed"]) not in dropped:
            broken[r["seed"]] = nonfinite.describe(r["seed"], r["step"], r["chunk"], what)
    return broken


def stop_message(
    run_dir: Path, spec: RunSpec, ckpt: checkpoint.TrainCheckpointer, broken: dict[int, str]
) -> str:
    last = ckpt.latest_step()
    kept = (
        f"the last checkpoint (chunk {last}) is finite and kept"
        if last is not None
        else "no checkpoint was written yet"
    )
    how = (
        f"; resume with --resume {run_dir} --on-nonfinite drop to go on without "
        f"{'it' if len(broken) == 1 else 'them'}"
        if last is not None and len(broken) < spec.seeds
        else ""
    )
    return (
        f"{'; '.join(broken.values())}; the run stopped, nothing exported; {kept}{how} (or "
        "lower the learning rates)"
    )
