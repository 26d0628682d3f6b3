"""Exactness of snapshot / restore on all four paper environments (CPU, float32).

Per env, B trajectories of K steps of random actions, each beside an unrelated one that serves as
a "dirty" target for the fast restore; snapshot the originals, restore them with `env.restore`
and with `restore_into` the dirty states, then step the originals and both restored batches N more
steps with the same actions, one start batch after the other through the same loop body. On the
CPU all three must agree bit for bit. (Stacking the three into one batch instead would compare
rows at different batch positions, which XLA may round differently: that tests the compiler, not
the restore.)

K = 15 full-range steps over B = 8 trajectories: enough that a restore re-running brax's
`pipeline_init` forward pass (it re-normalises free-joint quaternions in qpos, which moves some by
an ulp) makes Humanoid's and Ant's trajectories part; a single short trajectory often does not.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax.envs import ENV_NAMES, PAPER_ENVS, Snapshot, make_env, restore_into, snapshot

B, K, N = 8, 15, 30


def _fidelity_program(env):
    """keys [B] -> the snapshots, the recorded and both restored observations, and the N-step
    trajectories (qpos, obs, reward, terminated) [3, N, B, ...] of the originals, the full
    restores and the fast restores, in that order."""

    def starts(key):
        k0, k1, ka = jax.random.split(key, 3)
        s = jax.vmap(env.reset)(jnp.stack([k0, k1]))
        acts = jax.random.uniform(ka, (K, 2, env.action_size), minval=-1, maxval=1)
        s, _ = jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a)[0], None), s, acts)
        orig = jax.tree.map(lambda x: x[0], s)
        dirty = jax.tree.map(lambda x: x[1], s)
        snap = snapshot(orig, K)
        full = env.restore(snap)
        fast = restore_into(dirty, snap)
        # the full restore builds fresh metrics / info: give the others the same containers
        orig = orig.replace(metrics=full.metrics, info=full.info)
        fast = fast.replace(metrics=full.metrics, info=full.info)
        return snap, orig, full, fast

    def run(keys):
        snap, orig, full, fast = jax.vmap(starts)(keys)
        acts = jax.random.uniform(jax.random.PRNGKey(4), (N, B, env.action_size), minval=-1)

        def trajectory(states):
            def body(s, a):
                s, term = jax.vmap(env.step)(s, a)
                return s, (s.pipeline_state.qpos, s.obs, s.reward, term)

            return jax.lax.scan(body, states, acts)[1]

        # lax.map, not a batch of 3: each start batch goes through the same loop body at the
        # same batch positions, so any difference is the restore's, not XLA's rounding
        three = jax.tree.map(lambda *x: jnp.stack(x), orig, full, fast)
        return snap, orig.obs, full.obs, fast.obs, jax.lax.map(trajectory, three)

    return jax.jit(run)


@pytest.mark.parametrize("name", PAPER_ENVS)
def test_restore_is_bit_exact(name):
    env = make_env(name)
    keys = jax.random.split(jax.random.PRNGKey(3), B)
    snap, rec_obs, full_obs, fast_obs, trajs = _fidelity_program(env)(keys)
    # the observation after a restore is the one recorded at that moment
    np.testing.assert_array_equal(full_obs, rec_obs)
    np.testing.assert_array_equal(fast_obs, rec_obs)
    assert np.all(np.asarray(snap.t) == K)
    # every later step: positions, observations, rewards, terminations identical (tolerance 0)
    for arr in trajs:
        arr = np.asarray(arr)
        np.testing.assert_array_equal(arr[1], arr[0])
        np.testing.assert_array_equal(arr[2], arr[0])
    assert np.all(np.isfinite(np.asarray(trajs[1])))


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
