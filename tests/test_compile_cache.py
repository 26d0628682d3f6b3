"""The persistent compilation cache shared by every CLI (relayjax.compile_cache)."""

import ast
import importlib
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from relayjax import compile_cache

CLIS = (
    "relayjax.train",
    "relayjax.relay_matrix",
    "relayjax.study",
    "relayjax.render",
    "relayjax.analysis.ablations",
    "relayjax.analysis.q_detection",
    "relayjax.analysis.tsne",
)


@pytest.fixture
def no_cache():
    """No cache configured for the duration of a test (conftest turns one on for the suite)."""
    names = (
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs",
        "jax_persistent_cache_enable_xla_caches",
    )
    saved = {n: jax.config.values[n] for n in names}
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        yield
    finally:
        for n, v in saved.items():
            jax.config.update(n, v)


def test_enable_sets_the_directory(no_cache, tmp_path):
    assert compile_cache.enable(tmp_path / "c")
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
    assert (
        jax.config.jax_persistent_cache_min_compile_time_secs == compile_cache.MIN_COMPILE_SECONDS
    )
    assert jax.config.values["jax_persistent_cache_enable_xla_caches"] == "none"


def test_none_leaves_it_off(no_cache):
    assert not compile_cache.enable("None")
    assert not jax.config.jax_compilation_cache_dir


def test_an_earlier_cache_is_kept(no_cache, tmp_path):
    compile_cache.enable(tmp_path / "first")
    assert not compile_cache.enable(tmp_path / "second")
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "first")


def test_default_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(compile_cache.ENV_VAR, str(tmp_path))
    assert compile_cache.default_dir() == str(tmp_path)
    monkeypatch.delenv(compile_cache.ENV_VAR)
    assert compile_cache.default_dir().endswith(".cache/relayjax/jax")


@pytest.mark.parametrize("module", CLIS)
def test_every_cli_takes_the_flag(module):
    parser = importlib.import_module(module).build_parser()
    action = next(a for a in parser._actions if "--compile-cache" in a.option_strings)
    assert action.default == compile_cache.default_dir()


# A child process: turn the cache on at argv[1] as the CLIs do, compile one program, print the
# cache's entries. Every program is cached here (the threshold at 0), so a hit adds no entry.
_CHILD = """
import sys
from pathlib import Path
import jax, jax.numpy as jnp
from relayjax import compile_cache
compile_cache.enable(sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
with compile_cache.counting() as use:
    jax.jit(lambda x: jnp.sin(x) @ x.T + 1.0)(jnp.ones((8, 8))).block_until_ready()
print((use.requests, use.hits, use.writes))
print(sorted(p.name for p in Path(sys.argv[1]).glob("jit_*")))
"""


def _run_child(cache: Path) -> tuple[tuple[int, int, int], list[str]]:
    """(requests, hits, writes) that `counting` saw, and the cache's entries after."""
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(cache)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    counts, entries = out.strip().splitlines()[-2:]
    return ast.literal_eval(counts), ast.literal_eval(entries)


def _entries(cache: Path) -> list[str]:
    return _run_child(cache)[1]


@pytest.mark.slow  # two child processes, ~15 s
def test_a_cache_moved_elsewhere_still_hits(tmp_path):
    """Entries are keyed on the program, not on where the cache sits: a cache packed into a
    study's bundle, or copied to another machine, serves the programs it holds. (JAX's own
    default puts XLA's autotuning cache under the cache directory and keys every entry on that
    path, so a moved cache missed everything.)"""
    first = _entries(tmp_path / "a")
    assert any(e.startswith("jit__lambda-") for e in first)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    assert _entries(tmp_path / "b") == first  # a hit writes no new entry


@pytest.mark.slow  # two child processes, ~15 s
def test_counting_tells_a_hit_from_a_compile(tmp_path):
    """What a CLI prints at its end: a cold cache compiles and writes the program, a warm one
    (here a copy, as a bundle carries it) loads it."""
    (requests, hits, writes), _ = _run_child(tmp_path / "a")
    assert requests >= 1 and hits == 0 and writes >= 1
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    (requests, hits, writes), _ = _run_child(tmp_path / "b")
    assert hits == requests >= 1 and writes == 0
    use = compile_cache.CacheUse(requests=3, hits=2, writes=1, saved_s=41.6)
    assert use.summary() == (
        "compile cache: 2 of 3 programs loaded from it (about 42 s of compiling saved), "
        "1 compiled, 1 of them written"
    )
