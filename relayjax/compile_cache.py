"""JAX's persistent compilation cache for the command-line tools.

MJX programs take tens of seconds to compile (a relay evaluation program: ~20 s on a 2-core CPU,
~25 s on an H100), and a relay matrix, an analysis or a resumed training run compiles the same
programs as the run before it. Every CLI takes `--compile-cache DIR` (default
`$RELAYJAX_JAX_CACHE`, else `~/.cache/relayjax/jax`; `none` turns it off) and stores there every
program that took at least a second to compile. A cache set up earlier in the process (by the
caller, or by the test suite's conftest) is left as it is.

The cache can move: its entries are keyed on the program alone, so a cache copied to another
path or machine (carried between GPU calls, packed into a study's bundle) serves what it holds,
on the same kind of device and software. JAX, left to itself, also turns on XLA's per-fusion
autotuning cache in a subdirectory and keys every entry on that subdirectory's path, so that a
cache anywhere but where it was written misses every program; `enable` turns that sub-cache
off. The executables keep the autotuning they were compiled with; only a program compiled
afresh autotunes again.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
from jax import monitoring

ENV_VAR = "RELAYJAX_JAX_CACHE"
MIN_COMPILE_SECONDS = 1.0  # cheaper programs are not worth a disk read


def default_dir() -> str:
    return os.environ.get(ENV_VAR, str(Path.home() / ".cache/relayjax/jax"))


def add_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """Add `--compile-cache DIR` to a CLI's parser (or one of its argument groups)."""
    parser.add_argument(
        "--compile-cache",
        default=default_dir(),
        metavar="DIR",
        help=f"JAX persistent compilation cache directory, 'none' to disable (default "
        f"${ENV_VAR} or ~/.cache/relayjax/jax); MJX compiles slowly, so reruns start much "
        "faster with it",
    )


def current_dir() -> Path | None:
    """The cache directory this process uses; None while the cache is off."""
    d = jax.config.jax_compilation_cache_dir
    return Path(d) if d else None


def enable(path: str | os.PathLike) -> bool:
    """Turn the persistent cache on at `path` ('none': leave it off). Returns whether this call
    turned it on (False when disabled or when a cache directory was already configured)."""
    if str(path).lower() == "none" or jax.config.jax_compilation_cache_dir:
        return False
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    # no XLA sub-caches: their paths would go into every entry's key (see the module docstring)
    jax.config.update("jax_persistent_cache_enable_xla_caches", "none")
    return True


# JAX's monitoring events for the persistent cache (jax._src.compiler / compilation_cache): a
# compile that consulted the cache, a program loaded from it, a program compiled and written
_EVENTS = {
    "/jax/compilation_cache/compile_requests_use_cache": "requests",
    "/jax/compilation_cache/cache_hits": "hits",
    "/jax/compilation_cache/cache_misses": "writes",
}
_SAVED_EVENT = "/jax/compilation_cache/compile_time_saved_sec"


@dataclasses.dataclass
class CacheUse:
    """What the persistent cache did while `counting` was open."""

    requests: int = 0  # compiles that consulted the cache
    hits: int = 0  # programs loaded from it instead of compiled
    writes: int = 0  # programs compiled and written (those under MIN_COMPILE_SECONDS are not)
    saved_s: float = 0.0  # compile seconds the hits saved, as JAX estimates them

    def summary(self) -> str:
        return (
            f"compile cache: {self.hits} of {self.requests} programs loaded from it (about "
            f"{self.saved_s:.0f} s of compiling saved), {self.requests - self.hits} compiled, "
            f"{self.writes} of them written"
        )


@contextlib.contextmanager
def counting() -> Iterator[CacheUse]:
    """Count the persistent cache's hits and writes in this process while the block runs (a
    CLI prints `summary()` at its end: whether a carried cache served a fresh machine is
    otherwise invisible). Programs compiled in child processes are not counted."""
    use = CacheUse()

    def on_event(event: str, **_: Any) -> None:
        field = _EVENTS.get(event)
        if field is not None:
            setattr(use, field, getattr(use, field) + 1)

    def on_duration(event: str, duration_secs: float, **_: Any) -> None:
        if event == _SAVED_EVENT:
            use.saved_s += duration_secs

    monitoring.register_event_listener(on_event)
    monitoring.register_event_duration_secs_listener(on_duration)
    try:
        yield use
    finally:
        monitoring.unregister_event_listener(on_event)
        monitoring.unregister_event_duration_listener(on_duration)
