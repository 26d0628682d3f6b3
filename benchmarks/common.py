"""Shared benchmark helpers: device description, parallel ahead-of-time compilation, timing.

Method (see the device notes): compile first (here in parallel threads, since XLA compiles one
program per thread and the GPU hosts have many cores), warm up once, block until ready, repeat and
take the median.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax


def device_info() -> dict[str, Any]:
    dev = jax.devices()[0]
    info = {
        "platform": dev.platform,
        "device": getattr(dev, "device_kind", str(dev)),
        "num_devices": jax.device_count(),
        "jax": jax.__version__,
        "host": platform.node(),
        "date": datetime.date.today().isoformat(),
        # what envs made by name step (relayjax.physics): $RELAYJAX_PHYSICS, else jax
        "physics": os.environ.get("RELAYJAX_PHYSICS") or "jax",
    }
    try:
        import mujoco

        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    if dev.platform == "gpu":
        try:
            out = subprocess.run(
                ["nvidia-smi", "--query-gpu=name,driver_version", "--format=csv,noheader"],
                capture_output=True,
                text=True,
                timeout=20,
            ).stdout.strip()
            info["nvidia_smi"] = out
        except (OSError, subprocess.SubprocessError):
            pass
    return info


def compile_all(jobs: dict[str, tuple[Callable, Sequence[Any]]], workers: int | None = None):
    """AOT-compile {name: (jitted_fn, args)} in parallel; returns {name: (compiled, secs)}."""
    workers = workers or min(len(jobs), max(1, (os.cpu_count() or 2) - 1))

    def one(item):
        name, (fn, args) = item
        t = time.perf_counter()
        compiled = fn.lower(*args).compile()
        return name, (compiled, time.perf_counter() - t)

    with ThreadPoolExecutor(max_workers=workers) as pool:
        return dict(pool.map(one, jobs.items()))


def time_fn(fn: Callable[[], Any], repeats: int = 3, warmup: int = 1) -> dict[str, float]:
    """Median / min / max wall seconds of fn() (which must return device arrays)."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times)}


def time_population(pop: Any, repeats: int) -> dict[str, float]:
    """Steady-state timing of a `relayjax.train.build_population` program: warm-up chunks (the
    first compiles) until the replay is past `learning_starts` where the agent has one, so that
    every timed vectorised step updates; then the median of `repeats` chunks.

    Returns chunk_s (median), steps_per_s over the whole population, steps_per_s_per_seed,
    warmup_chunks, warmup_s (compile included) and compile_s (first chunk minus the median)."""
    state = jax.block_until_ready(pop.init(pop.keys))
    seeds = len(pop.keys)
    per_chunk = pop.cfg.num_envs * pop.cfg.chunk_iters
    warmup = 1 + -(-int(getattr(pop.cfg, "learning_starts", 0)) // per_chunk)
    times = []
    for _ in range(warmup + repeats):
        t = time.perf_counter()
        state, m = pop.chunk(state)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    warm_times, times = times[:warmup], times[warmup:]
    med = statistics.median(times)
    return {
        "chunk_s": med,
        "steps_per_s": seeds * per_chunk / med,
        "steps_per_s_per_seed": per_chunk / med,
        "warmup_chunks": warmup,
        "warmup_s": sum(warm_times),
        "compile_s": warm_times[0] - med,
    }


def previous_payload(out: str | None, info: dict[str, Any]) -> dict[str, Any]:
    """What an earlier call wrote to `out` on the same kind of device (so that a run cut short
    goes on where it stopped), {} where there is none; another device's is refused."""
    if not out or not Path(out).is_file():
        return {}
    old = json.loads(Path(out).read_text())
    if old.get("device") != info["device"]:
        raise ValueError(
            f"{out} holds rows measured on {old.get('device')}, not {info['device']}: "
            "give another --out"
        )
    return old


def write_json(path: str | None, payload: dict[str, Any]) -> None:
    if not path:
        return
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(payload, indent=2, default=float))


def print_table(rows: list[dict[str, Any]], cols: Sequence[str]) -> None:
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:,.3g}" if abs(v) < 1000 else f"{v:,.0f}"
        return str(v)

    cells = [[fmt(r.get(c, "")) for c in cols] for r in rows]
    widths = [max([len(c), *(len(x[i]) for x in cells)]) for i, c in enumerate(cols)]
    print(" | ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)))
    print("-+-".join("-" * w for w in widths))
    for x in cells:
        print(" | ".join(v.ljust(w) for v, w in zip(x, widths, strict=True)))
