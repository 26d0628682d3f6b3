"""study.md: the stage table."""

from __future__ import annotations

from pathlib import Path

from relayjax.train import RUN_FILE


def run_progress(run_dir: Path) -> tuple[int, int] | None:
    """(env steps its slowest seed has logged, the run's steps) of the training run in
    `run_dir`; None where no run started there (or for a stage that is not a run)."""
    from relayjax import train

    if not (run_dir / RUN_FILE).is_file():
        return None
    last: dict[int, int] = {}
    logged = (run_dir / train.METRICS_FILE).is_file()
    for r in train.read_metrics(run_dir) if logged else []:
        if r.get("step") is not None:
            last[int(r["seed"])] = max(last.get(int(r["seed"]), 0), int(r["step"]))
    return (min(last.values()) if last else 0), int(train.load_spec(run_dir).steps)


def progress_cell(steps: tuple[int, int] | None) -> str:
    """'done of total' while a run trains; its steps alone once there (whole chunks overshoot)."""
    if steps is None:
        return ""
    return f"{steps[0]:,}" if steps[0] >= steps[1] else f"{steps[0]:,} of {steps[1]:,}"
