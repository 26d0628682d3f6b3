"""Ordinary evaluation of exported policies (`relayjax.evaluate`): the Wilson interval on
hand-computed cases; the batched, chunked evaluation of several policies agrees with
`rollout.evaluate` of each alone and does not depend on how the policies are chunked (the last
chunk padded); the CLI end to end on two zoo agents, and its errors. Three short Hopper programs
are compiled (chunks of 1, 2 and 3 policies), with XLA's cheap CPU passes."""

import json
import math

import jax
import numpy as np
import pytest

from relayjax import checkpoint, evaluate, rollout, zoo
from relayjax.envs import make_env

pytestmark = pytest.mark.cheap_compile

EPISODES, STEPS = 3, 30


def test_wilson_interval_on_hand_computed_cases():
    # k = 0 of 10: (0, z^2/n / (1 + z^2/n)) = (0, 0.2775); 5 of 10: 0.5 -+ 0.2634
    lo, hi = evaluate.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753, abs=1e-4)
    lo, hi = evaluate.wilson_interval(5, 10)
    assert (lo, hi) == pytest.approx((0.23659, 0.76341), abs=1e-4)
    # symmetric in failures and successes, and narrower with more episodes at the same rate
    for k, n in [(1, 7), (3, 100), (100, 100)]:
        lo, hi = evaluate.wilson_interval(k, n)
        lo2, hi2 = evaluate.wilson_interval(n - k, n)
        assert lo == pytest.approx(1 - hi2) and hi == pytest.approx(1 - lo2)
        assert 0.0 <= lo <= k / n <= hi <= 1.0
    assert np.diff(evaluate.wilson_interval(20, 1000)) < np.diff(evaluate.wilson_interval(2, 100))
    with pytest.raises(ValueError, match="n >= 1"):
        evaluate.wilson_interval(0, 0)


@pytest.fixture(scope="module")
def hopper_policies():
    files = zoo.policy_files("hopper")[:3]  # two SAC agents and one STA agent
    return make_env("hopper"), [checkpoint.load_policy(f) for f in files]


@pytest.mark.slow
def test_batched_evaluation_agrees_with_each_policy_alone_and_with_any_chunking(hopper_policies):
    env, pols = hopper_policies
    whole = evaluate.evaluate_policies(env, pols, EPISODES, STEPS, seed=3)
    # max_batch 6 = two policies a call: chunks [0, 1] and [2, padded with a copy of 2]
    chunked = evaluate.evaluate_policies(env, pols, EPISODES, STEPS, seed=3, max_batch=6)
    for a, b in zip(whole, chunked, strict=True):
        assert a.ret.shape == (EPISODES,)
        np.testing.assert_allclose(a.ret, b.ret, rtol=1e-4)
        np.testing.assert_array_equal(a.terminated, b.terminated)
    # each policy alone through the training loop's own evaluation, same key: same episodes
    p = pols[0]
    act = checkpoint.act_fn(p.meta)
    alone = rollout.evaluate(
        env, lambda obs: act(p.params, p.normalizer, obs), jax.random.PRNGKey(3), EPISODES, STEPS
    )
    assert float(alone["eval_return"]) == pytest.approx(float(whole[0].ret.mean()), rel=1e-4)
    assert float(alone["eval_failure_rate"]) == float(whole[0].terminated.mean())
    # the agents differ, so their returns on the same starts do
    assert not np.allclose(whole[0].ret, whole[2].ret)
    with pytest.raises(ValueError, match="do not fit --max-batch"):
        evaluate.evaluate_policies(env, pols, EPISODES, STEPS, max_batch=EPISODES - 1)


def test_cli_writes_per_agent_and_per_method_tables(tmp_path, capsys):
    out = tmp_path / "ev"
    argv = ["zoo:hopper/sac", "--episodes", str(EPISODES), "--steps", str(STEPS)]
    assert evaluate.main([*argv, "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "sac_s0" in printed and "sac_s1" in printed and "failure % (95% CI)" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == EPISODES and summary["steps"] == STEPS
    agents, methods = summary["agents"], summary["methods"]
    assert [a["agent"] for a in agents] == ["sac_s0", "sac_s1"]
    assert [m["method"] for m in methods] == ["sac"] and methods[0]["episodes"] == 2 * EPISODES
    assert methods[0]["return_mean"] == pytest.approx(np.mean([a["return_mean"] for a in agents]))
    ep = np.load(out / "episodes.npz")
    assert ep["returns"].shape == (2, EPISODES) and ep["terminated"].dtype == bool
    assert ep["returns"][0].mean() == pytest.approx(agents[0]["return_mean"], rel=1e-6)
    for f in ("evaluation.csv", "evaluation_by_method.csv"):
        assert (out / f).is_file()
    # the tables printed are evaluation.md's, under the step limit given
    report = (out / "evaluation.md").read_text()
    assert report in printed and f"up to {STEPS} steps" in report
    # the training run's own last evaluation is shown beside ours
    assert math.isfinite(agents[0]["train_eval_return"]) and agents[0]["train_eval_episodes"] > 0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["zoo:hopper/sac", "zoo:walker2d/sac"], "different envs"),
        (["zoo:hopper/sac", "--episodes", "0"], "must be >= 1"),
        (["zoo:hopper/sac", "--max-batch", "0"], "--max-batch 0"),
        (["no/such/run"], "no such file"),
    ],
)
def test_cli_errors_name_the_bad_value(argv, message, capsys):
    assert evaluate.main([*argv, "--no-progress"]) == 2
    assert message in capsys.readouterr().err


def test_reuse_keeps_the_episodes_out_holds_and_plays_only_the_new_policies(tmp_path):
    out = tmp_path / "ev"
    kw = dict(episodes=EPISODES, steps=STEPS, out=out, progress=False)
    first = evaluate.evaluate(["zoo:hopper/sac"], **kw)
    assert first.reused == 0 and {r.device for r in first.results} == {"cpu"}
    # mark sac_s0's stored episodes, so that a reused row shows it came from the file
    ep = dict(np.load(out / "episodes.npz"))
    ep["returns"] = ep["returns"] + np.array([[1000.0], [0.0]], np.float32)
    np.savez(out / "episodes.npz", **ep)
    marked = float(ep["returns"][0].mean())
    grown = evaluate.evaluate(["zoo:hopper/sac", "zoo:hopper/sta"], reuse=True, **kw)
    assert grown.reused == 2
    rows = {a["agent"]: a for a in json.loads((out / "summary.json").read_text())["agents"]}
    assert set(rows) == {"sac_s0", "sac_s1", "sta_s0", "sta_s1"}
    assert rows["sac_s0"]["return_mean"] == pytest.approx(marked)
    # the STA agents played now, on the same starts: their returns are their own
    assert rows["sta_s0"]["return_mean"] != rows["sac_s0"]["return_mean"]
    assert np.load(out / "episodes.npz")["returns"].shape == (4, EPISODES)
    # other settings (here the seed of the starts) reuse nothing; without reuse, nothing either
    again = evaluate.evaluate(["zoo:hopper/sac"], reuse=True, seed=1, **kw)
    assert again.reused == 0 and again.results[0].returns.mean() < marked - 500
    assert evaluate.evaluate(["zoo:hopper/sac"], **kw).reused == 0
