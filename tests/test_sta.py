"""The STA pool on hand-made snapshots and rewards (no physics), then through the real collector
on a few Hopper envs: segment length L_r, its truncation flag, and no host transfer."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import checkpoint, sta_pool
from relayjax.envs import Snapshot
from relayjax.resets import EnvState, Transition
from relayjax.sta import STASource, masked_quantile

# compile-bound: see conftest.cheap_compiles
pytestmark = pytest.mark.cheap_compile

# a tiny snapshot layout: obs[0] carries a marker that identifies the state in the tests
LAYOUT = (
    ("qpos", (2,), "float32"),
    ("qvel", (2,), "float32"),
    ("ctrl", (1,), "float32"),
    ("qacc_warmstart", (2,), "float32"),
    ("xpos", (1, 3), "float32"),
    ("xquat", (1, 4), "float32"),
    ("obs", (3,), "float32"),
    ("t", (), "int32"),
)


# the pool's earlier rules (every state a candidate from a segment's second state on, a FIFO
# ring, no re-scoring, the text's lowest-Q choice): the tests of scores, thresholds and choice
# read best with them; the authors' rules have tests of their own below
DENSE = dict(sample_prob=1.0, skip_first=0, evict="fifo", rescore=False, choice="q")


def source(**kw) -> STASource:
    base = dict(layout=LAYOUT, capacity=64, lam=3, horizon=3, min_pool=1, epoch_env_steps=10**6)
    base.update(DENSE)
    base.update(kw)
    if base.get("score") != "avg":
        base["horizon"] = base["lam"]
    return STASource(**base)


def snaps(markers) -> Snapshot:
    """[B] snapshots whose obs[0] (and qpos[0]) is the marker."""
    m = jnp.asarray(markers, jnp.float32)
    b = m.shape[0]
    fields = {}
    for name, shape, dtype in LAYOUT:
        fields[name] = jnp.zeros((b,) + shape, dtype)
    fields["obs"] = fields["obs"].at[:, 0].set(m)
    fields["qpos"] = fields["qpos"].at[:, 0].set(m)
    fields["t"] = m.astype(jnp.int32)
    return Snapshot(**fields)


def trans(reward, terminated=None, truncated=None, from_pool=None, ep_length=None) -> Transition:
    r = jnp.asarray(reward, jnp.float32)
    b = r.shape[0]
    f = lambda x, d, dt: jnp.asarray(d if x is None else x, dt)  # noqa: E731
    z = jnp.zeros((b, 3))
    return Transition(
        obs=z,
        action=jnp.zeros((b, 1)),
        reward=r,
        next_obs=z,
        terminated=f(terminated, [False] * b, bool),
        truncated=f(truncated, [False] * b, bool),
        ep_return=jnp.zeros((b,)),
        ep_length=f(ep_length, [5] * b, jnp.int32),
        from_pool=f(from_pool, [False] * b, bool),
        t=jnp.zeros((b,), jnp.int32),
    )


def run(src: STASource, state, steps):
    """Feed (markers, Transition) pairs through a jitted observe."""
    obs = jax.jit(src.observe)
    for markers, tr in steps:
        state = obs(state, snaps(markers), tr)
    return state


def open_gate(state):
    """Admit every scored state (as if omega were -inf)."""
    return state.replace(omega=jnp.asarray(-jnp.inf, jnp.float32))


def pool_rows(src, state):
    p = src.pool_contents(state)
    return {int(m): float(s) for m, s in zip(p["obs"][:, 0], p["score"], strict=True)}


def fake_env_state(b: int) -> EnvState:
    z = jnp.zeros((b,), jnp.int32)
    return EnvState(None, z, z, z, jnp.zeros((b,)), jnp.zeros((b,), bool), None)


def fill_pool(src: STASource, state, markers, scores, omega_max):
    """A hand-made pool: rows [0, n) hold the given markers and scores."""
    n = len(markers)
    pool = state.pool
    s = snaps(markers)
    pool = pool.replace(
        snap=jax.tree.map(lambda buf, x: buf.at[:n].set(x), pool.snap, s),
        score=pool.score.at[:n].set(jnp.asarray(scores, jnp.float32)),
        size=jnp.asarray(n, jnp.int32),
        ptr=jnp.asarray(n % src.capacity, jnp.int32),
    )
    return state.replace(pool=pool, omega_max=jnp.asarray(omega_max, jnp.float32))


def value_of_marker(obs):
    return obs[:, 0]


# ------------------------------------------------------------------------------ scores


def test_sum_score_and_ended_segments():
    src = source(lam=3)
    st = open_gate(src.init(jax.random.PRNGKey(0)))
    # env 0 plays on; env 1 terminates at step 3 and is truncated at step 6 (restarts at 4, 7)
    r0 = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    r1 = [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0]
    term1 = [False, False, False, True, False, False, False, False]
    trunc1 = [False, False, False, False, False, False, True, False]
    steps = []
    for c in range(8):
        tr = trans(
            [r0[c], r1[c]],
            terminated=[False, term1[c]],
            truncated=[False, trunc1[c]],
        )
        steps.append(([100 + c, 200 + c], tr))
    st = run(src, st, steps)
    rows = pool_rows(src, st)
    # env 0: every state whose 3-reward window is complete (steps 0..5)
    for c in range(6):
        assert rows[100 + c] == pytest.approx(sum(r0[c : c + 3]))
    assert 106 not in rows and 107 not in rows  # windows not complete yet
    # env 1: state 1's window (steps 1, 2, 3) ends exactly at the terminating step: scored;
    # states 2 and 3 are not. After the restart at step 4, state 4's window ends exactly at the
    # truncating step 6: scored; states 5 and 6 would need rewards after the cut: dropped
    assert rows[200] == pytest.approx(60.0)
    assert rows[201] == pytest.approx(90.0)
    assert rows[204] == pytest.approx(180.0)
    for c in (202, 203, 205, 206, 207):
        assert c not in rows
    assert int(st.pool.size) == 9


def test_pool_restart_copy_is_not_rescored():
    src = source(lam=2)
    st = open_gate(src.init(jax.random.PRNGKey(0)))
    steps = [
        ([1, 11], trans([1.0, 1.0], ep_length=[1, 1], from_pool=[True, False])),
        ([2, 12], trans([1.0, 1.0], ep_length=[2, 2], from_pool=[True, False])),
        ([3, 13], trans([1.0, 1.0], ep_length=[3, 3], from_pool=[True, False])),
    ]
    rows = pool_rows(src, run(src, st, steps))
    assert set(rows) == {2, 11, 12}


def test_avg_score_counts_terminated_and_truncated_segments():
    src = source(score="avg", lam=3, horizon=10)
    g = src.geometry(2)
    assert g.slots == 10 and g.stride == 1
    st = open_gate(src.init(jax.random.PRNGKey(0)))
    r = [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]]
    term = [[False, False], [False, True], [False, False], [False, False]]
    trunc = [[False, False], [False, False], [False, False], [True, False]]
    steps = [
        ([10 + c, 20 + c], trans(r[c], terminated=term[c], truncated=trunc[c])) for c in range(4)
    ]
    rows = pool_rows(src, run(src, st, steps))
    # env 1 terminated at step 1: states 0 and 1 scored by their average reward to the end
    assert rows[20] == pytest.approx((2 + 4) / 2)
    assert rows[21] == pytest.approx(4.0)
    # env 0 was truncated at step 3: all four states scored
    for c in range(4):
        assert rows[10 + c] == pytest.approx(np.mean([x[0] for x in r[c:]]))
    assert 22 not in rows and 23 not in rows  # env 1's new segment has not ended


def test_stride_subsamples_candidates():
    src = source(lam=2, stride=3)
    assert src.geometry(2).slots == 1
    st = open_gate(src.init(jax.random.PRNGKey(0)))
    steps = [([100 + c, 200 + c], trans([float(c), 1.0])) for c in range(10)]
    rows = pool_rows(src, run(src, st, steps))
    assert sorted(rows) == [100, 103, 106, 200, 203, 206]  # 109's window is not complete
    assert rows[103] == pytest.approx(3.0 + 4.0)


def test_stride_is_raised_until_the_history_fits():
    # 4 rows for 2 envs and a 3-step window: two blocks, so every 2nd state is a candidate
    src = source(lam=3, history=4)
    g = src.geometry(2)
    assert (g.stride, g.slots, g.rows) == (2, 2, 4)
    st = open_gate(src.init(jax.random.PRNGKey(0)))
    steps = [([100 + c, 200 + c], trans([float(c), 1.0])) for c in range(8)]
    rows = pool_rows(src, run(src, st, steps))
    assert sorted(rows) == [100, 102, 104, 200, 202, 204]  # 106's window is not complete
    assert rows[102] == pytest.approx(2.0 + 3.0 + 4.0)
    with pytest.raises(ValueError, match="cannot hold one state of each of 5 envs"):
        src.geometry(5)


# ------------------------------------------------------------------------------ omega


def test_masked_quantile_matches_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=37).astype(np.float32)
    buf = jnp.concatenate([jnp.asarray(x), jnp.full((11,), 123.0)])
    for q in (0.0, 0.25, 0.5, 0.9, 1.0):
        got = float(masked_quantile(buf, jnp.asarray(37), q))
        assert got == pytest.approx(float(np.quantile(x, q)), rel=1e-5, abs=1e-6)
    assert np.isnan(float(masked_quantile(buf, jnp.asarray(0), 0.5)))


def test_omega_admission_and_omega_max():
    # lambda = 1, so a state's score is its own reward; an epoch = 5 steps of 2 envs
    src = source(lam=1, eta=0.75, epoch_env_steps=10)  # 2 envs: 5 steps per epoch
    st = src.init(jax.random.PRNGKey(0))
    obs = jax.jit(src.observe)
    ep1 = np.arange(10, dtype=np.float32)  # scores 0..9
    for c in range(5):
        st = obs(st, snaps([c, 50 + c]), trans(ep1[2 * c : 2 * c + 2]))
    assert int(st.pool.size) == 0  # no omega during the first epoch: nothing admitted
    omega1 = float(np.quantile(ep1, 0.25))
    assert float(st.omega) == pytest.approx(omega1)
    assert float(st.omega_max) == pytest.approx(omega1)
    assert int(st.epoch) == 1
    # epoch 2: scores 0..9 again, admitted iff > omega1; then a worse epoch lowers omega only
    for c in range(5):
        st = obs(st, snaps([10 + c, 60 + c]), trans(ep1[2 * c : 2 * c + 2]))
    rows = pool_rows(src, st)
    assert sorted(rows.values()) == [s for s in ep1.tolist() if s > omega1]
    ep3 = ep1 - 100.0
    for c in range(5):
        st = obs(st, snaps([20 + c, 70 + c]), trans(ep3[2 * c : 2 * c + 2]))
    assert float(st.omega) == pytest.approx(float(np.quantile(ep3, 0.25)))
    assert float(st.omega_max) == pytest.approx(omega1)
    assert int(st.pool.size) == len(rows)  # scores of epoch 3 are all below omega1
    m = src.metrics(st)
    assert float(m["sta_admit_frac"]) == 0.0 and float(m["sta_scored"]) == 10.0
    assert float(m["sta_epoch"]) == 3.0


def test_fifo_replacement_when_full():
    src = source(lam=1, capacity=4)
    st = open_gate(src.init(jax.random.PRNGKey(0)))
    obs = jax.jit(src.observe)
    for c in range(3):  # 6 states, 2 per step, into 4 rows
        st = obs(st, snaps([10 * c, 10 * c + 1]), trans([float(c), float(c)]))
    p = src.pool_contents(st)
    assert int(st.pool.size) == 4 and int(st.pool.ptr) == 2
    # the two oldest (0, 1) were overwritten by the two newest (20, 21), in place
    assert p["obs"][:, 0].tolist() == [20.0, 21.0, 10.0, 11.0]
    assert p["step"].tolist() == [4, 4, 2, 2]  # env steps of the seed (2 envs) at admission
    # one step admitting more than the capacity keeps the first C rows, never duplicates
    src2 = source(lam=1, capacity=3)
    st2 = open_gate(src2.init(jax.random.PRNGKey(0)))
    obs2 = jax.jit(src2.observe)
    st2 = obs2(st2, snaps([1, 2, 3, 4, 5]), trans([1.0] * 5))
    assert sorted(src2.pool_contents(st2)["obs"][:, 0].tolist()) == [1.0, 2.0, 3.0]


def test_checkpoints_without_buffers_leave_the_pool_out_and_restore_it_empty():
    from relayjax import train

    src = source(lam=1, capacity=4)
    st = fill_pool(src, src.init(jax.random.PRNGKey(0)), [7, 8], [1.0, 2.0], omega_max=2.0)
    st = st.replace(omega=jnp.asarray(1.5, jnp.float32))
    assert train.replay_bytes(st) > 0  # the pool and history count as buffers
    kept = train.checkpoint_payload(st, with_replay=True)
    assert int(kept.pool.size) == 2
    lean = train.checkpoint_payload(st, with_replay=False)
    assert lean.pool is None and lean.hist is None
    back = train.from_payload(st, lean, None)
    assert int(back.pool.size) == 0 and not bool(jnp.any(back.hist.alive))  # empty, valid
    assert src.pool_contents(back)["obs"].shape[0] == 0
    # the thresholds learned so far are kept: only the buffers are refilled
    assert (float(back.omega), float(back.omega_max)) == (1.5, 2.0)


# ------------------------------------------------------------------------------ restarts


def test_candidates_are_eligible_and_lowest_value_is_chosen():
    b = 3000
    src = source(num_candidates=2, gamma=1.0, p0=1.0)
    st = src.init(jax.random.PRNGKey(0))
    # rows: marker = value; eligible iff score >= omega_max = 10: markers 5, 7, 9
    markers = [1, 5, 2, 7, 3, 9, 4]
    scores = [0.0, 10.0, 9.9, 12.0, 0.0, 30.0, -5.0]
    st = fill_pool(src, st, markers, scores, omega_max=10.0)
    plan = jax.jit(src.plan, static_argnums=3)(
        st, fake_env_state(b), jax.random.PRNGKey(1), value_of_marker
    )
    chosen = np.asarray(plan.snapshot.obs[:, 0])
    assert set(np.unique(chosen)) <= {5.0, 7.0, 9.0}
    # two draws with replacement among 3: P(5) = 5/9, P(7) = 3/9, P(9) = 1/9
    freq = {m: float(np.mean(chosen == m)) for m in (5.0, 7.0, 9.0)}
    assert freq[5.0] == pytest.approx(5 / 9, abs=0.04)
    assert freq[7.0] == pytest.approx(3 / 9, abs=0.04)
    assert freq[9.0] == pytest.approx(1 / 9, abs=0.03)
    assert bool(jnp.all(plan.use_pool))
    assert np.all(np.asarray(plan.limit) == src.segment_steps)
    # gamma widens the band: with gamma 1.6, score 9.9 (marker 2) qualifies and is the lowest
    src_g = source(num_candidates=16, gamma=1.6, p0=1.0)
    st_g = fill_pool(src_g, src_g.init(jax.random.PRNGKey(0)), markers, scores, 10.0)
    plan_g = jax.jit(src_g.plan, static_argnums=3)(
        st_g, fake_env_state(b), jax.random.PRNGKey(2), value_of_marker
    )
    chosen_g = np.asarray(plan_g.snapshot.obs[:, 0])
    assert set(np.unique(chosen_g)) <= {2.0, 5.0, 7.0, 9.0}
    assert float(np.mean(chosen_g == 2.0)) > 0.95  # 1 - (3/4)^16


def test_q_rate_choice_divides_by_score_rate():
    b = 500
    markers, scores = [10, 6], [100.0, 30.0]  # value 10 at score 100; value 6 at score 30
    chosen = {}
    for rule in ("q", "q_rate"):
        src = source(num_candidates=32, choice=rule, p0=1.0)
        st = fill_pool(src, src.init(jax.random.PRNGKey(0)), markers, scores, 0.0)
        plan = jax.jit(src.plan, static_argnums=3)(
            st, fake_env_state(b), jax.random.PRNGKey(3), value_of_marker
        )
        chosen[rule] = float(np.mean(np.asarray(plan.snapshot.obs[:, 0]) == 10.0))
    assert chosen["q"] < 0.01  # lowest value: 6
    assert chosen["q_rate"] > 0.99  # 10 / (100 / 3) < 6 / (30 / 3)


def test_share_of_pool_starts_and_min_pool():
    b = 4000
    src = source(p0=0.9, min_pool=3)
    st = fill_pool(src, src.init(jax.random.PRNGKey(0)), [1, 2, 3], [5.0, 5.0, 1.0], 4.0)
    plan_fn = jax.jit(src.plan, static_argnums=3)
    env = fake_env_state(b)
    # only 2 rows are eligible (< min_pool = 3): nobody restarts from the pool
    plan = plan_fn(st, env, jax.random.PRNGKey(0), value_of_marker)
    assert not bool(jnp.any(plan.use_pool))
    st = st.replace(omega_max=jnp.asarray(1.0))
    shares = [
        float(jnp.mean(plan_fn(st, env, jax.random.PRNGKey(i), value_of_marker).use_pool))
        for i in range(3)
    ]
    assert all(abs(s - 0.9) < 0.03 for s in shares), shares


def test_plan_logging_and_vmap_over_seeds():
    src = source(lam=1, p0=1.0, epoch_env_steps=4, num_candidates=32)  # 2 envs: 2 steps
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    st = jax.jit(jax.vmap(lambda k: fill_pool(src, src.init(k), [4, 8], [1.0, 1.0], 0.0)))(keys)
    env = fake_env_state(2)

    def step(s, k):
        _, s = src.plan_and_update(s, env, k, value_of_marker)
        tr = trans([1.0, 1.0], truncated=[True, False], ep_length=[1, 3], from_pool=[True, True])
        return src.observe(s, snaps([0, 0]), tr)

    st = jax.jit(jax.vmap(step))(st, keys)
    st = jax.jit(jax.vmap(step))(st, keys)
    m = jax.vmap(src.metrics)(st)
    assert m["sta_pool_size"].shape == (3,)
    # every plan chose the row of lower value (4) among 32 candidates drawn from the two rows
    np.testing.assert_allclose(np.asarray(m["sta_value_chosen"]), 4.0)
    cand = np.asarray(m["sta_value_candidates"])
    assert np.all((cand > 4.0) & (cand < 8.0))
    # starts are seen at the first step of a segment: env 0's, from the pool, in both steps
    np.testing.assert_allclose(np.asarray(m["sta_pool_start_frac"]), 1.0)


def test_config_errors_name_the_bad_value():
    with pytest.raises(ValueError, match="choice 'lowest'"):
        source(choice="lowest")
    with pytest.raises(ValueError, match="score 'median'"):
        source(score="median")
    with pytest.raises(ValueError, match=r"eta_STA must be in \(0, 1\], got 1.5"):
        source(eta=1.5)
    with pytest.raises(ValueError, match="min_pool must be in"):
        source(min_pool=1000, capacity=10)


@pytest.mark.parametrize("rules", ["dense", "authors"])
def test_pool_is_updated_in_place_not_copied_every_step(rules):
    """plan reads (gathers) the pool and observe writes into it in the same step; unless the
    write depends on the reads, XLA copies the whole pool each step (164 MB for Humanoid)."""
    import re

    cap, b = 4099, 8  # a capacity no other array of the program has
    authors = dict(sample_prob=0.5, skip_first=1, evict="reservoir", rescore=True)
    src = source(capacity=cap, history=64, lam=2, **(authors if rules == "authors" else {}))

    def body(carry, k):
        st, obs = carry
        k1, k2 = jax.random.split(k)
        plan, st = src.plan_and_update(st, fake_env_state(b), k1, value_of_marker)
        r = jax.random.uniform(k2, (b,))
        # segment lengths vary, so that re-scoring (at ep_length = lambda - 1) is not folded away
        tr = trans(r, terminated=r < 0.1, truncated=r > 0.9, ep_length=(4 * r).astype(jnp.int32))
        # as resets.step: the plan's rows become the next states of the ended envs
        obs = jnp.where(tr.done[:, None], plan.snapshot.obs, obs + r[:, None])
        prev = snaps(obs[:, 0])
        return (src.observe(st, prev, tr), obs), None

    def run(st, key):
        return jax.lax.scan(body, (st, jnp.zeros((b, 3))), jax.random.split(key, 5))[0]

    st = src.init(jax.random.PRNGKey(0))
    hlo = jax.jit(run, donate_argnums=0).lower(st, jax.random.PRNGKey(1)).compile().as_text()
    copies = [ln for ln in hlo.splitlines() if " copy(" in ln and re.search(rf"\[{cap}[,\]]", ln)]
    assert not copies, copies[:3]


# ------------------------------------------------------------------------------ real collector


@pytest.fixture(scope="module")
def hopper_run(hopper):
    """3 Hopper envs through the shared collector with a hand-filled STA pool of 4 d0 states:
    every env's first segment is cut after 1 step, then restarts come from the pool (p0 = 1)."""
    from relayjax import resets, rollout

    b, n_steps = 3, 11
    src = STASource.for_env(
        hopper, capacity=64, history=64, lam=2, p0=1.0, min_pool=1, segment_steps=5, **DENSE
    )
    d0 = jax.jit(lambda k: resets.d0_bank(hopper, k, 4))(jax.random.PRNGKey(1))
    st = src.init(jax.random.PRNGKey(0))
    pool = st.pool.replace(
        snap=jax.tree.map(lambda buf, x: buf.at[:4].set(x), st.pool.snap, d0),
        score=st.pool.score.at[:4].set(1.0),
        size=jnp.asarray(4, jnp.int32),
        ptr=jnp.asarray(4, jnp.int32),
    )
    st = open_gate(st.replace(pool=pool, omega_max=jnp.asarray(0.0, jnp.float32)))
    env_state = jax.jit(lambda k: resets.init(hopper, k, b, 4))(jax.random.PRNGKey(2))
    env_state = env_state.replace(limit=jnp.ones((b,), jnp.int32))

    def policy(obs, key):
        return jnp.zeros((obs.shape[0], hopper.action_size))

    def value_fn(obs):
        return obs[:, 1]

    collect = jax.jit(
        lambda carry, key: rollout.collect(hopper, src, policy, value_fn, carry, key, n_steps)
    )
    carry = rollout.RolloutState(env_state, st)
    key = jax.random.PRNGKey(3)
    out = collect(carry, key)
    jax.block_until_ready(out)
    return src, d0, collect, carry, key, out


