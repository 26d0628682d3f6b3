"""Exactness of snapshot / restore on all four paper environments (CPU, float32).

Per env, B trajectories of K steps of random actions, each beside an unrelated one that serves as
a "dirty" target for the fast restore; snapshot the originals, restore them with `env.restore`
and with `restore_into` the dirty states, and keep a lean copy of them (`restorable`, what a
training checkpoint keeps), then step the originals and the three copies N more steps with the
same actions. On the CPU all four must agree bit for bit. Every batch of B steps
through ONE compiled program (a K-step scan; N = 2K steps are two calls of it), so rows are
compared at the same batch positions of the same executable: stacking them into one batch
would compare rows that XLA may round differently, which tests the compiler, not the restore.
(One program for all the stepping also keeps the test's MJX compiles to one reset and one step
per env; `env.restore` has no physics to compile.)

K = 15 full-range steps over B = 8 trajectories: enough that a restore re-running brax's
`pipeline_init` forward pass (it re-normalises free-joint quaternions in qpos, which moves some by
an ulp) makes Humanoid's and Ant's trajectories part; a single short trajectory often does not.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax.envs import (
    ENV_NAMES,
    PAPER_ENVS,
    Snapshot,
    make_env,
    restorable,
    restore_into,
    snapshot,
)

# Every program here compiles with XLA's cheap CPU passes (conftest.cheap_compiles): compiling
# MJX dominates these tests (a restore test steps 8 envs 15 + 30 times), and what they pin (three
# batches agree within each program, actions are clipped, the torso's tilt terminates) holds
# whatever the compiler made of it.
pytestmark = pytest.mark.cheap_compile
B, K, N = 8, 15, 30


@functools.cache
def _programs(env):
    """(reset: keys [B] -> states, roll: (states [B], actions [K, B, A]) -> (states, (qpos, obs,
    reward, terminated) [K, B, ...]), restore: snapshots [B] -> states)."""

    def roll(states, acts):
        def body(s, a):
            s, term = jax.vmap(env.step)(s, a)
            return s, (s.pipeline_state.qpos, s.obs, s.reward, term)

        return jax.lax.scan(body, states, acts)

    return jax.jit(jax.vmap(env.reset)), jax.jit(roll), jax.jit(jax.vmap(env.restore))


def _fidelity(env):
    """The snapshots, the recorded and both restored observations, and the N-step trajectories
    (qpos, obs, reward, terminated) [4, N, B, ...] of the originals, the full restores, the
    fast restores and the lean copies (`restorable`, zeros filled in), in that order."""
    reset, roll, restore = _programs(env)
    ks = jax.random.split(jax.random.PRNGKey(3), 4)
    acts = lambda k, t: jax.random.uniform(k, (t, B, env.action_size), minval=-1)  # noqa: E731
    orig, _ = roll(reset(jax.random.split(ks[0], B)), acts(ks[2], K))
    dirty, _ = roll(reset(jax.random.split(ks[1], B)), acts(ks[2], K)[:, ::-1])
    snap = jax.jit(jax.vmap(lambda s: snapshot(s, K)))(orig)
    full = restore(snap)
    fast = jax.jit(jax.vmap(restore_into))(dirty, snap)
    # the full restore builds fresh metrics / info: give the others the same containers
    orig = orig.replace(metrics=full.metrics, info=full.info)
    fast = fast.replace(metrics=full.metrics, info=full.info)
    # a training checkpoint's lean copy: what restore_into writes, the rest zeros
    lean = jax.tree.map(lambda a, r: jnp.zeros_like(a) if r is None else r, orig, restorable(orig))
    later = acts(ks[3], N)
    trajs = []
    for s in (orig, full, fast, lean):
        s, first = roll(s, later[:K])
        trajs.append(
            jax.tree.map(lambda a, b: jnp.concatenate([a, b]), first, roll(s, later[K:])[1])
        )
    three = jax.tree.map(lambda *x: jnp.stack(x), *trajs)
    return snap, orig.obs, full.obs, fast.obs, three


# Hopper's is the quick one (`make test-fast`); the other three take up to minutes on a CPU.
@pytest.mark.parametrize(
    "name", [n if n == "hopper" else pytest.param(n, marks=pytest.mark.slow) for n in PAPER_ENVS]
)
def test_restore_is_bit_exact(name):
    env = make_env(name)
    snap, rec_obs, full_obs, fast_obs, trajs = _fidelity(env)
    # the observation after a restore is the one recorded at that moment
    np.testing.assert_array_equal(full_obs, rec_obs)
    np.testing.assert_array_equal(fast_obs, rec_obs)
    assert np.all(np.asarray(snap.t) == K)
    # every later step: positions, observations, rewards, terminations identical (tolerance 0)
    for arr in trajs:
        arr = np.asarray(arr)
        np.testing.assert_array_equal(arr[1], arr[0])
        np.testing.assert_array_equal(arr[2], arr[0])
        np.testing.assert_array_equal(arr[3], arr[0])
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


def test_programs_share_one_trace_of_the_physics():
    # an env no other test makes, so that no earlier program has traced its step yet
    env = make_env("inverted_pendulum", episode_length=123)
    calls = []
    inner = env.brax_env.step
    object.__setattr__(env.brax_env, "step", lambda s, a: calls.append(1) or inner(s, a))

    def batch(n):
        # abstract: lowering needs shapes only, and nothing compiles. The env's own batched
        # reset gives them, so that Warp's data (whose contact buffers have no batch axis)
        # comes out as the physics makes it
        keys = jax.random.split(jax.random.PRNGKey(0), n)
        states = jax.eval_shape(jax.vmap(env.reset), keys)
        return states, jax.ShapeDtypeStruct((n, env.action_size), jnp.float32)

    def steps(n):
        return lambda s, a: jax.lax.fori_loop(0, n, lambda _, c: env.step(c, a)[0], s)

    for n in (1, 2):  # two programs, and a batch of another size
        jax.jit(jax.vmap(steps(n))).lower(*batch(3))
    jax.jit(jax.vmap(env.step)).lower(*batch(2))
    assert len(calls) == 1
    # an equal env (same name, length and options) shares that trace
    again = make_env("inverted_pendulum", episode_length=123)
    object.__setattr__(again.brax_env, "step", lambda s, a: calls.append(2) or inner(s, a))
    jax.jit(jax.vmap(again.step)).lower(*batch(3))
    assert calls == [1]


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
