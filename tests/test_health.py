"""relayjax.health: the margins' table is brax's constructor defaults, and min(margins) <= 0 is
exactly the env's own termination flag along random rollouts."""

from __future__ import annotations

import importlib
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import health
from relayjax.envs import make_env

pytestmark = pytest.mark.cheap_compile


@pytest.mark.parametrize(
    "name, cls",
    [("hopper", "Hopper"), ("walker2d", "Walker2d"), ("ant", "Ant"), ("humanoid", "Humanoid")],
)
def test_ranges_are_brax_defaults(name, cls):
    module = importlib.import_module(f"brax.envs.{name}")
    params = inspect.signature(getattr(module, cls)).parameters
    ours = health.brax_ranges(name)
    assert ours and set(ours) <= set(params)
    for key, (lo, hi) in ours.items():
        assert tuple(map(float, params[key].default)) == (lo, hi), key


def test_unknown_env_and_soft_min():
    with pytest.raises(ValueError, match="no health margin for env 'swimmer'"):
        health.margins("swimmer", None)
    x = jnp.array([0.3, 0.1, 0.5])
    s = float(health.soft_min(x, 0.01))
    assert 0.1 - 0.01 * np.log(3) <= s <= 0.1


@pytest.mark.parametrize(
    "name", [pytest.param("hopper", marks=pytest.mark.slow), "inverted_pendulum"]
)
def test_margin_sign_is_the_termination(name):
    env = make_env(name)
    n, steps = 32, 60

    def body(carry, key):
        state = carry
        a = jax.random.uniform(key, (n, env.action_size), minval=-1.0, maxval=1.0)
        nxt, term = jax.vmap(env.step)(state, a)
        m = jnp.min(health.margins(name, nxt.pipeline_state), axis=-1)
        return nxt, (m, term)

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        start = jax.vmap(env.reset)(jax.random.split(k0, n))
        return jax.lax.scan(body, start, jax.random.split(k1, steps))[1]

    m, term = jax.tree.map(np.asarray, run(jax.random.PRNGKey(0)))
    assert term.any() and not term.all()  # both kinds of state are tested
    np.testing.assert_array_equal(m <= 0, term)