def test_pool_segments_last_L_r_steps_and_end_by_truncation(hopper_run):
    src, d0, _, _, _, (carry, tr) = hopper_run
    assert not bool(jnp.any(tr.terminated))
    trunc = np.asarray(tr.truncated)
    assert trunc[0].all() and trunc[5].all() and trunc[10].all()
    assert trunc.sum() == 3 * 3  # nothing else ends
    assert np.asarray(tr.ep_length)[[0, 5, 10]].tolist() == [[1] * 3, [5] * 3, [5] * 3]
    assert not np.asarray(tr.from_pool)[0].any() and np.asarray(tr.from_pool)[1:].all()
    # each pool segment starts exactly at a pool row (one of the 4 hand-filled rows for the first
    # segment, maybe a newly admitted one for the second): its first observation is a row's
    first = np.asarray(tr.obs)[[1, 6]].reshape(-1, tr.obs.shape[-1])
    rows = src.pool_contents(carry.source)["obs"]
    assert np.all(np.asarray(tr.obs)[1][:, None, :] == np.asarray(d0.obs)[None], -1).any(-1).all()
    for o in first:
        assert np.any(np.all(o == rows, axis=1))
    # of each 5-step pool segment, states 2..4 have both rewards of their window: 2 x 3 per env
    assert int(carry.source.pool.size) == 4 + 2 * 3 * 3
    # and each admitted row's score is the sum of the two rewards that followed it in its segment
    # (restored states replay bit-exactly on the CPU, so a state may occur more than once)
    obs, rew, length = np.asarray(tr.obs), np.asarray(tr.reward), np.asarray(tr.ep_length)
    for o, score in zip(rows[4:], src.pool_contents(carry.source)["score"][4:], strict=True):
        hits = [(c, e) for c, e in np.argwhere(np.all(obs == o, -1)) if c + 1 < len(obs)]
        sums = [rew[c, e] + rew[c + 1, e] for c, e in hits if length[c + 1, e] == length[c, e] + 1]
        assert sums and all(x == pytest.approx(score, rel=1e-6) for x in sums)
    m = src.metrics(carry.source)
    assert float(m["sta_pool_size"]) == 22.0


