"""One training run of the study, in this process or in a process of its own."""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from relayjax import compile_cache
from relayjax.analysis import ablations
from relayjax.study.budget import BudgetReached, Clock


def train_run(
    run_dir: Path,
    kwargs: dict[str, Any],
    progress: bool,
    callback: Callable[[dict[str, Any]], None] | None,
) -> Path:
    """Train (or resume) the run in `run_dir` with train.train's `kwargs`."""
    from relayjax import train

    return ablations.train_once(
        train.train,
        run_dir,
        **kwargs,
        progress=progress,
        tensorboard=False,
        callback=callback,
    )


def train_job(job: dict[str, Any]) -> str:
    """One training run of `Study._train_side_by_side`, in a process of its own: 'done', or
    'budget: ...' once it stopped at a checkpoint for the budget. A line of progress every
    job['report_s'] seconds."""
    if job["compile_cache"]:
        compile_cache.enable(job["compile_cache"])
    run_dir, name = Path(job["run_dir"]), job["name"]
    clock = Clock(job["budget_s"], job["checkpoint_s"])
    stop = clock.train_callback(run_dir)
    total, last = int(job["kwargs"]["steps"]), {"t": time.monotonic(), "eval": None}

    def callback(info: dict[str, Any]) -> None:
        evals = [r["eval_return"] for r in info["rows"] if r.get("eval_return") is not None]
        if evals:
            last["eval"] = float(np.mean(evals))
        if time.monotonic() - last["t"] >= job["report_s"]:
            last["t"] = time.monotonic()
            ev = "" if last["eval"] is None else f", last eval {last['eval']:.1f}"
            done = int(np.min(info["env_steps"]))
            msg = f"[study] {name}: {done:,} / {total:,} env steps{ev}"
            print(msg, file=sys.stderr, flush=True)
        if stop is not None:
            stop(info)

    try:
        train_run(run_dir, job["kwargs"], False, callback)
    except BudgetReached as e:
        return f"budget: {e}"
    return "done"


def process_pool(workers: int) -> concurrent.futures.Executor:
    # spawn, not fork: a forked child of a process that has started JAX's runtime can hang
    return concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("spawn")
    )
