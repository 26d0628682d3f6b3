"""The quick start: train SAC and SAC+STA briefly on Hopper, then relay-evaluate them.

    python -m relayjax.quickstart --out runs/quickstart          # (what `make quickstart` runs)

CPU-sized: a few minutes on two cores. The agents are far from converged at this budget, so the
numbers show the pipeline working, not the paper's findings; `--steps` and `--seeds` scale it up
(and on a GPU, `--preset default`).

On a CPU the two training runs go side by side in two processes (`--jobs`): most of a cold run is
XLA compiling MJX programs, one thread per compile, so two runs keep both cores busy. The relay
evaluation then runs on one jax device per core (`--cpu-devices`), its states split over them.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from relayjax import compile_cache, relay_matrix, sharding, train
from relayjax.relay import Protocol
from relayjax.sources import SMALL_STA_ARGS

# STA at the sizes of a CPU run (sources.SMALL_STA_ARGS): with the paper's it would not restart
# from its pool within the quick start's 20k steps
METHODS = (("sac", {}), ("sta", {"sta": True, **SMALL_STA_ARGS}))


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
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="training runs at once, one process each (default: 2 on a CPU with 2+ cores, else 1)",
    )
    sharding.cpu_devices_argument(p)
    compile_cache.add_argument(p)
    args = p.parse_args(argv)
    compile_cache.enable(args.compile_cache)
    # this process's relay evaluation on every core (the training runs are processes of their own,
    # each with jax's one CPU device: both cores are busy with them already)
    try:
        sharding.use_cpu_cores(args.cpu_devices)
    except ValueError as e:
        raise SystemExit(f"--cpu-devices: {e}") from None

    out = Path(args.out)
    t0 = time.perf_counter()
    jobs = args.jobs if args.jobs is not None else _default_jobs()
    if jobs < 1:
        raise SystemExit(f"--jobs = {jobs}; allowed: an int >= 1")
    try:
        todo = [
            (
                name,
                out / "runs" / name,
                train.make_spec(
                    args.env, "sac", args.seeds, args.steps, args.preset, source_args=source
                ),
            )
            for name, source in METHODS
        ]
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    for name, run, _ in todo:
        what = "continuing it" if (run / train.RUN_FILE).exists() else f"training {name}"
        print(f"[quickstart] {run}: {what} ({args.seeds} seeds x {args.steps} steps)")
    if jobs == 1:
        for _, run, spec in todo:
            _train_one(run, spec)
    else:
        print(f"[quickstart] {len(todo)} training runs in {jobs} processes side by side")
        _train_side_by_side(todo, jobs, args.compile_cache, args.steps)
    runs = [run for _, run, _ in todo]
    print(f"[quickstart] training done after {time.perf_counter() - t0:.0f} s")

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


def _default_jobs() -> int:
    import jax

    # on an accelerator, processes would contend for its memory (jax preallocates most of it)
    return min(len(METHODS), os.cpu_count() or 1) if jax.default_backend() == "cpu" else 1


def _train_one(
    run: Path, spec: train.RunSpec, callback: Callable[[dict[str, Any]], None] | None = None
) -> Path:
    """Train (or continue) one run: with its own progress bar, or reporting to `callback`."""
    progress = callback is None
    if (run / train.RUN_FILE).exists():
        return train.resume(run, progress=progress, callback=callback)
    return train.train_spec(spec, run, progress=progress, callback=callback)


def _train_in_worker(run: Path, spec: train.RunSpec, cache: str, queue: Any) -> Path:
    """A worker process's whole job: one run, its progress sent to the parent's `queue`."""
    compile_cache.enable(cache)  # a spawned process starts with jax's defaults
    name = run.name

    def report(info: dict[str, Any]) -> None:
        rets = [r["return"] for r in info["rows"] if r.get("return") is not None]
        queue.put((name, int(min(info["env_steps"])), sum(rets) / len(rets) if rets else None))

    return _train_one(run, spec, report)


def _train_side_by_side(
    todo: list[tuple[str, Path, train.RunSpec]], jobs: int, cache: str, steps: int
) -> None:
    """The runs in `jobs` spawned processes, with one progress bar per run in this one."""
    from tqdm.auto import tqdm

    ctx = multiprocessing.get_context("spawn")  # fork after jax has started threads can hang
    with ctx.Manager() as manager, ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
        queue = manager.Queue()
        bars = {
            name: tqdm(total=steps, unit="step", unit_scale=True, position=i, desc=name)
            for i, (name, _, _) in enumerate(todo)
        }
        for bar in bars.values():
            bar.set_postfix_str("tracing and compiling")

        def show() -> None:
            while (item := queue.get()) is not None:
                name, done, ret = item
                bar = bars[name]
                bar.update(min(done, steps) - bar.n)
                bar.set_postfix_str(f"ret {ret:.1f}" if ret is not None else "")

        shower = threading.Thread(target=show, daemon=True)
        shower.start()
        try:
            futures = [pool.submit(_train_in_worker, run, s, cache, queue) for _, run, s in todo]
            for f in futures:
                f.result()  # a worker's exception is raised here, with its traceback
        finally:
            queue.put(None)
            shower.join()
            for bar in bars.values():
                bar.close()


if __name__ == "__main__":
    main()
