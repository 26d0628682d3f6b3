"""A workaround for a deadlock of jaxlib 0.10's CPU backend in batched LAPACK calls.

The hang: jaxlib 0.10's LAPACK kernels (here `potrf`, the batched Cholesky behind MJX's
`cho_factor` in its Newton solver and mass-matrix factorisation) split their batch over XLA's
intra-op thread pool and wait for the pieces (`ParallelBatchMap`). The wait happens on whichever
thread runs the kernel, often a worker of that same pool. When as many independent Cholesky
calls run at once as the pool has threads (two on a 2-core machine), every worker waits for
pieces that no thread is left to run, and the process stops at 0% CPU for good. XLA's
concurrency-optimised instruction scheduler is what puts independent calls side by side; with it
off, the thunk graph orders them and the hang goes away. Measured on the 2-core CPU VM
(2026-12-17):

- the Walker2d zoo's states (six agents, two architectures, L = 500, one CPU device) hung at
  the same point in three runs out of three (one of them with
  `--xla_cpu_multi_thread_eigen=false`, the workaround others report for this pool); with the
  scheduler off the run finished (588 s) and wrote the same six state files, byte for byte, as
  a run that avoided the hang with a 3-thread pool (606 s). `tests/test_xla_cpu.py` pins a
  20-line program that hangs the same way;
- relay evaluation of the Hopper zoo (30 pairs, 2 CPU devices) took 40 s with the scheduler off
  and 40-41 s with it on, with the same matrix. Making the pool larger than the machine
  (PJRT_NPROC) avoids the hang too, but cost 17% (3 threads on 2 cores) to 45% (8 threads).
- a 20k-step SAC run on Hopper (`--preset cpu`) took 32.1 s with the scheduler off and 32.5 s
  with it on, and reached the same evaluation return to the last digit.

The same wait hangs across devices, which the scheduler cannot order: with the CPU split into D jax
devices (`relayjax.sharding.use_cpu_cores`, one per core by default), each device's program runs on
a worker of the one shared pool, and D devices factorising at once fill a D-thread pool with
waiters. The Walker2d zoo's relay matrix (2 CPU devices, 2 cores) stopped that way at 0% CPU for 30
min on 2026-12-18, with both pool workers in `ParallelBatchMap`; a 2-device sharded Cholesky
(`tests/test_xla_cpu.py`) hung within a second on a 2-thread pool (after 42 calls at most, in six
runs with both cores busy) and made 300 calls in 5 s on a 3-thread one. `widen_pool(D)` makes the
pool D + 1 threads (PJRT_NPROC) where it would have D or fewer, so one worker is always left to run
the pieces. The spare thread costs a little: the Hopper zoo's relay command (README, 2 CPU devices)
took 23.9 and 24.0 s with it and 22.7 and 20.0 s without, with the same matrix.

`apply()` adds `--xla_cpu_enable_concurrency_optimized_scheduler=false` to `XLA_FLAGS`, once, at
`import relayjax`, before anything starts jax's backends (XLA reads the variable then). It does
nothing where the variable already names that flag (set it to `true` to opt out), nor on other
jaxlib versions (jaxlib 0.11 is reported to run the batch inline; the flag is only known to
exist in the versions we test). GPUs are not affected either way: the flag is a CPU one.
"""

from __future__ import annotations

import importlib.metadata
import os
import warnings
from collections.abc import MutableMapping

FLAG = "xla_cpu_enable_concurrency_optimized_scheduler"
AFFECTED = ("0.10.",)  # jaxlib version prefixes with the hang


def needs_workaround(jaxlib_version: str | None = None) -> bool:
    """Whether this jaxlib (default: the installed one) has the pool hang."""
    if jaxlib_version is None:
        try:
            jaxlib_version = importlib.metadata.version("jaxlib")
        except importlib.metadata.PackageNotFoundError:
            return False
    return jaxlib_version.startswith(AFFECTED)


def with_flag(xla_flags: str) -> str:
    """`xla_flags` (an XLA_FLAGS value) with the scheduler turned off, unless it sets FLAG."""
    if FLAG in xla_flags:
        return xla_flags
    return f"{xla_flags} --{FLAG}=false".strip()


def apply(environ: MutableMapping[str, str] | None = None) -> bool:
    """Turn the scheduler off in `environ` (default `os.environ`) where the hang can happen.
    Returns whether XLA_FLAGS changed. Warns if jax's backends have started already, when the
    change comes too late for this process."""
    environ = os.environ if environ is None else environ
    if not needs_workaround():
        return False
    old = environ.get("XLA_FLAGS", "")
    new = with_flag(old)
    if new == old:
        return False
    environ["XLA_FLAGS"] = new
    from jax._src import xla_bridge  # jax itself does not start backends on import

    if environ is os.environ and xla_bridge.backends_are_initialized():
        warnings.warn(
            "relayjax was imported after jax started its backends, so XLA may not see "
            f"--{FLAG}=false (relayjax.xla_cpu: it avoids a hang of jaxlib 0.10 on CPUs); "
            "import relayjax first, or put the flag in XLA_FLAGS yourself",
            stacklevel=3,
        )
    return True


def widen_pool(devices: int, environ: MutableMapping[str, str] | None = None) -> bool:
    """Give XLA's CPU pool a thread more than `devices` CPU devices where it would have no spare
    one (PJRT_NPROC in `environ`, default `os.environ`; XLA sizes the pool from it, else from
    the cores this process may use). Must run before jax starts its backends. Does nothing with
    one device, where PJRT_NPROC is set already (the user's choice), or on jaxlib versions
    without the hang. Returns whether it set PJRT_NPROC."""
    environ = os.environ if environ is None else environ
    if devices < 2 or "PJRT_NPROC" in environ or cores() > devices or not needs_workaround():
        return False
    environ["PJRT_NPROC"] = str(devices + 1)
    return True


def cores() -> int:
    """The cores this process may use (a container's share, say), which XLA's pool defaults to."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1
