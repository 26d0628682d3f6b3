"""Shared test set-up: JAX's persistent compilation cache (MJX compiles slowly on a CPU) and
module-scoped environments so compiled functions are reused across tests."""

import os
from pathlib import Path

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import pytest  # noqa: E402

_CACHE = os.environ.get(
    "RELAYJAX_JAX_CACHE", str(Path(__file__).resolve().parent.parent / ".jax_cache")
)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(scope="session")
def hopper():
    from relayjax.envs import make_env

    return make_env("hopper")


@pytest.fixture(scope="session")
def pendulum():
    from relayjax.envs import make_env

    return make_env("inverted_pendulum")
