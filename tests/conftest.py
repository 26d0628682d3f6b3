"""Shared test set-up: JAX's persistent compilation cache (MJX compiles slowly on a CPU) and
module-scoped environments so compiled functions are reused across tests."""

import contextlib
import gc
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
# one program): `cheap_compiles()` (or a file's `cheap_compile` mark) for every program compiled
# inside it, the library's own jits too; `CHEAP_XLA_FLAGS` for a child process (the notebooks).
# Not suite-wide: run-heavy tests (learning a task, long rollouts) then take several times longer.
CHEAP_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
CHEAP_XLA_FLAGS = " ".join(f"--{k}={str(v).lower()}" for k, v in CHEAP_COMPILE.items())


@contextlib.contextmanager
def cheap_compiles():
    """Compile every program inside with CHEAP_COMPILE: jax's `jax_disable_most_optimizations`
    sets exactly those two XLA options, and jax reads it at each compile (and keys its
    persistent cache on it). RELAYJAX_TEST_OPTIMIZE=1 turns it off (to compare timings)."""
    if os.environ.get("RELAYJAX_TEST_OPTIMIZE"):
        yield
        return
    saved = jax.config.values["jax_disable_most_optimizations"]
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", saved)


def _cheap_if_marked(node):
    if node.get_closest_marker("cheap_compile"):
        with cheap_compiles():
            yield
    else:
        yield


@pytest.fixture(scope="module", autouse=True)
def _cheap_compile_module(request):
    # a module marked `pytestmark = pytest.mark.cheap_compile`: its module-scoped fixtures too
    # (autouse fixtures are set up before the others of their scope)
    yield from _cheap_if_marked(request.node)


@pytest.fixture(autouse=True)
def _cheap_compile_test(request):
    yield from _cheap_if_marked(request.node)


@pytest.fixture(scope="module", autouse=True)
def _free_compiled_programs():
    # A worker lives through dozens of files; without this it keeps every program it ever
    # compiled (several GB by the end of the suite, where XLA's CPU compiler has crashed). A
    # later file that needs one again reads it from the persistent cache above.
    yield
    jax.clear_caches()
    gc.collect()


@pytest.fixture(scope="session")
def hopper():
    from relayjax.envs import make_env

    return make_env("hopper")


@pytest.fixture(scope="session")
def pendulum():
    from relayjax.envs import make_env

    return make_env("inverted_pendulum")


# The slowest files first (seconds per file in a full cold-cache run on the 2-core CPU,
# 2026-12-24, slow tests included), so that pytest-xdist's --dist loadfile does not leave one
# worker alone with a long file at the end. Files not listed follow in their usual order.
_SLOW_FIRST = (
    "test_external.py",  # ~500 s
    "test_search.py",  # ~385 s
    "test_study.py",  # ~340 s
    "test_train_cli.py",  # ~250 s
    "test_sta.py",  # ~230 s
    "test_sharding.py",  # ~220 s
    "test_notebooks.py",  # ~210 s
    "test_sappo.py",  # ~205 s
    "test_envs.py",  # ~200 s
    "test_fused.py",  # ~190 s
    "test_atla.py",  # ~180 s
    "test_sac.py",  # ~175 s
    "test_ppo.py",  # ~175 s
    "test_evaluate.py",  # ~165 s
    "test_resets.py",  # ~155 s
    "test_td3.py",  # ~150 s
    "test_zoo.py",  # ~135 s
    "test_relay.py",  # ~120 s
    "test_bad_inputs.py",  # ~110 s
    "test_health.py",  # ~100 s
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
