"""relayjax.search on Hopper with the zoo's agents: from a SAC stranger's states, where its own
PPO agent never falls within 100 steps, the search finds states where it does while the SAC
stranger survives them, and writes a state file every tool reads."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from relayjax import checkpoint, naive, relay, search, sources
from relayjax.envs import make_env
from relayjax.relay import RelayResult
from relayjax.zoo import specs as zoo_specs

SEARCH_ARGV = [
    "--test", "zoo:hopper/ppo_s200", "--reference", "zoo:hopper/sac_s1",
    "--seeds", "zoo:hopper/sac_s1", "--max-seeds", "8", "--length", "100",
    "--perturb-steps", "10", "--epsilon", "0.5", "--candidates", "8", "--iterations", "2",
]  # fmt: skip


def test_config_errors_and_the_score():
    with pytest.raises(ValueError, match="search epsilon = 0.0 is out of range"):
        search.SearchConfig(epsilon=0.0)
    with pytest.raises(ValueError, match="search candidates = 1"):
        search.SearchConfig(candidates=1)
    assert search.SearchConfig(candidates=32, elite_frac=0.125).elites == 4

    def result(term, length, ret):
        z = np.zeros((1, 3))
        return RelayResult(np.array(term), np.array(length), np.array(ret, float), z, z, (10,))

    test = result([True, True, False, False], [3, 8, 10, 10], [1.0, 2.0, 50.0, 20.0])
    ref = result([False, False, False, True], [10] * 4, [9.0] * 4)
    s = search._score(test, ref, np.array([True, True, True, True]), 10)
    # an earlier failure beats a later one, any failure beats surviving, a lower return beats
    # a higher one, and a state the reference fell from is out
    assert s[0] > s[1] > s[2] and s[3] == -np.inf


@pytest.mark.slow
def test_search_finds_states_the_test_agent_fails_from_and_the_reference_survives(tmp_path):
    out = tmp_path / "searched.npz"
    assert search.main(SEARCH_ARGV + ["--out", str(out)]) == 0
    env = make_env("hopper")
    states = relay.load_states(out, env)
    meta = states.meta
    assert meta["source"] == "relayjax.search" and meta["search_test"] == "ppo_s200"
    assert meta["seeds_test_failure_rate"] == 0.0  # it stands from every seed itself
    assert len(states) >= 1  # ... but not from every state near them
    # the constraint, on every returned state: the reference's own replay of them passed
    assert states.passed.all() and meta["reference_failure_rate"] == 0.0
    test = checkpoint.load_policy("zoo:hopper/ppo_s200")
    ref = checkpoint.load_policy("zoo:hopper/sac_s1")
    again = relay.relay_evaluate([test, ref], states.snapshots, 100, env=env)
    assert again[0].terminated.all() and not again[1].terminated.any()
    assert list(again[0].length) == meta["test_failure_step"]
    # the naive method's pool (a reset source built from searched states) takes the file
    src = naive.NaiveSource.from_files(env, [out], eta=1.0, p0=0.9, segment_steps=100)
    assert src.describe()


def test_settings_record_the_method_and_its_fields():
    with pytest.raises(ValueError, match="search method 'adam'; choose one of cem, grad"):
        search.SearchConfig(method="adam")
    with pytest.raises(ValueError, match="search horizon = 0 is out of range"):
        search.SearchConfig(method="grad", horizon=0)
    cem = search.SearchConfig().settings()
    grad = search.SearchConfig(method="grad").settings()
    assert cem["method"] == "cem" and "elite_frac" in cem and "horizon" not in cem
    assert grad["method"] == "grad" and "horizon" in grad and "elite_frac" not in grad


def weakened(policy: checkpoint.Policy, scale: float) -> checkpoint.Policy:
    """`policy` with its output layer scaled by `scale`: the same gait, with weaker actions."""
    head = sorted(policy.params["params"])[-1]
    params = {"params": dict(policy.params["params"])}
    params["params"][head] = {k: v * scale for k, v in params["params"][head].items()}
    meta = {**policy.meta, "name": f"{policy.name}_x{scale}"}
    return checkpoint.Policy(meta=meta, params=params, normalizer=policy.normalizer)


@pytest.mark.slow
def test_grad_search_finds_states_a_weak_agent_fails_from(tmp_path):
    env = make_env("hopper")
    ref = checkpoint.load_policy("zoo:hopper/sac_s1")
    test = weakened(ref, 0.4)
    seeds = relay.load_states(zoo_specs.expand_state_files(["zoo:hopper/sac_s1"])[0], env)
    seeds = seeds.snapshots.take(np.arange(8))
    cfg = search.SearchConfig(
        method="grad", length=100, perturb_steps=10, epsilon=0.5, candidates=8, iterations=2,
        grad_steps=3, horizon=20,
    )  # fmt: skip
    res = search.search(env, test, ref, seeds, cfg)
    assert res.found >= 1
    assert res.env_steps > 2 * 8 * 100 + 2 * 8 * 8 * (10 + 200)  # the surrogate's steps too
    out = tmp_path / "grad.npz"
    relay.save_states(out, search.to_state_set(env, res, ref, test, cfg))
    states = relay.load_states(out, env)
    assert states.meta["search_method"] == "grad" and states.meta["search"]["horizon"] == 20
    # the constraint on every returned state: the reference's own replay, and again here
    assert states.passed.all() and states.meta["reference_failure_rate"] == 0.0
    again = relay.relay_evaluate([test, ref], states.snapshots, 100, env=env)
    assert again[0].terminated.all() and not again[1].terminated.any()
    # so the weak agent fails from every returned state, far more often than from the seeds
    assert again[0].terminated.mean() > res.seeds_test_failure_rate
    # training takes the file: the naive method's pool, or mixed into STA's restarts
    for argv in (["--init-states", str(out)], ["--sta", "--init-states", str(out)]):
        p = argparse.ArgumentParser()
        sources.add_source_args(p)
        args = p.parse_args(argv + (["--init-states-frac", "0.5"] if "--sta" in argv else []))
        src = sources.build_source(env, sources.SourceSpec.from_args(args))
        assert src.method == ("sta+states" if "--sta" in argv else "naive")