def test_collect_with_sta_makes_no_host_transfer(hopper_run):
    _, _, collect, carry, key, _ = hopper_run
    with jax.transfer_guard("disallow"):
        out = collect(carry, key)
        jax.block_until_ready(out)
        # the guard is live: a host array handed to a jitted function is refused
        with pytest.raises(Exception, match="host-to-device"):
            jax.jit(lambda x: x + 1)(np.ones(3, np.float32))
    assert int(out[0].source.pool.size) == 22


# ------------------------------------------------------------------------------ the CLI


def parse(*argv):
    import argparse

    from relayjax import sources

    parser = argparse.ArgumentParser()
    sources.add_source_args(parser)
    return parser, sources.SourceSpec.from_args(parser.parse_args(list(argv)))


def test_source_spec_has_a_field_per_flag_in_flag_order():
    import argparse

    from relayjax import sources

    parser = argparse.ArgumentParser(add_help=False)
    sources.add_source_args(parser)
    defaults = vars(parser.parse_args([]))
    assert tuple(defaults) == sources.SourceSpec.names()
    assert sources.SourceSpec().to_dict() == defaults
    spec = sources.SourceSpec.from_dict({"init_states": ["a.npz"], "pool_steps": 7})
    again = sources.SourceSpec(init_states=("a.npz",), pool_steps=7)
    assert spec.init_states == ("a.npz",) and spec == again and hash(spec) == hash(again)
    assert spec.given() == {"init_states": ["a.npz"], "pool_steps": 7}
    with pytest.raises(ValueError, match="unknown reset-source option 'sta_lamda'"):
        sources.SourceSpec.from_dict({"sta_lamda": 3})


