"""Plain rollouts: the early-stopping episode loop of ordinary evaluation against the
fixed-length unroll that relay evaluation uses."""

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import rollout

STEPS, BLOCK, EPISODES = 61, 8, 12


def test_evaluation_stops_after_the_last_end_with_unrolls_numbers(pendulum):
    # a proportional controller on the pole's angle and angular velocity: with gain 0 every pole
    # falls within ~30 steps; with gain 30 some stay up through all 61 (measured: lengths 30..61)
    def both(key, gain):
        act = lambda obs: jnp.clip(gain * (obs[:, 1:2] + 0.3 * obs[:, 3:4]), -3.0, 3.0)  # noqa: E731
        start = jax.vmap(pendulum.reset)(jax.random.split(key, EPISODES))
        u = rollout.unroll(pendulum, act, start, STEPS)
        ep = rollout.play_episodes(pendulum, act, start, STEPS, block=BLOCK)
        return u, ep, rollout.evaluate(pendulum, act, key, EPISODES, STEPS)

    # one program for both gains (MJX compiles take tens of seconds here)
    run = jax.jit(jax.vmap(both, in_axes=(None, 0)))
    u, ep, ev = jax.device_get(run(jax.random.PRNGKey(3), jnp.array([0.0, 30.0])))
    np.testing.assert_array_equal(ep.length, u.length)
    np.testing.assert_array_equal(ep.terminated, u.terminated)
    np.testing.assert_allclose(ep.ret, u.ret, rtol=1e-6)
    assert u.terminated[0].all() and not u.terminated[1].all()  # the two cases the test needs
    for g in range(2):
        # it plays to the first block boundary at or after the last termination, or past STEPS
        last = int(np.max(np.where(u.terminated[g], u.length[g], STEPS)))
        assert int(ep.played[g]) == -(-last // BLOCK) * BLOCK
    assert int(ep.played[0]) < STEPS - BLOCK  # all fell early: it stopped blocks before the end
    np.testing.assert_allclose(ev["eval_return"], u.ret.mean(1), rtol=1e-6)
    np.testing.assert_allclose(ev["eval_length"], u.length.mean(1))
    np.testing.assert_allclose(ev["eval_failure_rate"], u.terminated.mean(1))
