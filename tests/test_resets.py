"""The vectorised auto-reset: d0 vs pool restarts by mask, per-env limits, truncation kept apart
from termination, the true last observation, and NaN physics contained to its env."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import resets
from relayjax.envs import snapshot

# compiling the hopper programs is these tests' time; what they pin is logic, so they compile
# with XLA's cheap CPU passes (conftest.cheap_compiles)
pytestmark = pytest.mark.cheap_compile
B = 4


@pytest.fixture(scope="module")
def step_fn(hopper):
    return jax.jit(lambda s, a, k, p: resets.step(hopper, s, a, k, p))


@pytest.fixture(scope="module")
def pool(hopper):
    # a pool of 8 mid-episode states, each tagged with its own time index
    def run(key):
        s = jax.vmap(hopper.reset)(jax.random.split(key, 8))
        for _ in range(3):
            s, _ = jax.vmap(hopper.step)(s, jnp.zeros((8, 3)))
        return jax.vmap(snapshot)(s, jnp.arange(8, dtype=jnp.int32) + 100)

    return jax.jit(run)(jax.random.PRNGKey(7))


def _plan(pool, use_pool, rows, limit):
    return resets.ResetPlan(
        use_pool=jnp.asarray(use_pool),
        snapshot=pool.take(jnp.asarray(rows)),
        limit=jnp.full((B,), limit, jnp.int32),
    )


def _state(hopper, limit=None):
    st = jax.jit(lambda k: resets.init(hopper, k, B, d0_size=16))(jax.random.PRNGKey(0))
    if limit is not None:
        st = st.replace(limit=jnp.asarray(limit, jnp.int32))
    return st


def test_truncation_is_not_termination(hopper, step_fn, pool):
    st = _state(hopper, limit=[2, 3, 1000, 1000])
    plan = _plan(pool, [False] * B, [0] * B, 5)
    zero = jnp.zeros((B, 3))
    st1, tr1 = step_fn(st, zero, jax.random.PRNGKey(1), plan)
    st2, tr2 = step_fn(st1, zero, jax.random.PRNGKey(2), plan)
    st3, tr3 = step_fn(st2, zero, jax.random.PRNGKey(3), plan)
    np.testing.assert_array_equal(tr1.truncated, [False, False, False, False])
    np.testing.assert_array_equal(tr2.truncated, [True, False, False, False])
    np.testing.assert_array_equal(tr3.truncated, [False, True, False, False])
    for tr in (tr1, tr2, tr3):
        assert not np.any(tr.terminated)  # standing still for 3 steps is healthy
    # the truncated env restarted from d0 with a full episode limit and fresh counters
    assert int(st2.seg_t[0]) == 0 and int(st2.limit[0]) == hopper.episode_length
    assert int(st3.seg_t[0]) == 1 and int(st3.seg_t[2]) == 3
    np.testing.assert_array_equal(tr2.ep_length, [2, 2, 2, 2])


def test_pool_restart_by_mask_with_own_limit(hopper, step_fn, pool):
    st = _state(hopper, limit=[1, 1, 1, 1000])  # the first three segments end now
    plan = _plan(pool, [True, False, True, True], [5, 0, 2, 3], 7)
    st1, tr = step_fn(st, jnp.zeros((B, 3)), jax.random.PRNGKey(1), plan)
    np.testing.assert_array_equal(tr.truncated, [True, True, True, False])
    # env 0 and 2 restart from pool rows 5 and 2, env 1 from d0, env 3 did not end (row ignored)
    np.testing.assert_array_equal(st1.obs[0], pool.obs[5])
    np.testing.assert_array_equal(st1.obs[2], pool.obs[2])
    np.testing.assert_array_equal(st1.t, [105, 0, 102, 1])
    np.testing.assert_array_equal(st1.limit, [7, hopper.episode_length, 7, 1000])
    np.testing.assert_array_equal(st1.from_pool, [True, False, True, False])
    assert any(np.array_equal(st1.obs[1], row) for row in np.asarray(st.d0.obs))
    # the transition keeps the true last observation, not the restart's
    assert not np.array_equal(tr.next_obs[0], st1.obs[0])
    np.testing.assert_array_equal(tr.next_obs[3], st1.obs[3])
    # a segment from the pool truncates after exactly L_r = 7 steps and reports from_pool
    s, zero = st1, jnp.zeros((B, 3))
    for i in range(7):
        no_pool = plan._replace(use_pool=jnp.zeros(B, bool))
        s, tr = step_fn(s, zero, jax.random.PRNGKey(10 + i), no_pool)
        if i < 6:
            assert not bool(tr.truncated[0])
    assert bool(tr.truncated[0]) and bool(tr.from_pool[0]) and int(tr.ep_length[0]) == 7
    assert not bool(tr.terminated[0])


def test_episode_return_accounting(hopper, step_fn, pool):
    st = _state(hopper, limit=[4] * B)
    plan = _plan(pool, [False] * B, [0] * B, 5)
    total = np.zeros(B)
    acts = 0.3 * jax.random.uniform(jax.random.PRNGKey(4), (4, B, 3), minval=-1, maxval=1)
    for i in range(4):
        st, tr = step_fn(st, acts[i], jax.random.PRNGKey(i), plan)
        total += np.asarray(tr.reward)
    done = np.asarray(tr.done)
    np.testing.assert_allclose(np.asarray(tr.ep_return)[done], total[done], rtol=1e-6)
    np.testing.assert_array_equal(st.ep_return[done], 0.0)


def test_nan_physics_terminates_without_leaking(hopper, step_fn, pool):
    st = _state(hopper)
    ps = st.core.pipeline_state
    bad = st.replace(
        core=st.core.replace(pipeline_state=ps.replace(qvel=ps.qvel.at[0].set(jnp.nan)))
    )
    plan = _plan(pool, [True] * B, [4] * B, 50)
    st1, tr = step_fn(bad, jnp.zeros((B, 3)), jax.random.PRNGKey(1), plan)
    assert bool(tr.terminated[0]) and not np.any(np.asarray(tr.terminated[1:]))
    assert np.all(np.isfinite(np.asarray(tr.reward))) and np.all(
        np.isfinite(np.asarray(tr.next_obs))
    )
    np.testing.assert_array_equal(st1.obs[0], pool.obs[4])
    # env 0 now follows exactly the trajectory of a clean restore of pool row 4: compare with the
    # same batch in which env 0's simulator state is built afresh (same batch shape, so the float
    # arithmetic is the same and any stale NaN in the simulator state would show)
    fresh = hopper.restore(pool.take(4))
    clean_core = jax.tree.map(lambda x, f: x.at[0].set(f), st1.core, fresh)
    clean = st1.replace(core=clean_core)
    no_pool = plan._replace(use_pool=jnp.zeros(B, bool))
    acts = 0.5 * jax.random.uniform(jax.random.PRNGKey(5), (10, B, 3), minval=-1, maxval=1)
    s = st1
    for i in range(10):
        s, tr = step_fn(s, acts[i], jax.random.PRNGKey(20 + i), no_pool)
        clean, ctr = step_fn(clean, acts[i], jax.random.PRNGKey(20 + i), no_pool)
        np.testing.assert_array_equal(tr.next_obs, ctr.next_obs)
        np.testing.assert_array_equal(tr.reward, ctr.reward)
        assert np.all(np.isfinite(np.asarray(s.core.pipeline_state.qpos)))


def test_init_rejects_bad_sizes(hopper):
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        resets.init(hopper, jax.random.PRNGKey(0), 0)