def test_cli_builds_sta_with_paper_defaults(hopper):
    from relayjax import sources
    from relayjax.rollout import D0Source

    parser, args = parse("--sta")
    src = sources.build_source(hopper, args)
    assert isinstance(src, STASource)
    assert (src.capacity, src.lam, src.eta, src.p0, src.num_candidates) == (
        100_000,
        50,
        0.75,
        0.9,
        5,
    )
    assert (src.gamma, src.segment_steps, src.choice, src.score) == (1.6, 100, "q_rate", "sum")
    assert (src.evict, src.rescore, src.skip_first, src.min_pool) == ("reservoir", True, 10, 2000)
    g = src.geometry(128)
    assert (g.epoch_steps, g.stride, g.slots) == (32, 1, 50)
    assert src.geometry(4096).stride == 4  # 65536 history rows: every 4th state of 4096 envs
    assert "default 100000" in parser.format_help()
    _, args = parse("--sta", "--sta-score", "avg", "--sta-choice", "q", "--pool-p0", "0.5")
    src = sources.build_source(hopper, args)
    assert src.geometry(128).stride == 2  # a 1000-step horizon in 512 blocks
    assert not src.rescore  # defined for the 'sum' score only
    assert (src.score, src.choice, src.p0, src.horizon, src.stride) == (
        "avg",
        "q",
        0.5,
        1000,
        1,
    )
    assert isinstance(sources.build_source(hopper, parse()[1]), D0Source)


