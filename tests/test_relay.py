"""Relay evaluation on hand-made Hopper agents, checked against plain step-by-step Python loops.

Sizes are tiny (M = 4 episodes of T = 60 steps, K = 2, L = 20) and shapes are shared with
test_relay_matrix.py ([4 agents, 16 states] per relay call, 4 strangers per generation call), so
both files compile each MJX program once.
"""

import dataclasses
import threading
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import relay_helpers as H

from relayjax import checkpoint, networks, relay
from relayjax.checkpoint import Policy
from relayjax.envs import snapshot
from relayjax.relay import Protocol, generate

PROTO = Protocol(
    episodes=4,
    horizon=60,
    eta=0.5,
    states_per_episode=2,
    length=20,
    lengths=(5, 10, 20),
    thresholds=(10.0, 15.0, 19.0),
)
CHUNK = 16
CPS = (5, 10, 20)


@pytest.fixture(scope="module")
def agents():
    # stand, stand (other gains), zero action, fall: one architecture, one stack of 4
    return [H.stand(), H.stand("sac", 1, kp=4.0), H.zero(), H.fall()]


@pytest.fixture(scope="module")
def state_sets(hopper, agents):
    return relay.controllable_states(agents, PROTO, env=hopper, chunk=CHUNK)


@pytest.fixture(scope="module")
def step_fns(hopper):
    return jax.jit(hopper.step), jax.jit(hopper.restore)


def python_relay(step_fns, policy, snap, num_steps):
    """The reference: restore one state, then env.step in a Python for-loop, playing on through
    terminations. Returns (first termination step or None, return up to it, play-on return,
    {c: return over the first c steps up to termination, for c in CPS})."""
    step, restore = step_fns
    act = checkpoint.act_fn(policy.meta)
    state = restore(snap)
    fail_at, ret, ret_through, ret_at = None, 0.0, 0.0, {}
    for i in range(num_steps):
        state, term = step(state, act(policy.params, policy.normalizer, state.obs))
        r = float(state.reward)
        ret_through += r
        if fail_at is None:
            ret += r
            if bool(term):
                fail_at = i + 1
        if i + 1 in CPS:
            ret_at[i + 1] = ret
    return fail_at, ret, ret_through, ret_at


@pytest.fixture(scope="module")
def relay_and_loop(hopper, agents, state_sets, step_fns):
    """relay_evaluate on the first stand agent's states, and the same runs as Python loops."""
    snaps = state_sets[0].snapshots
    res = relay.relay_evaluate(agents, snaps, 20, env=hopper, checkpoints=CPS, chunk=CHUNK)
    loops = {}
    for p, pol in enumerate(agents):
        for j in range(len(state_sets[0])):
            one = jax.tree.map(lambda x, j=j: jnp.asarray(x[j]), snaps)
            loops[p, j] = python_relay(step_fns, pol, one, 20)
    return res, loops


def test_states_follow_the_protocol(state_sets):
    stand, _, zero, fall = state_sets
    for s in (stand, zero):
        assert len(s) == PROTO.episodes_kept * PROTO.states_per_episode == 4
        assert s.kept.sum() == 2
        # the kept episodes are the top half by return
        assert set(np.flatnonzero(s.kept)) == set(np.argsort(-s.episode_returns)[:2])
        assert s.kept[s.episode].all()
        assert ((s.time >= 1) & (s.time <= PROTO.horizon - PROTO.length)).all()
        np.testing.assert_array_equal(s.snapshots.t, s.time)
        # K distinct times per kept episode
        assert len(set(zip(s.episode.tolist(), s.time.tolist(), strict=True))) == len(s)
        assert s.rewards_after.shape == (len(s), PROTO.length)
        assert not s.flagged and s.reference_failure_rate == 0.0
    # the falling agent never lives L steps past any sample time: no controllable state
    assert len(fall) == 0 and fall.flagged
    assert "no controllable states" in fall.meta["flag_reason"]
    assert (fall.episode_lengths < PROTO.length).all()


def test_reference_replay_reproduces_the_strangers_own_rewards(state_sets):
    """Restore fidelity as relay uses it: a stranger replaying its own restored states earns, at
    every checkpoint, the rewards it earned in the episode, to float32 rounding. The physics is
    bit-identical, but the reward arithmetic is not: the replay runs at another batch shape, and
    XLA's CPU code for it rounds a forward-velocity reward differently by an ulp now and then
    (seen on one state, at 3 of its 20 steps)."""
    for s in state_sets[:3]:
        recorded = np.cumsum(s.rewards_after, 1, dtype=np.float32)[:, [c - 1 for c in CPS]].T
        np.testing.assert_allclose(s.reference.ret_at, recorded, rtol=1e-6, atol=0)
        assert not s.reference.terminated.any()


