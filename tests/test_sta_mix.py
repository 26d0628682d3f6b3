"""relayjax.sta_mix through the training CLI's reset-source flags: `--sta --init-states FILE
--init-states-frac P` restarts a share P of ended segments from the file's states, the rest as
STA plans; the files' segments never re-score an STA pool row."""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import relay, resets, rollout, sources
from relayjax.envs import snapshot
from relayjax.sta_mix import STAMixSource

pytestmark = pytest.mark.cheap_compile

MARK = 7777  # the files' states carry this time index, d0's start at 0


def parse(*argv: str) -> sources.SourceSpec:
    p = argparse.ArgumentParser()
    sources.add_source_args(p)
    return sources.SourceSpec.from_args(p.parse_args(list(argv)))


@pytest.fixture(scope="module")
def state_file(tmp_path_factory, pendulum):
    """16 d0 states of the pendulum, marked by their time index, as a relay state file."""
    keys = jax.random.split(jax.random.PRNGKey(3), 16)
    snaps = jax.vmap(lambda k: snapshot(pendulum.reset(k), MARK))(keys)
    snaps = jax.tree.map(np.asarray, snaps)
    n = len(snaps)
    states = relay.StateSet(
        snapshots=snaps,
        episode=np.arange(n, dtype=np.int32),
        time=np.full(n, MARK, np.int32),
        rewards_after=np.zeros((n, 4), np.float32),
        episode_returns=np.zeros(n, np.float32),
        episode_lengths=np.full(n, 1000, np.int32),
        kept=np.ones(n, bool),
        meta={"agent": "marked", "env": pendulum.name},
    )
    path = tmp_path_factory.mktemp("mix") / "marked.npz"
    relay.save_states(path, states)
    return path


STA_SMALL = ["--sta-capacity", "64", "--sta-history", "256", "--sta-lambda", "5"]
STA_SMALL += ["--sta-min-pool", "64"]


def test_flags(pendulum, state_file):
    with pytest.raises(ValueError, match="give the share of restarts from them with"):
        sources.build_source(pendulum, parse("--sta", "--init-states", str(state_file)))
    with pytest.raises(ValueError, match="--init-states-frac need"):
        sources.build_source(pendulum, parse("--sta", "--init-states-frac", "0.5"))
    with pytest.raises(ValueError, match="--init-states-frac need"):
        sources.build_source(
            pendulum, parse("--init-states", str(state_file), "--init-states-frac", "0.5")
        )
    with pytest.raises(ValueError, match="--naive-eta need"):
        argv = ["--sta", "--init-states", str(state_file), "--init-states-frac", "0.5"]
        sources.build_source(pendulum, parse(*argv, "--naive-eta", "0.5"))
    with pytest.raises(ValueError, match=r"--init-states-frac must be in \[0, 1\], got 1.5"):
        argv = ["--sta", "--init-states", str(state_file), "--init-states-frac", "1.5"]
        sources.build_source(pendulum, parse(*argv))
    argv = ["--sta", "--init-states", str(state_file), "--init-states-frac", "0.25"]
    src = sources.build_source(pendulum, parse(*argv, *STA_SMALL))
    assert isinstance(src, STAMixSource) and src.frac == 0.25 and len(src.files) == 16
    assert src.method == "sta+states" and "16 states of marked" in src.describe()


def test_restarts_come_from_the_file_at_the_stated_rate(pendulum, state_file):
    frac, b, steps = 0.3, 64, 120
    argv = ["--sta", "--init-states", str(state_file), "--init-states-frac", str(frac)]
    # STA's pool never gets ready (min_pool = capacity), so the others restart from d0
    src = sources.build_source(pendulum, parse(*argv, *STA_SMALL, "--pool-steps", "5"))
    env = pendulum
    act = lambda obs, key: jax.random.uniform(key, obs.shape[:-1] + (1,), minval=-1, maxval=1)  # noqa: E731
    value = lambda obs: jnp.zeros(obs.shape[:-1])  # noqa: E731

    @jax.jit
    def run(key):
        k0, k1, k2 = jax.random.split(key, 3)
        carry = rollout.RolloutState(resets.init(env, k0, b), src.init(k1))
        return rollout.collect(env, src, act, value, carry, k2, steps)[1]

    trans = jax.tree.map(np.asarray, run(jax.random.PRNGKey(0)))
    start = trans.ep_length[1:] == 1  # restarts (step 0 holds the envs' first d0 starts)
    t = trans.t[1:][start]
    assert set(np.unique(t)) <= {0, MARK}
    n, k = t.size, int((t == MARK).sum())
    assert n > 500  # the random pendulum falls within a few steps
    assert abs(k / n - frac) < 4 * np.sqrt(frac * (1 - frac) / n), (k, n)
    # a file segment lasts L_r = 5 steps at most and is marked as a pool segment
    from_file = trans.t == MARK
    assert trans.from_pool[from_file & (trans.ep_length == 1)].all()
    assert trans.ep_length[trans.from_pool].max() <= 5


def test_file_rows_never_rescore_an_sta_row(pendulum, state_file):
    argv = ["--sta", "--init-states", str(state_file), "--init-states-frac", "0.5"]
    src = sources.build_source(
        pendulum, parse(*argv, *STA_SMALL[:-2], "--sta-min-pool", "1", "--pool-p0", "1.0")
    )
    assert src.sta.rescores
    st = src.init(jax.random.PRNGKey(0))
    pool = st.sta.pool
    # a full STA pool, every row eligible (t = 0, where the file's rows carry MARK)
    sta = st.sta.replace(
        pool=pool.replace(size=jnp.asarray(64, jnp.int32), score=jnp.ones_like(pool.score)),
        omega_max=jnp.asarray(0.0, jnp.float32),
    )
    env_state = resets.init(pendulum, jax.random.PRNGKey(1), 256)
    plan, new = src.plan_and_update(
        st.replace(sta=sta), env_state, jax.random.PRNGKey(2), lambda o: jnp.zeros(o.shape[0])
    )
    plan_t, origin = np.asarray(plan.snapshot.t), np.asarray(new.sta.hist.next_origin[:256])
    assert np.asarray(plan.use_pool).all()  # p0 = 1: every env restarts from one pool or other
    file_rows = plan_t == MARK
    assert 0 < file_rows.sum() < 256
    assert (origin[file_rows] == 0).all() and (origin[~file_rows] > 0).all()