def test_cli_errors_are_one_line(hopper):
    from relayjax import sources

    with pytest.raises(ValueError, match="--sta-lambda need --sta"):
        sources.build_source(hopper, parse("--sta-lambda", "10")[1])
    with pytest.raises(ValueError, match=r"^eta_STA must be in \(0, 1\], got 2.0"):
        sources.build_source(hopper, parse("--sta", "--sta-eta", "2")[1])
    with pytest.raises(ValueError, match="give the share of restarts from them"):
        sources.build_source(hopper, parse("--sta", "--init-states", "x.npz")[1])
    with pytest.raises(ValueError, match="applies only to score 'avg'"):
        sources.build_source(hopper, parse("--sta", "--sta-avg-horizon", "10")[1])


# ------------------------------------------------------------------------------ end to end

# pinned here rather than taken from the 'tiny' preset, so that preset changes keep this valid:
# 4 envs x 10 steps = 40 env steps per chunk, updates from the second chunk on
TINY = {
    "num_envs": 4, "chunk_iters": 10, "updates_per_step": 2, "batch_size": 32,
    "buffer_size": 4096, "learning_starts": 64, "random_steps": 64, "hidden": (16, 16),
}  # fmt: skip
STA_ARGV = [
    "--env", "hopper", "--algo", "sac", "--preset", "tiny", "--sta", "--evals", "0",
    "--quiet", "--no-tensorboard", "--sta-min-pool", "10", "--sta-epoch-env-steps", "40",
    "--sta-lambda", "5", "--pool-steps", "10", "--sta-history", "64", "--sta-capacity", "256",
    # every state a candidate: a 10-step pool segment has no state past the authors' first 10
    "--sta-sample-prob", "1", "--sta-skip-first", "0",
]  # fmt: skip
for _k, _v in TINY.items():
    STA_ARGV += ["--set", f"{_k}={','.join(map(str, _v)) if isinstance(_v, tuple) else _v}"]