def test_relay_counts_match_a_python_step_loop(agents, relay_and_loop):
    res, loops = relay_and_loop
    n = res.terminated.shape[1]
    assert res.terminated.shape == (len(agents), n) and n == 4
    for (p, j), (fail_at, ret, ret_through, _) in loops.items():
        assert bool(res.terminated[p, j]) == (fail_at is not None), (p, j)
        assert int(res.failure_step[p, j]) == (fail_at or -1), (p, j)
        np.testing.assert_allclose(res.ret[p, j], ret, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(res.returns_through()[p, j], ret_through, rtol=1e-5, atol=1e-5)
    # the hand-made cases behave as built: stand passes everywhere, fall fails everywhere
    assert not res.terminated[0].any() and not res.terminated[1].any()
    assert res.terminated[3].all()
    assert (res.failure_step[3] > 5).all()  # falls after 5 steps: the L' = 5 variant differs


def test_every_length_variant_agrees_with_separate_runs(
    agents, state_sets, step_fns, relay_and_loop
):
    """One 20-step run answers L' = 5 and 10: the same as separate L'-step runs (plain loops)."""
    res, _ = relay_and_loop
    snaps = state_sets[0].snapshots
    for p, pol in enumerate(agents):
        for j in range(len(state_sets[0])):
            one = jax.tree.map(lambda x, j=j: jnp.asarray(x[j]), snaps)
            for ell in (5, 10):
                fail_at, ret, ret_through, _ = python_relay(step_fns, pol, one, ell)
                assert bool(res.failed(ell)[p, j]) == (fail_at is not None), (ell, p, j)
                np.testing.assert_allclose(res.returns(ell)[p, j], ret, rtol=1e-5, atol=1e-5)
                got = res.returns_through(ell)[p, j]
                np.testing.assert_allclose(got, ret_through, rtol=1e-5, atol=1e-5)
    assert res.failed(5).sum() < res.failed(10).sum()  # the variants really differ here
    with pytest.raises(ValueError, match="not at 7"):
        res.returns(7)  # returns exist at the checkpoints only; failures at any L' <= L
    assert res.failed(7).shape == res.terminated.shape


def test_return_threshold_variants_agree_with_the_loop(relay_and_loop):
    res, loops = relay_and_loop
    for thr in PROTO.thresholds:
        got = res.failed_by_return(thr)
        for (p, j), (_, _, ret_through, _) in loops.items():
            assert bool(got[p, j]) == (ret_through < thr), (thr, p, j)
    # stand earns ~1 per step, fall far less: the 10-point threshold separates them
    assert res.failed_by_return(10.0)[3].all() and not res.failed_by_return(10.0)[0].any()


def test_architectures_are_grouped_into_stacks(hopper, agents, state_sets, relay_and_loop):
    res, _ = relay_and_loop
    snaps = state_sets[0].snapshots
    tiny = H.tiny_random()
    mixed = [agents[0], agents[1], tiny, agents[2], agents[3]]
    got = relay.relay_evaluate(mixed, snaps, 20, env=hopper, checkpoints=CPS, chunk=CHUNK)
    alone = relay.relay_evaluate([tiny], snaps, 20, env=hopper, checkpoints=CPS, chunk=CHUNK)
    assert got.terminated.shape == (5, 4)
    for k in ("terminated", "length", "ret", "ret_at", "ret_through_at"):
        np.testing.assert_array_equal(getattr(got, k)[[0, 1, 3, 4]], getattr(res, k))
        np.testing.assert_array_equal(getattr(got, k)[2], getattr(alone, k)[0])
    with pytest.raises(ValueError, match="differs in architecture"):
        checkpoint.stack_policies([agents[0], tiny])


def test_non_finite_state_is_a_failure_not_a_crash(hopper, agents, state_sets, relay_and_loop):
    res, _ = relay_and_loop
    snaps = state_sets[0].snapshots
    bad = dataclasses.replace(snaps, qvel=np.array(snaps.qvel).copy())
    bad.qvel[0, 0] = np.nan
    got = relay.relay_evaluate(agents, bad, 20, env=hopper, checkpoints=CPS, chunk=CHUNK)
    assert got.terminated[:, 0].all() and (got.failure_step[:, 0] == 1).all()
    assert np.isfinite(got.ret).all()
    np.testing.assert_array_equal(got.terminated[:, 1:], res.terminated[:, 1:])


def test_state_file_round_trip(tmp_path, state_sets):
    s = state_sets[0]
    path = relay.save_states(tmp_path / "s.npz", s)
    back = relay.load_states(path)
    assert back.meta["agent"] == s.meta["agent"] and back.meta["format"] == relay.STATES_FORMAT
    assert back.meta["protocol"]["length"] == 20 and back.meta["algo"] == "sac"
    for f in dataclasses.fields(s.snapshots):
        np.testing.assert_array_equal(getattr(back.snapshots, f.name), getattr(s.snapshots, f.name))
    for k in ("episode", "time", "rewards_after", "episode_returns", "kept"):
        np.testing.assert_array_equal(getattr(back, k), getattr(s, k))
    np.testing.assert_array_equal(back.reference.ret_at, s.reference.ret_at)
    np.testing.assert_array_equal(back.passed, s.passed)
    np.testing.assert_allclose(back.scores(5), s.rewards_after[:, :5].sum(1))
    # an empty state set (the falling stranger) round-trips too
    assert len(relay.load_states(relay.save_states(tmp_path / "f.npz", state_sets[3]))) == 0
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a relayjax state file"):
        relay.load_states(tmp_path / "junk.npz")


def test_bad_inputs_are_named(hopper, agents, state_sets):
    snaps = state_sets[0].snapshots
    wrong = checkpoint.Policy({**agents[0].meta, "obs_size": 12}, agents[0].params)
    with pytest.raises(ValueError, match="obs_size = 12"):
        relay.relay_evaluate([wrong], snaps, 20, env=hopper)
    short = dataclasses.replace(snaps, qpos=np.asarray(snaps.qpos)[:, :3])
    with pytest.raises(ValueError, match="qpos has shape"):
        relay.relay_evaluate(agents, short, 20, env=hopper)
    with pytest.raises(ValueError, match="Protocol.length"):
        Protocol(horizon=100, length=100)
    with pytest.raises(ValueError, match="Protocol.lengths"):
        Protocol(lengths=(50, 600))


def test_precompiled_relay_program_is_the_one_that_runs(pendulum):
    # the compile overlapped with generation is wasted (and the first chunk compiles again) if
    # the ahead-of-time signature differs in any shape, dtype or static argument
    net = networks.policy_network("deterministic", pendulum.action_size, (3,), "relu")
    obs = relay.env_obs_size(pendulum)
    info = H.meta("sac", 0, "p", (3,), pendulum.name, obs, pendulum.action_size)
    pols = [Policy(info, net.init(jax.random.PRNGKey(i), jnp.zeros((obs,)))) for i in range(2)]
    stack = checkpoint.stack_policies(pols)
    # XLA compiles (or persistent-cache loads) of the relay program; shapes unique to this test
    compiles = []

    def listen(event, secs, fun_name="", **kw):
        if event == "/jax/core/compile/backend_compile_duration" and "relay_kernel" in fun_name:
            compiles.append(secs)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        relay.precompile_relay(pendulum, stack, rows=3, length=7, checkpoints=(2,)).result()
        assert len(compiles) == 1
        keys = jax.random.split(jax.random.PRNGKey(3), 5)
        states = jax.jit(jax.vmap(lambda k: snapshot(pendulum.reset(k), 0)))(keys)
        out = list(relay.iter_relay_chunks(pendulum, stack, states, 7, (2,), chunk=3))
        assert [(lo, hi) for lo, hi, _ in out] == [(0, 3), (3, 5)]
        assert len(compiles) == 1  # the first chunk found the program compiled
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


@pytest.mark.cheap_compile
def test_generation_program_is_lowered_first_and_compiled_once(pendulum, monkeypatch):
    # a cold matrix waits on the generation program's compile; its trace and lowering (Python,
    # holding the GIL) must not take turns with the d0 or relay programs', so they run on the
    # calling thread before anything else is traced, then the d0 program's, and only then does
    # the caller start the relay compile
    proto = Protocol(
        episodes=3,
        horizon=13,
        eta=1.0,
        states_per_episode=1,
        length=4,
        lengths=(4,),
        require_survival=False,
    )
    net = networks.policy_network("deterministic", pendulum.action_size, (3,), "relu")
    obs = relay.env_obs_size(pendulum)
    info = H.meta("sac", 0, "p", (3,), pendulum.name, obs, pendulum.action_size)
    stack = checkpoint.stack_policies(
        [Policy(info, net.init(jax.random.PRNGKey(0), jnp.ones(obs)))]
    )
    events: list[str] = []
    generate_kernel, d0 = generate.generate_kernel, generate.d0_kernel

    def gen_spy(*args, **kwargs):
        return generate_kernel(*args, **kwargs)

    def lower_spy(*args, **kwargs):
        lowered = generate_kernel.lower(*args, **kwargs)
        events.append(f"generate lowered on {threading.current_thread().name}")
        return lowered

    def d0_spy(*args, **kwargs):
        events.append("d0 lowered")
        return d0.lower(*args, **kwargs)

    gen_spy.lower = lower_spy
    monkeypatch.setattr(generate, "generate_kernel", gen_spy)
    monkeypatch.setattr(generate, "d0_kernel", types.SimpleNamespace(lower=d0_spy))
    compiles = []

    def listen(event, secs, fun_name="", **kw):
        if event == "/jax/core/compile/backend_compile_duration" and "generate_kernel" in fun_name:
            compiles.append(secs)

    timings: dict[str, float] = {}
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        (states,) = relay.sample_states(
            pendulum,
            stack,
            jax.random.PRNGKey(5)[None],
            proto,
            on_lowered=lambda: events.append("on_lowered"),
            timings=timings,
        )
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    me = threading.current_thread().name
    assert events == [f"generate lowered on {me}", "d0 lowered", "on_lowered"], events
    assert len(compiles) == 1, compiles  # the call ran the program compiled on the thread
    assert len(states) == 3
    lowered, compiled, started = (
        timings[f"generate_{k}_s"] for k in ("lowered", "compiled", "started")
    )
    assert 0 < lowered <= compiled <= started, timings
