"""How the study trains a method: its run's `RunSpec`, where its episodes restart, how
long it should have left to start, one run in this process or in a process of its own, and
what an exported policy sheds once trained."""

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
from relayjax.sources import SMALL_STA_ARGS, SourceSpec
from relayjax.study.budget import STAGE_ESTIMATE_S, BudgetReached, Clock
from relayjax.study.config import SEED_BASE, Method, StudyConfig, algo_overrides, family_of
from relayjax.train import RUN_FILE, RunSpec, is_finished, train_once

# Methods whose critics the study never reads (Q detection takes SAC's, as the paper's Table 2):
# their exported policies lose the critic once trained, before a relay cache names their files,
# which keeps bundles small (a twin-Q critic is 2/3 of a (256, 256) policy file).
CRITICS_UNREAD = ("td3", "sta", "naive")


def run_spec(
    config: StudyConfig, m: Method, source: SourceSpec, log: Callable[[str], None]
) -> RunSpec:
    """The run of method `m` of the (resolved) `config`, its episodes restarting as `source`
    says; a note in `log` where its run was started with other settings, which it keeps."""
    from relayjax import train

    d = config.run_dir(m.name)
    preset = config.presets[m.family]
    spec = train.make_spec(
        config.env,
        m.algo,
        config.seeds,
        config.steps[m.family],
        preset,
        algo_overrides(config.env, preset, m.algo, config.overrides[m.family]),
        source,
        seed=SEED_BASE[m.name],
        eval_steps=200 if preset == "tiny" else None,
        checkpoint_minutes=config.checkpoint_minutes,
        checkpoint_replay=config.checkpoint_replay,
    )
    if (d / RUN_FILE).is_file():
        had = train.load_spec(d)
        if had.steps != spec.steps:
            log(f"note: {d} was started with {had.steps} steps; it keeps them")
        if had.preset != spec.preset:
            log(f"note: {d} was started with preset {had.preset}; it keeps it")
        if dict(had.overrides) != dict(spec.overrides):
            log(f"note: {d} was started with overrides {dict(had.overrides)}; it keeps them")
    return spec


def source_of(config: StudyConfig, m: Method) -> SourceSpec:
    """Where method `m`'s episodes restart among the runs that wait for nothing: STA's pool
    (smaller at the CPU presets), d0 for every population."""
    if m.name != "sta":
        return SourceSpec()
    small = config.presets["off"] in ("tiny", "cpu")
    return SourceSpec.from_dict({"sta": True, **(SMALL_STA_ARGS if small else {})})


def train_estimate(config: StudyConfig, m: Method, stages: dict[str, dict[str, Any]]) -> float:
    """Seconds a training stage should have left before it starts (`stages`: study.json's). An
    off-policy run that cannot carry its replay buffer into the next call (with --bundle) is
    worth starting only where it can finish in this one, if a call can hold it: it is estimated
    by the longest finished off-policy run of this study (the same steps and preset). A run too
    long for any call is split whatever happens, and `Clock.start_needs` starts it in a call's
    tail where that adds no piece."""
    base = STAGE_ESTIMATE_S["train"]
    # (local buffers outlive a call only on a machine still warm: not to be counted on)
    if m.family != "off" or config.checkpoint_replay not in ("never", "local"):
        return base
    if (config.run_dir(m.name) / RUN_FILE).is_file():  # started already: split anyway
        return base
    walls = [
        float(rec.get("wall_s", 0.0))
        for name, rec in stages.items()
        if rec.get("done")
        and name.startswith("train:")
        and family_of(name.removeprefix("train:")) == "off"
    ]
    return max([base, *walls])


def drop_unread_critics(run: Path, method: str, mdir: Path, log: Callable[[str], None]) -> None:
    """Drop the critics of a finished run of a CRITICS_UNREAD method from its exported
    policies, except where a state or pair file in `mdir` (matrix/) already names a policy's
    file hash (rewriting it would orphan that cache)."""
    from relayjax import checkpoint, relay

    if method not in CRITICS_UNREAD or not is_finished(run):
        return
    cached = [p.name for d in ("states", "pairs") for p in (mdir / d).glob("*.npz")]
    n = saved = 0
    for f in sorted((run / "policies").glob("*.policy")):
        key = relay.file_sha256(f)[:16]
        if any(key in name for name in cached):
            continue
        size = f.stat().st_size
        if checkpoint.drop_critic(f):
            n, saved = n + 1, saved + size - f.stat().st_size
    if n:
        log(
            f"{method}: dropped the critics of {n} exported policies ({saved / 2**20:.1f} "
            "MiB; the study reads SAC's only)"
        )


def train_run(
    run_dir: Path,
    spec: RunSpec,
    callback: Callable[[dict[str, Any]], None] | None,
    *,
    progress: bool,
    eval_on_host: bool,
) -> Path:
    """Train (or resume) the run `spec` in `run_dir`, without TensorBoard logs."""
    return train_once(
        run_dir,
        spec,
        progress=progress,
        tensorboard=False,
        callback=callback,
        eval_on_host=eval_on_host,
    )


def train_job(job: dict[str, Any]) -> str:
    """One training run of `Study`'s --jobs, in a process of its own: 'done', or
    'budget: ...' once it stopped at a checkpoint for the budget. A line of progress every
    job['report_s'] seconds."""
    if job["compile_cache"]:
        compile_cache.enable(job["compile_cache"])
    run_dir, name = Path(job["run_dir"]), job["name"]
    clock = Clock(job["budget_s"], job["checkpoint_s"])
    stop = clock.train_callback(run_dir)
    total, last = job["spec"].steps, {"t": time.monotonic(), "eval": None}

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
        train_run(run_dir, job["spec"], callback, progress=False, eval_on_host=job["eval_on_host"])
    except BudgetReached as e:
        return f"budget: {e}"
    return "done"


def process_pool(workers: int) -> concurrent.futures.Executor:
    # spawn, not fork: a forked child of a process that has started JAX's runtime can hang
    return concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("spawn")
    )
