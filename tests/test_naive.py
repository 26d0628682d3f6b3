"""The naive method's pool on hand-made state files: top episodes by return, N_a files, uniform
restarts with probability p0 and segments of L_r steps."""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import relay, sources, zoo
from relayjax.envs import Snapshot
from relayjax.naive import NaiveSource, top_episode_states
from relayjax.resets import EnvState, Transition


def state_set(env, returns, kept_eps, per_episode, marker0, agent="a", env_name=None):
    """A relay StateSet: `per_episode` states of each episode in kept_eps; obs[0] = a marker."""
    spec = env.snapshot_spec()
    episode = np.repeat(np.asarray(kept_eps, np.int32), per_episode)
    n = episode.shape[0]
    fields = {
        k: np.zeros((n,) + tuple(getattr(spec, k).shape), getattr(spec, k).dtype)
        for k in ("qpos", "qvel", "ctrl", "qacc_warmstart", "xpos", "xquat", "obs", "t")
    }
    fields["obs"][:, 0] = marker0 + np.arange(n)
    m = len(returns)
    kept = np.zeros(m, bool)
    kept[list(kept_eps)] = True
    return relay.StateSet(
        snapshots=Snapshot(**fields),
        episode=episode,
        time=np.full(n, 3, np.int32),
        rewards_after=np.zeros((n, 4), np.float32),
        episode_returns=np.asarray(returns, np.float32),
        episode_lengths=np.full(m, 1000, np.int32),
        kept=kept,
        meta={"agent": agent, "env": env_name or env.name},
    )


RETURNS = [5.0, 80.0, 10.0, 70.0, 60.0, 1.0, 50.0, 2.0]  # ranking: 1, 3, 4, 6, 2, 0, 7, 5


def test_top_episodes_by_return(hopper):
    s = state_set(hopper, RETURNS, kept_eps=[1, 3, 4, 6], per_episode=2, marker0=0)
    idx, warn = top_episode_states(s, 0.25)  # 2 of 8 episodes: 1 and 3
    assert warn is None
    assert sorted(s.episode[idx].tolist()) == [1, 1, 3, 3]
    idx, warn = top_episode_states(s, 0.5)
    assert warn is None and len(idx) == 8
    # top 0.75 = 6 episodes, but the file only holds states of 4 of them
    idx, warn = top_episode_states(s, 0.75)
    assert len(idx) == 8 and "2 of which have no states" in warn
    with pytest.raises(ValueError, match="eta_naive must be in"):
        top_episode_states(s, 0.0)


def test_pool_of_several_files_through_the_cli(hopper, tmp_path):
    a = state_set(hopper, RETURNS, [1, 3, 4, 6], 2, marker0=100, agent="a")
    b = state_set(hopper, RETURNS[::-1], [1, 4, 3, 6], 1, marker0=200, agent="b")
    paths = [relay.save_states(tmp_path / "a.npz", a), relay.save_states(tmp_path / "b.npz", b)]
    parser = argparse.ArgumentParser()
    sources.add_source_args(parser)
    args = parser.parse_args(
        ["--init-states", *map(str, paths), "--naive-eta", "0.25", "--pool-steps", "7"]
    )
    src = sources.build_source(hopper, sources.SourceSpec.from_args(args))
    assert isinstance(src, NaiveSource)
    assert src.num_agents == 2 and src.segment_steps == 7 and src.p0 == 0.9
    # a: episodes 1 and 3 (2 states each); b (reversed returns): episodes 6 and 4, 1 state each
    assert sorted(np.asarray(src.pool.obs)[:, 0].tolist()) == [100, 101, 102, 103, 201, 203]
    assert src.metrics(src.init(jax.random.PRNGKey(0)))["naive_agents"] == 2.0
    # the source's identity follows the pool's content (jit caches must not mix two pools)
    other = NaiveSource.from_state_sets(hopper, [a, b], eta=0.5, segment_steps=7)
    assert other != src and hash(other) != hash(src)
    same = NaiveSource.from_state_sets(hopper, [a, b], eta=0.25, segment_steps=7)
    assert same == src


def test_bad_files_are_refused_with_a_clear_error(hopper, tmp_path):
    w = state_set(hopper, RETURNS, [1, 3], 1, marker0=0, env_name="walker2d")
    with pytest.raises(ValueError, match="states of env 'walker2d'.*'hopper'"):
        NaiveSource.from_state_sets(hopper, [w])
    s = state_set(hopper, RETURNS, [1, 3], 1, marker0=0)
    s.snapshots = s.snapshots.replace(qpos=np.zeros((2, 9), np.float32))
    with pytest.raises(ValueError, match="qpos has shape"):
        NaiveSource.from_state_sets(hopper, [s])
    parser = argparse.ArgumentParser()
    sources.add_source_args(parser)
    args = parser.parse_args(["--init-states", str(tmp_path / "missing.npz")])
    with pytest.raises(FileNotFoundError, match="^no state file"):
        sources.build_source(hopper, sources.SourceSpec.from_args(args))
    args = parser.parse_args(["--naive-eta", "0.5"])
    with pytest.raises(ValueError, match="--naive-eta need --sta or --init-states"):
        sources.build_source(hopper, sources.SourceSpec.from_args(args))


def test_uniform_restarts_with_p0_and_L_r(hopper):
    s = state_set(hopper, RETURNS, [1, 3, 4, 6], 1, marker0=0)
    src = NaiveSource.from_state_sets(hopper, [s], eta=0.5, p0=0.8, segment_steps=9)
    st = src.init(jax.random.PRNGKey(0))
    b = 6000
    z = jnp.zeros((b,), jnp.int32)
    env_state = EnvState(None, z, z, z, jnp.zeros((b,)), jnp.zeros((b,), bool), None)
    plan = jax.jit(src.plan, static_argnums=3)(st, env_state, jax.random.PRNGKey(1), None)
    assert float(jnp.mean(plan.use_pool)) == pytest.approx(0.8, abs=0.03)
    assert np.all(np.asarray(plan.limit) == 9)
    markers = np.asarray(plan.snapshot.obs[:, 0])
    for m in range(4):
        assert float(np.mean(markers == m)) == pytest.approx(0.25, abs=0.03)
    # starts are counted at the first step of each segment
    tr = Transition(
        obs=jnp.zeros((4, 11)),
        action=jnp.zeros((4, 3)),
        reward=jnp.zeros((4,)),
        next_obs=jnp.zeros((4, 11)),
        terminated=jnp.zeros((4,), bool),
        truncated=jnp.zeros((4,), bool),
        ep_return=jnp.zeros((4,)),
        ep_length=jnp.asarray([1, 1, 1, 2]),
        from_pool=jnp.asarray([True, True, False, True]),
        t=jnp.zeros((4,), jnp.int32),
    )
    st = src.observe(st, None, tr)
    assert float(src.metrics(st)["naive_pool_start_frac"]) == pytest.approx(2 / 3)


def test_the_zoos_shipped_states_by_spec(hopper):
    parser = argparse.ArgumentParser()
    sources.add_source_args(parser)
    args = parser.parse_args(["--init-states", "zoo:hopper/sac"])
    src = sources.build_source(hopper, sources.SourceSpec.from_args(args))
    assert isinstance(src, NaiveSource) and src.num_agents == 2
    files = zoo.state_files("hopper", "sac")
    want = sum(len(top_episode_states(relay.load_states(f), 0.75)[0]) for f in files)
    assert np.asarray(src.pool.obs).shape[0] == want > 0