@pytest.mark.slow
def test_train_cli_with_sta_fills_the_pool_restarts_from_it_and_resumes(tmp_path):
    from relayjax import train

    def rows(run_dir):
        out = {}
        for r in train.read_metrics(run_dir):
            keys = [k for k in r if k.startswith("source_sta_") or k in ("return", "pool_segments")]
            out[r["step"]] = {k: r[k] for k in keys}
        return out

    whole = train.main([*STA_ARGV, "--steps", "320", "--out", str(tmp_path / "whole")])
    part = train.main([*STA_ARGV, "--steps", "160", "--out", str(tmp_path / "part")])
    train.main(["--resume", str(part), "--steps", "320", "--quiet", "--no-tensorboard"])
    a, b = rows(whole), rows(part)
    assert sorted(a) == sorted(b) == [40 * i for i in range(1, 9)]
    # the pool filled and episodes restarted from it
    assert a[320]["source_sta_pool_size"] > 10
    assert sum(r["pool_segments"] for r in a.values()) > 0
    assert a[320]["source_sta_pool_start_frac"] > 0.5
    # exported as the paper's "STA" agent, which relay_matrix groups apart from plain SAC
    (policy,) = (tmp_path / "whole" / "policies").glob("*.policy")
    meta = checkpoint.load_policy(policy).meta
    assert (meta["method"], meta["name"], meta["algo"]) == ("sta", "sta_s0", "sac")
    # the resumed run continues with the pool it had: the same pool, thresholds and returns
    for step in a:
        for k in a[step]:
            assert a[step][k] == b[step][k], (step, k)

    # checkpoints without buffers (what the study's bundles carry) leave the pool and history
    # out as they leave the replay buffer: the resumed run refills an empty pool and finishes
    never = tmp_path / "never"
    train.main([*STA_ARGV, "--steps", "160", "--checkpoint-replay", "never", "--out", str(never)])
    train.main(["--resume", str(never), "--steps", "320", "--quiet", "--no-tensorboard"])
    c = rows(never)
    assert sorted(c) == sorted(a) and all(c[t] == a[t] for t in a if t <= 160)
    assert c[200]["source_sta_pool_size"] < min(10, a[200]["source_sta_pool_size"])
    assert c[320]["source_sta_pool_size"] > 10
    assert (never / "policies" / "sta_s0.policy").is_file()
    # kept beside the checkpoints instead ("local": the study's, on a machine still warm), the
    # pool and history come back on resume: the uninterrupted run's pool, thresholds, returns
    local = tmp_path / "local"
    train.main([*STA_ARGV, "--steps", "160", "--checkpoint-replay", "local", "--out", str(local)])
    train.main(["--resume", str(local), "--steps", "320", "--quiet", "--no-tensorboard"])
    d = rows(local)
    assert all(d[t] == a[t] for t in a)
    # the t-SNE of the pool reads it from the last checkpoint, where there is one to read
    from relayjax.analysis import tsne

    pool = tsne.load_sta_pool(whole)
    assert pool["obs"].shape[0] == a[320]["source_sta_pool_size"] == pool["score"].shape[0]
    with pytest.raises(ValueError, match="leave out the STA pool"):
        tsne.load_sta_pool(never)


