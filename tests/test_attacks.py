"""Observation attacks: several attacks evaluated in one program play the same starts and match
the one-attack evaluation."""

import jax
import numpy as np
import pytest

from relayjax.agents import attacks, ppo

# compile-bound: see conftest.cheap_compiles
pytestmark = pytest.mark.cheap_compile

STEPS = 200  # the pendulum falls within tens of steps under a random-init policy


@pytest.fixture(scope="module")
def agent(pendulum):
    cfg = ppo.default_config("inverted_pendulum", "tiny")
    nets = ppo.make_nets(cfg, pendulum.action_size)
    params = ppo.init_learner(cfg, nets, pendulum.obs_size, jax.random.PRNGKey(0)).params

    def dist_fn(x):
        return ppo.policy_dist(cfg, nets, params["policy"], x)

    return dist_fn


def test_evaluate_attacks_matches_one_at_a_time(pendulum, agent):
    eps = 3.0  # large enough that noise must change a random-init policy's actions
    kinds = {
        "none": attacks.make_attack("none", eps),
        "again": attacks.make_attack("none", eps),
        "random": attacks.make_attack("random", eps),
    }
    key = jax.random.PRNGKey(7)

    @jax.jit
    def many(k):
        return attacks.evaluate_attacks(pendulum, agent, None, kinds, k, 8, STEPS)

    @jax.jit
    def one(k):
        return attacks.evaluate_attacked(pendulum, agent, None, kinds["none"], k, 8, STEPS)

    many, one = jax.device_get((many(key), one(key)))
    assert set(many) == set(kinds)
    # same starts, same policy: the two clean blocks agree, and agree with the lone run (to
    # float rounding: a row's floats may depend on its position in the batch)
    for m in ("return", "failure_rate", "length"):
        np.testing.assert_allclose(many["again"][m], many["none"][m], rtol=1e-5)
        np.testing.assert_allclose(many["none"][m], one[m], rtol=1e-5)
    # the noise reached its own block only
    assert abs(float(many["random"]["return"]) - float(many["none"]["return"])) > 1e-3
