"""Exactness of snapshot / restore on all four paper environments (CPU, float32).

One jitted program per env: run two trajectories for K steps (the original and an unrelated one
that serves as a "dirty" target for the fast restore), snapshot the original, then step three
states with the same actions for N more steps: the original, a full `restore`, and a
`restore_into` the dirty state. On the CPU all three must agree bit for bit.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax.envs import ENV_NAMES, PAPER_ENVS, Snapshot, make_env, restore_into, snapshot

K, N = 6, 30


def _fidelity_program(env):
    def run(key):
        k0, k1, ka, kb = jax.random.split(key, 4)
        starts = jax.vmap(env.reset)(jnp.stack([k0, k1]))
        acts_a = 0.6 * jax.random.uniform(ka, (K, 2, env.action_size), minval=-1, maxval=1)

        def body(s, a):
            s, _ = jax.vmap(env.step)(s, a)
            return s, None

        s, _ = jax.lax.scan(body, starts, acts_a)
        orig = jax.tree.map(lambda x: x[0], s)
        dirty = jax.tree.map(lambda x: x[1], s)
        snap = snapshot(orig, K)
        full = env.restore(snap)
        fast = restore_into(dirty, snap)
        # the full restore builds fresh metrics / info: give the original the same containers
        orig_c = orig.replace(metrics=full.metrics, info=full.info)
        fast_c = fast.replace(metrics=full.metrics, info=full.info)
        three = jax.tree.map(lambda *x: jnp.stack(x), orig_c, full, fast_c)
        acts_b = 0.6 * jax.random.uniform(kb, (N, env.action_size), minval=-1, maxval=1)

        def body2(s, a):
            s, term = jax.vmap(env.step)(s, jnp.broadcast_to(a, (3, env.action_size)))
            return s, (s.pipeline_state.qpos, s.obs, s.reward, term)

        _, traj = jax.lax.scan(body2, three, acts_b)
        return snap, orig.obs, full.obs, fast.obs, traj

    return jax.jit(run)


@pytest.mark.parametrize("name", PAPER_ENVS)
def test_restore_is_bit_exact(name):
    env = make_env(name)
    snap, rec_obs, full_obs, fast_obs, (qpos, obs, rew, term) = _fidelity_program(env)(
        jax.random.PRNGKey(3)
    )
    # the observation after a restore is the one recorded at that moment
    np.testing.assert_array_equal(full_obs, rec_obs)
    np.testing.assert_array_equal(fast_obs, rec_obs)
    assert int(snap.t) == K
    # every later step: positions, observations, rewards, terminations identical (tolerance 0)
    for arr in (qpos, obs, rew, term):
        arr = np.asarray(arr)
        np.testing.assert_array_equal(arr[:, 1], arr[:, 0])
        np.testing.assert_array_equal(arr[:, 2], arr[:, 0])
    assert np.all(np.isfinite(np.asarray(obs)))


def test_unknown_env_lists_valid_names():
    with pytest.raises(ValueError, match="unknown env 'cheetah'.*humanoid.*walker2d.*hopper.*ant"):
        make_env("cheetah")


def test_env_registry_and_sizes():
    assert set(PAPER_ENVS) <= set(ENV_NAMES)
    env = make_env("hopper")
    assert (env.obs_size, env.action_size, env.episode_length) == (11, 3, 1000)
    spec = env.snapshot_spec()
    assert spec.obs.shape == (11,) and spec.qpos.shape == (6,) and spec.t.dtype == jnp.int32


def test_snapshot_numpy_round_trip(hopper):
    # jitted: an eager vmap of the MJX reset runs op by op (tens of seconds on the CPU)
    snap = jax.jit(jax.vmap(lambda k: snapshot(hopper.reset(k), 3)))(
        jax.random.split(jax.random.PRNGKey(0), 4)
    )
    arrays = snap.to_numpy()
    back = Snapshot.from_numpy(arrays)
    for a, b in zip(jax.tree.leaves(snap), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(back) == 4 and back.take(jnp.array([2])).qpos.shape == (1, 6)
    with pytest.raises(ValueError, match="missing arrays"):
        Snapshot.from_numpy({"qpos": arrays["qpos"]})


def test_step_clips_actions_and_flags_termination(hopper):
    s = jax.jit(hopper.reset)(jax.random.PRNGKey(0))
    step = jax.jit(hopper.step)
    a, ta = step(s, jnp.full((3,), 5.0))
    b, tb = step(s, jnp.ones((3,)))
    np.testing.assert_array_equal(a.obs, b.obs)  # actions are clipped to [-1, 1]
    # tilt the torso past the healthy angle (|rooty| < 0.2): the simulator's own termination
    low = s.replace(
        pipeline_state=s.pipeline_state.replace(qpos=s.pipeline_state.qpos.at[2].set(0.5))
    )
    _, term = step(low, jnp.zeros((3,)))
    assert bool(term) and not bool(ta)