@pytest.mark.slow
def test_sac_training_chunk_with_sta_makes_no_host_transfer():
    from relayjax import sources, train

    args = train.build_parser().parse_args(STA_ARGV)
    source = sources.SourceSpec.from_args(args)
    spec = train.make_spec("hopper", "sac", 1, 40, "tiny", TINY, source, evals=0)
    pop = train.build_population(spec)
    state = pop.init(pop.keys)
    state, _ = pop.chunk(state)  # compile (and a first chunk) outside the guard
    jax.block_until_ready(state)
    with jax.transfer_guard("disallow"):
        state, metrics = pop.chunk(state)
        jax.block_until_ready((state, metrics))
    assert isinstance(pop.source, STASource)
    assert float(metrics["source_sta_epoch"][0]) >= 2


# ------------------------------------------------------------------------------ the authors' rules


def test_rule_3_ranks_as_a_plain_python_reference():
    """choice_rank('q_rate') picks what gsac2.py's rule 3 picks: the largest -Q / x with
    x = 100 * score / lambda (written here from its description, in plain Python)."""
    from relayjax.sta import choice_rank

    rng = np.random.default_rng(0)
    lam = 50
    values = rng.normal(300.0, 100.0, (200, 5)).astype(np.float32)
    scores = rng.uniform(20.0, 300.0, (200, 5)).astype(np.float32)
    rank = np.asarray(choice_rank("q_rate", jnp.asarray(values), jnp.asarray(scores), lam))
    for v_row, s_row, r_row in zip(values, scores, rank, strict=True):
        rule3 = [-float(v) / (float(s) * 100.0 / lam) for v, s in zip(v_row, s_row, strict=True)]
        assert int(np.argmin(r_row)) == int(np.argmax(rule3))
    # the text's rule: the lowest value; non-positive rates rank last under q_rate
    assert np.array_equal(np.asarray(choice_rank("q", jnp.asarray(values), scores, lam)), values)
    bad = choice_rank("q_rate", jnp.asarray([[1.0, 5.0]]), jnp.asarray([[0.0, 10.0]]), lam)
    assert int(jnp.argmin(bad)) == 1


