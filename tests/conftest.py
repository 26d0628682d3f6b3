"""Shared test set-up: JAX's persistent compilation cache (MJX compiles slowly on a CPU) and
module-scoped environments so compiled functions are reused across tests."""

import functools
import os
from pathlib import Path

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import pytest  # noqa: E402

from relayjax import compile_cache  # noqa: E402

# the CLIs' cache, but in the checkout by default, and small entries too
_CACHE = os.environ.get(
    compile_cache.ENV_VAR, str(Path(__file__).resolve().parent.parent / ".jax_cache")
)
compile_cache.enable(_CACHE)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# XLA's CPU backend without its expensive optimisations, for tests whose time is compiling MJX
# and whose assertions hold whatever the compiler made of the program (logic, or agreement within
# one program): `cheap_jit` per program, `CHEAP_XLA_FLAGS` for a child process (the notebooks).
# Not suite-wide: run-heavy tests (the study's training) then take over 2.5x longer.
CHEAP_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
CHEAP_XLA_FLAGS = " ".join(f"--{k}={str(v).lower()}" for k, v in CHEAP_COMPILE.items())
cheap_jit = functools.partial(jax.jit, compiler_options=CHEAP_COMPILE)


@pytest.fixture(scope="session")
def hopper():
    from relayjax.envs import make_env

    return make_env("hopper")


@pytest.fixture(scope="session")
def pendulum():
    from relayjax.envs import make_env

    return make_env("inverted_pendulum")


# The slowest files first (cold-cache seconds per file on the 2-core CPU, fresh-clone CI of
# 2026-12-17, before the cheap compiles of test_envs / test_resets), so that pytest-xdist's
# --dist loadfile does not leave one worker alone with a long file at the end. Files not listed
# follow in their usual order.
_SLOW_FIRST = (
    "test_study.py",  # ~510 s
    "test_train_cli.py",  # ~470 s
    "test_envs.py",  # ~430 s
    "test_notebooks.py",  # ~365 s
    "test_sta.py",  # ~325 s
    "test_atla.py",  # ~310 s
    "test_sharding.py",  # ~295 s
    "test_ppo.py",  # ~225 s
    "test_resets.py",  # ~210 s
    "test_sappo.py",  # ~195 s
    "test_td3.py",  # ~185 s
    "test_analysis.py",  # ~105 s
    "test_relay.py",  # ~90 s
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
