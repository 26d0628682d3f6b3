"""The physics choice behind the env layer: MJX's JAX implementation or MuJoCo Warp.

The Warp tests run where warp-lang is installed (`pip install 'relayjax[warp]'`; Warp runs on a
CPU too); without it they are skipped and the error tests check what a user is told."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import physics
from relayjax.envs import make_env, snapshot

needs_warp = pytest.mark.skipif(not physics.warp_installed(), reason="warp-lang not installed")


def test_resolve_takes_the_argument_then_the_environment(monkeypatch):
    monkeypatch.delenv(physics.ENV_VAR, raising=False)
    assert physics.resolve(None) == "jax"
    assert physics.resolve("jax") == "jax"
    monkeypatch.setenv(physics.ENV_VAR, "jax")
    assert physics.resolve(None) == "jax"


def test_bad_physics_names_the_value_and_the_choices(monkeypatch):
    with pytest.raises(ValueError, match=r"physics must be one of jax, warp, got 'mjx'"):
        physics.resolve("mjx")
    monkeypatch.setenv(physics.ENV_VAR, "gpu")
    with pytest.raises(ValueError, match=r"\$RELAYJAX_PHYSICS must be one of jax, warp"):
        make_env("hopper")


def test_warp_without_warp_lang_says_how_to_install(monkeypatch):
    monkeypatch.setattr(physics, "warp_installed", lambda: False)
    with pytest.raises(ImportError, match=r"pip install 'relayjax\[warp\]'"):
        make_env("hopper", physics="warp")


def test_bad_capacity_is_refused(monkeypatch):
    with pytest.raises(ValueError, match="worlds must be >= 1, got 0"):
        physics.resolve_worlds(0)
    monkeypatch.setenv(physics.WORLDS_VAR, "many")
    with pytest.raises(ValueError, match=r"\$RELAYJAX_WARP_WORLDS must be a whole number"):
        physics.resolve_worlds(None)
    monkeypatch.setenv(physics.WORLDS_VAR, "64")
    assert physics.resolve_worlds(None) == 64


def test_the_jax_env_is_unchanged_by_the_option(monkeypatch):
    monkeypatch.delenv(physics.ENV_VAR, raising=False)
    env = make_env("hopper")
    assert (env.physics, env.worlds, env.warp_template) == ("jax", 0, None)
    assert env == make_env("hopper", physics="jax")


def _rollout(env, n: int, steps: int, snap_at: int):
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    acts = jax.random.uniform(
        jax.random.PRNGKey(1), (steps, n, env.action_size), minval=-1.0, maxval=1.0
    )
    s = reset(keys)
    obs, snap = [], None
    for i in range(steps):
        s, _ = step(s, acts[i])
        obs.append(np.asarray(s.obs))
        if i == snap_at:
            snap = jax.vmap(snapshot)(s, jnp.full((n,), i + 1))
    return obs, snap, acts, step, s


@needs_warp
def test_warp_env_replays_a_restored_snapshot_bit_for_bit():
    env = make_env("hopper", physics="warp", worlds=64)
    assert env.physics == "warp" and env.worlds == 64 and env != make_env("hopper")
    obs, snap, acts, step, last = _rollout(env, n=4, steps=24, snap_at=7)
    restored = jax.jit(jax.vmap(env.restore))(snap)
    np.testing.assert_array_equal(np.asarray(restored.obs), obs[7])
    for i in range(8, 24):
        restored, _ = step(restored, acts[i])
        np.testing.assert_array_equal(np.asarray(restored.obs), obs[i])
    assert not bool(physics.overflowed(last))


@needs_warp
def test_warp_and_jax_integrate_the_same_hopper():
    """brax's Hopper runs MuJoCo's default solver to convergence, so the two implementations
    agree to float32 rounding for a few env steps (chaos separates them later)."""
    ours = _rollout(make_env("hopper", physics="warp", worlds=64), n=4, steps=5, snap_at=0)[0]
    ref = _rollout(make_env("hopper", physics="jax"), n=4, steps=5, snap_at=0)[0]
    for a, b in zip(ours, ref, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-4)


def test_a_run_records_its_physics_and_older_runs_read_as_jax(monkeypatch):
    from relayjax.train.spec import RunSpec, make_spec

    monkeypatch.delenv(physics.ENV_VAR, raising=False)
    spec = make_spec("hopper", "sac", preset="tiny", steps=1000)
    assert spec.physics == "jax" and spec.to_json()["physics"] == "jax"
    old = spec.to_json()
    del old["physics"]  # a run.json written before the option
    assert RunSpec.from_json(old) == spec
    with pytest.raises(ValueError, match="--physics must be one of jax, warp, got 'mjx'"):
        dataclasses.replace(spec, physics="mjx")
    monkeypatch.setattr(physics, "warp_installed", lambda: False)
    with pytest.raises(ImportError, match="relayjax\\[warp\\]"):
        make_spec("hopper", "sac", preset="tiny", steps=1000, physics="warp")


def test_gradient_search_refuses_warp_physics():
    from relayjax import search

    # the check comes before any physics, so an env merely labelled warp shows it
    env = dataclasses.replace(make_env("hopper"), physics="warp")
    with pytest.raises(ValueError, match="method grad differentiates through MJX's JAX physics"):
        search.search(env, None, None, None, search.SearchConfig(method="grad"))


@needs_warp
def test_a_call_beyond_the_warp_capacity_is_flagged():
    env = make_env("hopper", physics="warp", worlds=1)  # contact room for one world
    n = 64
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    step = jax.jit(jax.vmap(env.step))
    for _ in range(30):  # until the hoppers' feet touch the floor
        s, _ = step(s, jnp.zeros((n, env.action_size)))
    assert bool(physics.overflowed(s))


def test_relay_pair_results_are_cached_per_physics():
    from relayjax.relay.protocol import Protocol

    p = Protocol()
    # results from before the option keep their names; a pair played on Warp gets its own
    assert p.pairs_digest("hopper", "jax") == p.pairs_digest("hopper")
    assert p.pairs_digest("hopper", "warp") != p.pairs_digest("hopper")
