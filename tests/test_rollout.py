"""Plain rollouts: the early-stopping episode loop of ordinary evaluation against the
fixed-length unroll that relay evaluation uses."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import rollout

# compile-bound: see conftest.cheap_compiles
pytestmark = pytest.mark.cheap_compile

STEPS, EPISODES = 25, 12
# constant pushes on the cart: with none, 7 of the 12 poles stay up through the 25 steps (the
# others fall after 19-24); a hard push topples every pole within 2 steps (measured)
PUSHES = (0.0, 3.0)


def _push(level, obs):
    # open loop: a feedback policy would amplify float rounding (XLA may fuse its arithmetic
    # differently inside the loop's cond branch) into different episode lengths
    return jnp.full(obs.shape[:-1] + (1,), level)


def test_evaluation_stops_after_the_last_end_with_unrolls_numbers(pendulum):
    key = jax.random.PRNGKey(3)

    def program(level):
        start = jax.vmap(pendulum.reset)(jax.random.split(key, EPISODES))
        u = rollout.unroll(pendulum, partial(_push, level), start, STEPS)
        ep = rollout.play_episodes(pendulum, partial(_push, level), start, STEPS)
        # both pushes at once, policy s on its own rows, each from `key` as above
        act = partial(_push, jnp.asarray(PUSHES)[:, None, None])
        ev = rollout.evaluate_batched(pendulum, act, jnp.stack([key, key]), EPISODES, STEPS)
        return u, ep, ev

    run = jax.jit(program)  # one program (MJX compiles take tens of seconds here), run per push
    for p, level in enumerate(PUSHES):
        u, ep, ev = jax.device_get(run(level))  # not vmapped: a vmapped cond would not skip
        np.testing.assert_array_equal(ep.length, u.length)
        np.testing.assert_array_equal(ep.terminated, u.terminated)
        np.testing.assert_array_equal(ep.ret, u.ret)
        # it simulated up to the last termination and no further
        assert int(ep.played) == int(np.max(u.length))
        if level:
            assert u.terminated.all() and int(ep.played) < STEPS  # all fell: the rest skipped
        else:
            assert not u.terminated.all() and int(ep.played) == STEPS  # some stayed up
        np.testing.assert_allclose(ev["eval_return"][p], u.ret.mean(), rtol=1e-6)
        np.testing.assert_allclose(ev["eval_length"][p], u.length.mean())
        np.testing.assert_allclose(ev["eval_failure_rate"][p], u.terminated.mean())