def test_sampling_density_and_first_states_of_a_segment():
    """About keep_prob of the scored states are admitted; none of a segment's first
    skip_first states (prev is the segment's state ep_length - 1)."""
    b, lam = 256, 2
    src = source(lam=lam, capacity=1 << 15, sample_prob=0.1, skip_first=3)
    st = open_gate(src.init(jax.random.PRNGKey(0)))
    obs = jax.jit(src.observe)
    steps = 40
    for c in range(steps):  # every env's segment started at step 0: ep_length = c + 1
        markers = np.full((b,), 1000 * c) + np.arange(b)
        st = obs(st, snaps(markers), trans([1.0] * b, ep_length=[c + 1] * b))
    p = src.pool_contents(st)
    step_of = (p["obs"][:, 0] // 1000).astype(int)
    assert step_of.min() >= 3  # states 0, 1, 2 of the segment never
    scored = b * (steps - lam + 1 - 3)  # windows complete for states 3 .. steps - lam
    assert abs(len(step_of) / scored - 0.1) < 0.02
    m = src.metrics(st)
    assert float(m["sta_pool_seen"]) == len(step_of)


def test_reservoir_keeps_old_states_and_replaces_dead_rows_first():
    cap, b, steps = 64, 4, 400
    ages = {}
    for evict in ("fifo", "reservoir"):
        src = source(lam=1, capacity=cap, evict=evict)
        st = open_gate(src.init(jax.random.PRNGKey(1)))
        obs = jax.jit(src.observe)
        for c in range(steps):
            st = obs(st, snaps([c] * b), trans([1.0] * b))
        m = src.metrics(st)
        assert int(st.pool.size) == cap and float(m["sta_pool_seen"]) == b * steps
        ages[evict] = (float(m["sta_pool_oldest_step"]), float(m["sta_pool_median_step"]))
    # FIFO keeps the latest cap / b = 16 steps; the reservoir a sample of the whole run
    assert ages["fifo"][0] >= b * (steps - cap // b)
    assert ages["reservoir"][0] < b * 50 and ages["reservoir"][1] < b * steps * 0.75
    # a dead row (score * gamma < omega_max) goes before any live one
    src = source(lam=1, capacity=4, evict="reservoir", gamma=1.0)
    st = fill_pool(src, src.init(jax.random.PRNGKey(0)), [1, 2, 3, 4], [5.0, 0.5, 5.0, 5.0], 1.0)
    st = st.replace(omega=jnp.asarray(-jnp.inf, jnp.float32))
    st = jax.jit(src.observe)(st, snaps([9]), trans([7.0]))
    assert sorted(pool_rows(src, st)) == [1, 3, 4, 9]


def test_age_metrics_of_a_hand_made_pool():
    src = source(capacity=8)
    st = src.init(jax.random.PRNGKey(0))
    m = sta_pool.age_metrics(st.pool)
    assert np.isnan(float(m["sta_pool_oldest_step"]))
    st = fill_pool(src, st, [1, 2, 3, 4, 5], [1.0] * 5, 0.0)
    st = st.replace(
        pool=st.pool.replace(step=st.pool.step.at[:5].set(jnp.array([50, 10, 40, 20, 30])))
    )
    m = sta_pool.age_metrics(st.pool)
    assert (float(m["sta_pool_oldest_step"]), float(m["sta_pool_median_step"])) == (10.0, 30.0)


def _pool_segment(src, st, rewards, replaced=False):
    """One env: the plan picks pool row 0, the env's segment ends (truncated) so it restarts
    there, then plays len(rewards) steps of its pool segment."""
    env = fake_env_state(1)
    plan_up = jax.jit(src.plan_and_update, static_argnums=3)
    obs = jax.jit(src.observe)
    plan, st = plan_up(st, env, jax.random.PRNGKey(0), value_of_marker)
    assert bool(plan.use_pool[0])
    st = obs(st, snaps([0]), trans([0.0], truncated=[True]))
    if replaced:  # row 0 written over by a later state
        st = st.replace(pool=st.pool.replace(step=st.pool.step.at[0].set(77)))
    for i, r in enumerate(rewards):
        _, st = plan_up(st, env, jax.random.PRNGKey(i + 1), value_of_marker)
        st = obs(st, snaps([50 + i]), trans([r], ep_length=[i + 1], from_pool=[True]))
    return st


def test_rescoring_raises_the_row_by_its_segment_first_lambda_minus_1_rewards():
    lam = 4
    src = source(lam=lam, p0=1.0, rescore=True, capacity=8)
    base = fill_pool(src, src.init(jax.random.PRNGKey(0)), [5], [10.0], omega_max=0.0)
    # the segment's first lam - 1 = 3 rewards sum to 12 > 10: raised; the 4th reward is not in
    st = _pool_segment(src, base, [4.0, 4.0, 4.0, 100.0])
    assert float(st.pool.score[0]) == pytest.approx(12.0)
    assert float(st.cur.rescored) == 1.0
    # a poorer segment never lowers it; a row replaced since is left alone
    assert float(_pool_segment(src, base, [1.0, 1.0, 1.0]).pool.score[0]) == pytest.approx(10.0)
    st = _pool_segment(src, base, [9.0, 9.0, 9.0], replaced=True)
    assert float(st.pool.score[0]) == pytest.approx(10.0)
    # a segment that ends before lambda - 1 steps: nothing
    assert float(_pool_segment(src, base, [9.0, 9.0]).pool.score[0]) == pytest.approx(10.0)
    # off: the score stays
    off = source(lam=lam, p0=1.0, rescore=False, capacity=8)
    base_off = fill_pool(off, off.init(jax.random.PRNGKey(0)), [5], [10.0], omega_max=0.0)
    assert float(_pool_segment(off, base_off, [9.0] * 3).pool.score[0]) == pytest.approx(10.0)


def test_authors_rules_are_the_defaults():
    src = STASource(layout=LAYOUT)
    assert (src.choice, src.evict, src.rescore, src.skip_first, src.min_pool) == (
        "q_rate",
        "reservoir",
        True,
        10,
        2000,
    )
    assert src.keep_prob == pytest.approx(1 / 50)
    with pytest.raises(ValueError, match="rescore needs score 'sum'"):
        STASource(layout=LAYOUT, score="avg", horizon=100)
    with pytest.raises(ValueError, match="evict 'lifo'"):
        source(evict="lifo")
    with pytest.raises(ValueError, match=r"sample_prob must be in \(0, 1\], got 0.0"):
        source(sample_prob=0.0)
