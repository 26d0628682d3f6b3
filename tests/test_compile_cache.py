"""The persistent compilation cache shared by every CLI (relayjax.compile_cache)."""

import importlib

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
    saved = (
        jax.config.jax_compilation_cache_dir,
        jax.config.jax_persistent_cache_min_compile_time_secs,
    )
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        yield
    finally:
        jax.config.update("jax_compilation_cache_dir", saved[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", saved[1])


def test_enable_sets_the_directory(no_cache, tmp_path):
    assert compile_cache.enable(tmp_path / "c")
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
    assert (
        jax.config.jax_persistent_cache_min_compile_time_secs == compile_cache.MIN_COMPILE_SECONDS
    )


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
