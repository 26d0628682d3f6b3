"""The reproduction study end to end on the tiny preset: every stage's output (the ordinary
evaluation too), study.md with both claims, a second call that recomputes nothing, a budget
stop, and a bundle that round-trips."""

import dataclasses
import json
import os
import re
import shutil
import tarfile
import time

import numpy as np
import pytest

from relayjax import checkpoint, evaluate, relay, study, train, zoo
from relayjax.analysis import ablations
from relayjax.tables import read_csv

# One stranger algorithm with two seeds (each the other's stranger, so Q detection has pairs): a
# second algorithm (PPO) goes through the same stages and only adds its compiles (about 4 of the
# suite's minutes on the 2-core CPU); a seed more costs only steps. PPO strangers through the CLI
# into relay_matrix are covered by tests/test_train_cli.py.
ARGS = ["--env", "hopper", "--preset", "tiny", "--seeds", "2", "--algos", "sac", "--quiet"]


def _forbid_work(monkeypatch):
    """Any training or relay rollout from here on fails the test."""

    def boom(*a, **k):
        raise AssertionError("the study recomputed something that was cached")

    for mod, name in (
        (train, "train"),
        (train, "resume"),
        # each under the package's name and in its own module, where the package's code calls it
        (relay, "sample_states"),
        (relay.generate, "sample_states"),
        (relay, "reference_replay"),
        (relay.generate, "reference_replay"),
        (relay, "iter_relay_chunks"),
        (relay.evaluate, "iter_relay_chunks"),
        (relay, "relay_evaluate"),
        (relay.evaluate, "relay_evaluate"),
        (evaluate, "evaluate_policies"),
    ):
        monkeypatch.setattr(mod, name, boom)


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    out, bundle = root / "hopper", root / "bundle" / "hopper.tar.gz"
    limits = ["--bundle-part-mib", "14", "--bundle-max-parts", "7", "--bundle-max-mib", "44"]
    assert study.main([*ARGS, "--out", str(out), "--bundle", str(bundle), *limits]) == 0
    return out, bundle


def test_budget_zero_stops_before_training(tmp_path, capsys):
    out = tmp_path / "s"
    bundle = tmp_path / "b.tar.gz"
    assert study.main([*ARGS, "--out", str(out), "--budget-s", "0", "--bundle", str(bundle)]) == 3
    assert study.BUDGET_MESSAGE in capsys.readouterr().out
    assert not (out / "runs").exists()
    assert "partial" in (out / "study.md").read_text()
    with tarfile.open(bundle) as tar:
        assert {"study.json", "study.md"} <= set(tar.getnames())


def test_bad_input_is_one_line(capsys):
    assert study.main([*ARGS, "--out", "x", "--algos", "sac,dqn"]) == 2
    assert "unknown algorithm(s) ['dqn']" in capsys.readouterr().err


def test_sac_joins_every_study_once(tmp_path):
    assert study.study_algos(["td3", "ppo", "td3"]) == ["sac", "td3", "ppo"]
    assert study.study_algos(["ppo", "sac"]) == ["ppo", "sac"]
    notes = []
    config = study.StudyConfig("hopper", tmp_path, preset="tiny", algos=("td3",))
    s = study.Study(config, log=notes.append)
    assert s.config.algos == ("sac", "td3") and "adding sac" in notes[0]


def test_a_study_config_is_frozen_hashable_and_resolves_its_defaults(tmp_path):
    config = study.StudyConfig(
        "hopper", str(tmp_path), preset="tiny", algos=["td3"], overrides_off={"hidden": [32, 32]}
    )
    assert config.out == tmp_path and config.algos == ("td3",)
    assert config.overrides_off == (("hidden", (32, 32)),)  # a list frozen as the config holds it
    assert hash(config) == hash(dataclasses.replace(config)) and config == dataclasses.replace(
        config
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.seeds = 3
    full = config.resolved()
    assert full != config and full.algos == ("sac", "td3")
    off = study.default_config("hopper", "tiny", "sac").total_steps
    on = study.default_config("hopper", "tiny", "ppo").total_steps
    assert full.steps == {"off": off, "on": on} and config.steps == {"off": None, "on": None}
    assert (full.protocol, full.ordinary_episodes, full.agents_per_call) == ("tiny", 4, 1)
    assert full.relay_protocol == (study.TINY_PROTOCOL, True)
    assert full.overrides == {"off": {"hidden": (32, 32)}, "on": {}}
    assert full.resolved() == full
    with pytest.raises(ValueError, match="--jobs must be >= 1, got 0"):
        study.StudyConfig("hopper", tmp_path, jobs=0)
    with pytest.raises(ValueError, match=r"unknown config field\(s\) \['hiden'\] for sac, td3"):
        study.StudyConfig("hopper", tmp_path, preset="tiny", overrides_off={"hiden": 1}).resolved()


def test_family_overrides_reach_every_run_of_the_family_and_typos_fail_first(
    tmp_path, monkeypatch, capsys
):
    seen = {}

    def fake_train(spec, out, **kw):  # records what the study asks for; stops it at SA-PPO
        seen[spec.algo] = dict(spec.overrides)
        if spec.algo == "sappo":
            raise study.BudgetReached("stop")
        return out

    monkeypatch.setattr(train.loop, "train_spec", fake_train)
    sets = ["--set-off-policy", "hidden=32,32", "--set-on-policy", "num_updates_per_batch=3"]
    sets += ["--set-on-policy", "sa_kappa=1"]  # SA-PPO's own field: typed as its float
    args = [*ARGS[:-2], "sac,ppo,sappo", "--quiet", "--out", str(tmp_path / "s"), *sets]
    assert study.main(args) == 3
    assert seen == {
        "sac": {"hidden": (32, 32)},
        "ppo": {"num_updates_per_batch": 3},
        "sappo": {"num_updates_per_batch": 3, "sa_kappa": 1.0},
    }
    assert isinstance(seen["sappo"]["sa_kappa"], float)
    settings = json.loads((tmp_path / "s" / "study.json").read_text())["settings"]
    assert settings["overrides"] == {
        "off": {"hidden": [32, 32]},
        "on": {"num_updates_per_batch": 3, "sa_kappa": 1.0},
    }
    capsys.readouterr()
    seen.clear()
    bad = [*ARGS, "--out", str(tmp_path / "t"), "--set-on-policy", "num_minibatches=3"]
    assert study.main(bad) == 2  # sac only: no on-policy run to apply it to
    assert "no on-policy algorithm" in capsys.readouterr().err
    bad = [*args[:-6], "--set-off-policy", "hiden=32"]
    assert study.main(bad) == 2 and not seen
    assert "--set-off-policy: unknown config field(s) ['hiden'] for sac" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"unknown config field\(s\) \['sa_kappa'\] for ppo"):
        study.family_overrides("hopper", "tiny", ["sac", "ppo"], {"on": {"sa_kappa": 1.0}})
    with pytest.raises(ValueError, match="--set-on-policy for sappo: sa_kappa must be >= 0"):
        study.family_overrides(
            "hopper", "tiny", ["sac", "ppo", "sappo"], {"on": {"sa_kappa": -1.0}}
        )


def test_a_family_preset_gives_its_runs_their_preset_and_budget(tmp_path, monkeypatch):
    seen = {}

    def fake_train(spec, out, **kw):  # records what the study asks for; stops it at SA-PPO
        seen[spec.algo] = (spec.preset, spec.steps, dict(spec.overrides))
        if spec.algo == "sappo":
            raise study.BudgetReached("stop")
        return out

    monkeypatch.setattr(train.loop, "train_spec", fake_train)
    out = tmp_path / "s"
    sets = ["--preset-on-policy", "paper", "--set-on-policy", "num_updates_per_batch=3"]
    args = [*ARGS[:-2], "sac,ppo,sappo", "--quiet", "--out", str(out), *sets]
    assert study.main(args) == 3
    off_steps = study.default_config("hopper", "tiny", "sac").total_steps
    on_steps = study.default_config("hopper", "paper", "ppo").total_steps  # SA-PPO's: 2M
    on = ("paper", on_steps, {"num_updates_per_batch": 3})
    assert seen == {"sac": ("tiny", off_steps, {}), "ppo": on, "sappo": on}
    settings = json.loads((out / "study.json").read_text())["settings"]
    assert settings["presets"] == {"off": "tiny", "on": "paper"}
    assert settings["steps"] == {"off": off_steps, "on": on_steps}
    assert study.family_presets("tiny", on="paper") == {"off": "tiny", "on": "paper"}
    with pytest.raises(ValueError, match="unknown on-policy preset 'fast'; choose one of"):
        study.family_presets("tiny", on="fast")


def test_train_only_trains_one_family_and_leaves_the_rest(tmp_path, monkeypatch):
    seen = []

    def fake_train(spec, out, **kw):  # a finished run: the later call skips it
        seen.append(spec.algo + ("+sta" if spec.source.sta else ""))
        (out / "policies").mkdir(parents=True)
        (out / "summary.json").write_text("{}")
        return out

    monkeypatch.setattr(train.loop, "train_spec", fake_train)
    monkeypatch.setattr(study.pipeline, "is_finished", lambda d: (d / "summary.json").is_file())
    out = tmp_path / "s"
    args = [*ARGS[:-2], "sac,ppo", "--quiet", "--out", str(out)]
    assert study.main([*args, "--train-only", "on"]) == 0 and seen == ["ppo"]
    assert "partial (--train-only on)" in (out / "study.md").read_text()
    stages = json.loads((out / "study.json").read_text())["stages"]
    assert set(stages) == {"train:ppo", "report"} and not stages["report"]["done"]
    seen.clear()
    assert study.main([*args, "--train-only", "off"]) == 0 and seen == ["sac", "sac+sta"]
    with pytest.raises(ValueError, match="unknown --train-only family 'both'"):
        study.StudyConfig("hopper", tmp_path, preset="tiny", train_only="both")


def test_eval_on_host_reaches_new_and_resumed_training_runs(tmp_path, monkeypatch):
    seen = []

    def fake_train(spec, out, **kw):  # a run started, then stopped for the budget
        seen.append(("train", kw["eval_on_host"]))
        out.mkdir(parents=True)
        (out / train.RUN_FILE).write_text("{}")
        raise study.BudgetReached("stop")

    def fake_resume(run_dir, **kw):
        seen.append(("resume", kw["eval_on_host"]))
        return run_dir

    monkeypatch.setattr(train.loop, "train_spec", fake_train)
    monkeypatch.setattr(train.loop, "resume", fake_resume)
    out = tmp_path / "s"
    assert study.main([*ARGS, "--out", str(out), "--eval-on-host", "on"]) == 3
    assert seen == [("train", True)]
    # the next call resumes it (the study hands its run's spec to train.train_once, which
    # takes train.resume for a started run)
    spec = train.make_spec("hopper", "sac", preset="tiny")
    train.train_once(out / "runs" / "sac", spec, eval_on_host=True)
    assert seen[-1] == ("resume", True)
    assert study.build_parser().parse_args([*ARGS, "--out", "x"]).eval_on_host == "off"


def test_an_off_policy_run_without_its_buffer_starts_only_where_it_can_finish(tmp_path):
    def estimate(method, bundle=True, started=False):
        config = study.StudyConfig("hopper", tmp_path, preset="tiny", bundle=bundle and "b.tar.gz")
        s = study.Study(config)
        s.state["stages"] = {
            "train:sac": {"wall_s": 300.0, "done": True},
            "train:ppo": {"wall_s": 900.0, "done": True},  # not off-policy: not a guide
            "train:sta": {"wall_s": 500.0, "done": False},  # unfinished: not a guide
        }
        m = {m.name: m for m in study.methods_of(["sac", "td3", "ppo"])}[method]
        if started:
            (s.run_dir(method) / train.RUN_FILE).parent.mkdir(parents=True, exist_ok=True)
            (s.run_dir(method) / train.RUN_FILE).write_text("{}")
        return s._train_estimate(m)

    base = study.STAGE_ESTIMATE_S["train"]
    assert estimate("td3") == 300.0  # as long as the SAC run took
    assert estimate("sta") == 300.0
    assert estimate("ppo") == base  # its checkpoints carry all it needs
    assert estimate("td3", bundle=False) == base  # buffers stay in the checkpoints
    assert estimate("td3", started=True) == base  # its buffer is lost already
    t = [0.0]
    clock = study.Clock(budget_s=540.0, checkpoint_s=60.0, now=lambda: t[0])  # cap 432 s
    t[0] = 200.0
    with pytest.raises(study.BudgetReached):
        clock.check("train:td3", 400.0)  # fits a call: it waits for one it can finish in
    clock.check("train:td3", 300.0)  # 200 + 300 <= 540
    # too long for any call: 894 s takes 3 calls from a fresh one; started in a tail of at
    # least 894 - 2 x 432 = 30 s (floored to a short stage's 120 s) it takes 3 pieces too
    assert clock.start_needs(894.0) == base
    clock.check("train:td3", 894.0)  # 340 s left: starts in this call's tail
    # 700 s takes 2 calls from a fresh one; 2 pieces from a tail of at least 700 - 432 = 268 s
    assert clock.start_needs(700.0) == 700.0 - 432.0
    t[0] = 300.0
    with pytest.raises(study.BudgetReached):
        clock.check("train:td3", 700.0)  # 240 s left: a third piece; wait for a fresh call
    t[0] = 0.0
    clock.check("train:td3", 1e6)  # a run too long for any call still starts in a fresh one
    assert clock.start_needs(1e6) <= 432.0


def test_training_stops_when_the_next_chunk_might_not_end_in_time(tmp_path):
    clock = study.Clock(budget_s=1000.0, checkpoint_s=60.0)
    cb = clock.train_callback(tmp_path)
    cb({"chunk": 5})  # plenty of time left: go on
    clock.t0 -= 1100.0
    with pytest.raises(study.BudgetReached) as stop:
        cb({"chunk": 6})  # over the budget: stop
    assert isinstance(stop.value, train.StopTraining)  # train checkpoints chunk 6 first
    clock = study.Clock(budget_s=1000.0, checkpoint_s=60.0)
    clock.t0 -= 1000.0 - study.RESERVE_S - 35.0  # 35 s left, no chunk timed yet: ~15 s each
    with pytest.raises(study.BudgetReached):
        clock.train_callback(tmp_path)({"chunk": 1})  # < 2 x 15 + 10
    assert study.Clock(None, 60.0).train_callback(tmp_path) is None

    # once chunks are timed, the margin is two of the longest chunks seen (and the save):
    # short chunks go on close to the end, a long one (an evaluation) stops earlier
    t = [0.0]
    clock = study.Clock(budget_s=1000.0, checkpoint_s=60.0, now=lambda: t[0])
    cb = clock.train_callback(tmp_path)
    for _ in range(3):
        cb({"chunk": 5})
        t[0] += 4.0  # 4 s chunks
    clock.t0 = t[0] - (1000.0 - study.RESERVE_S - 20.0)
    cb({"chunk": 5})  # 20 s left after a 4 s chunk: > 2 x 4 + 10, go on
    t[0] += 20.0
    clock.t0 += 20.0
    with pytest.raises(study.BudgetReached):
        cb({"chunk": 5})  # 20 s left after a 20 s chunk (an evaluation): < 2 x 20 + 10


def test_bundle_keeps_only_the_latest_checkpoint_of_unfinished_runs(tmp_path):
    tree = tmp_path / "tree"

    def touch(rel):
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        (tree / rel).write_text("x")

    for rel in ("runs/a/run.json", "runs/a/summary.json", "runs/a/policies/a_s0.policy"):
        touch(rel)
    for rel in ("runs/a/checkpoints/5/state", "runs/a/tb/seed_0/events", "runs/b/run.json"):
        touch(rel)
    for rel in ("runs/b/checkpoints/2/state", "runs/b/checkpoints/4/state", "matrix/x.npz.tmp"):
        touch(rel)
    touch(f"runs/b/{train.BUFFERS_DIR}/4/state")  # this machine's replay buffers: never packed
    touch("matrix/pairs/p.npz")
    got = {str(p.relative_to(tree)) for p in study.bundle_members(tree)}
    assert got == {
        "runs/a/run.json",
        "runs/a/summary.json",
        "runs/a/policies/a_s0.policy",
        "runs/b/run.json",
        "runs/b/checkpoints/4/state",
        "matrix/pairs/p.npz",
    }
    bundle = tmp_path / "b.tar.gz"
    study.write_bundle(tree, bundle, print)
    fresh = tmp_path / "fresh"
    (fresh / "runs/b").mkdir(parents=True)
    (fresh / "runs/b/run.json").write_text("newer")  # files already there are kept
    assert study.unpack_bundle(bundle, fresh, print) == len(got) - 1
    assert (fresh / "runs/b/run.json").read_text() == "newer"
    assert (fresh / "runs/b/checkpoints/4/state").read_text() == "x"


def test_unread_critics_go_once_trained_unless_a_relay_cache_names_the_file(tmp_path):
    notes: list[str] = []
    s = study.Study(study.StudyConfig("hopper", tmp_path, preset="tiny"), log=notes.append)
    for m in ("td3", "sac"):
        (s.run_dir(m) / "policies").mkdir(parents=True)
        for f in zoo.policy_files("hopper", m):
            shutil.copyfile(f, s.run_dir(m) / "policies" / f.name)
        (s.run_dir(m) / "summary.json").write_text("[]")
    td3 = sorted((s.run_dir("td3") / "policies").glob("*.policy"))
    digests = [checkpoint.params_sha256(checkpoint.load_policy(f)) for f in td3]
    cached = f"td3_s1.{relay.file_sha256(td3[1])[:16]}.abc.npz"  # a state file names td3_s1
    (s.mdir / "states").mkdir(parents=True)
    (s.mdir / "states" / cached).write_bytes(b"")
    size = td3[0].stat().st_size

    for m in ("td3", "sac"):
        s._drop_unread_critics(m)
    got = [checkpoint.load_policy(f) for f in td3]
    assert [p.critic is None for p in got] == [True, False]
    assert [checkpoint.params_sha256(p) for p in got] == digests  # the same agents
    assert td3[0].stat().st_size < size / 2
    assert all(
        checkpoint.load_policy(f).critic is not None
        for f in (s.run_dir("sac") / "policies").glob("*.policy")
    )
    assert notes == [notes[0]] and "td3: dropped the critics of 1 exported policies" in notes[0]
    s._drop_unread_critics("td3")  # nothing left to drop: no second note
    assert len(notes) == 1


def _hand_made_pairs():
    """Pairs of a PPO and a TD3 stranger with four test agents, a reference pair, an agent the
    ordinary stage did not evaluate; and that stage's summary."""

    def pair(stranger, group, test, rate, self=False):
        return {
            "stranger": stranger,
            "stranger_group": group,
            "test": test,
            "test_group": test.split("_")[0],
            "self": str(self),
            "failure_rate": str(rate),
        }

    rates = {"sac_s0": (0.4, 0.2), "sac_s1": (0.9, 0.8), "sta_s0": (0.1, 0.1), "sta_s1": (0.3, 0.1)}
    rates["sac_s2"] = (1.0, 1.0)  # not in the ordinary evaluation: never counted as steady
    pairs = [pair("ppo_s0", "ppo", t, r[0]) for t, r in rates.items()]
    pairs += [pair("td3_s0", "td3", t, r[1]) for t, r in rates.items()]
    pairs.append(pair("td3_s1", "td3", "sac_s0", 0.6))  # a second TD3 stranger for sac_s0
    pairs.append(pair("sac_s0", "sac", "sac_s0", 0.9, self=True))  # a reference, not relay
    own = {"sac_s0": 0.0, "sac_s1": 0.5, "sta_s0": 0.05, "sta_s1": 0.10}
    agents = [{"agent": a, "failure_rate": f, "return_mean": 100.0} for a, f in own.items()]
    return pairs, {"agents": agents}


def test_agent_rows_set_own_falls_beside_relay_falls():
    pairs, evaluation = _hand_made_pairs()
    rows = {r["agent"]: r for r in study.agent_rows(pairs, evaluation)}
    assert list(rows) == ["sac_s0", "sac_s1", "sta_s0", "sta_s1"]  # sac_s2 was not evaluated
    # sac_s0: PPO group 0.4, TD3 group mean(0.2, 0.6) = 0.4; its reference pair left out
    assert rows["sac_s0"]["relay_failure"] == pytest.approx(0.4)
    assert rows["sac_s0"]["strangers"] == 3 and rows["sac_s0"]["steady"]
    assert rows["sac_s1"]["relay_failure"] == pytest.approx(0.85) and not rows["sac_s1"]["steady"]
    assert rows["sta_s1"]["steady"]  # 10% is still steady
    md = study.agents_markdown("hopper", list(rows.values()))
    assert "| sac_s1 | sac | 50.0 | 100 | 85.0 | 2 | no |" in md
    assert "†" not in md


def test_agents_whose_training_lost_its_buffers_are_marked(tmp_path):
    from relayjax.study.agents import buffers_lost

    pairs, evaluation = _hand_made_pairs()
    run = tmp_path / "sta"
    run.mkdir()
    rows = [
        {"seed": 0, "policy": str(run / "policies" / "sta_s0.policy"), "buffers_lost": [1290000]},
        {"seed": 1, "policy": str(run / "policies" / "sta_s1.policy"), "buffers_lost": []},
    ]
    (run / "summary.json").write_text(json.dumps(rows))
    lost = buffers_lost({"sta": run, "sac": tmp_path / "not_run"})
    assert lost == {"sta_s0": [1290000]}
    md = study.agents_markdown("hopper", study.agent_rows(pairs, evaluation, lost))
    assert "| sta_s0 † | sta |" in md and "| sta_s1 | sta |" in md
    assert "sta_s0: 1290000" in md


def test_a_started_run_keeps_its_own_settings_and_says_where_they_differ(tmp_path):
    from relayjax.study.config import SEED_BASE
    from relayjax.study.training import run_spec, source_of

    over = {"off": {"hidden": [32, 32]}}
    config = study.StudyConfig("hopper", tmp_path, preset="tiny", overrides_off=over["off"])
    config = config.resolved()
    sta = study.methods_of(config.algos)[-1]
    notes: list[str] = []
    spec = run_spec(config, sta, source_of(config, sta), notes.append)
    assert notes == [] and spec.source.sta and spec.overrides == (("hidden", (32, 32)),)
    assert (spec.algo, spec.seed, spec.eval_steps) == ("sac", SEED_BASE["sta"], 200)
    d = config.run_dir("sta")
    d.mkdir(parents=True)
    train.save_spec(d, spec)
    assert run_spec(config, sta, source_of(config, sta), notes.append) == spec and notes == []
    train.save_spec(d, dataclasses.replace(spec, steps=spec.steps + 1, overrides=()))
    run_spec(config, sta, source_of(config, sta), notes.append)
    assert [n.split(" was started with ")[1] for n in notes] == [
        f"{spec.steps + 1} steps; it keeps them",
        "overrides {}; it keeps them",
    ]


def test_the_stage_table_shows_how_far_each_training_run_has_come(tmp_path):
    s = study.Study(study.StudyConfig("hopper", tmp_path, preset="tiny"))
    d = s.run_dir("td3")
    assert study.run_progress(d) is None  # not started
    spec = train.make_spec("hopper", "td3", 2, 800, "tiny")
    d.mkdir(parents=True)
    (d / train.RUN_FILE).write_text(json.dumps(spec.to_json()))
    assert study.run_progress(d) == (0, spec.steps)  # started, nothing logged yet
    rows = [{"seed": 100, "step": 160}, {"seed": 101, "step": 160}, {"seed": 100, "step": 320}]
    (d / train.METRICS_FILE).write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert study.run_progress(d) == (160, spec.steps)  # the slowest seed's
    s.state["stages"] = {"train:td3": {"wall_s": 12.0, "done": False}, "matrix": {"wall_s": 0}}
    s.state["calls"] = [{"wall_s": 30.0, "device": "NVIDIA H200", "exit_code": 3}]
    md = s.report(final=False)[0].read_text()
    assert f"| train:td3 | no | 12.0 | 160 of {spec.steps:,} |" in md
    assert "| matrix | no | 0.0 |  |" in md
    assert "30 s on NVIDIA H200 (exit 3)" in md


def test_steady_relay_counts_only_test_agents_that_stand_from_d0():
    pairs, evaluation = _hand_made_pairs()
    st = study.steady_relay(pairs, evaluation)
    assert st["sac"] == {"relay": pytest.approx(0.4), "agents": ["sac_s0"], "of": 3}
    assert st["sta"] == {"relay": pytest.approx(0.15), "agents": ["sta_s0", "sta_s1"], "of": 2}
    assert st["ratio"] == pytest.approx(0.4 / 0.15)
    none = study.steady_relay(pairs, evaluation, max_failure=-1.0)
    assert none["sac"]["agents"] == [] and np.isnan(none["sac"]["relay"])
    assert np.isnan(none["ratio"])


def test_claim_verdicts_read_what_the_claims_words_ask():
    holds, part, no = study.VERDICTS
    # claim 1: above the reference in every row, and "far more often" (>= 2x over the groups)
    assert study.claim1_verdict(13.36, every_row=True) == holds  # Walker2d's study
    assert study.claim1_verdict(np.inf, every_row=True) == holds  # references of 0%
    assert study.claim1_verdict(1.5, every_row=True) == part
    assert study.claim1_verdict(3.0, every_row=False) == part
    assert study.claim1_verdict(0.9, every_row=True) == no
    assert study.claim1_verdict(np.nan, every_row=True) == no
    # claim 2: "a large factor" (>= 2x) with the return kept, and no worse among steady agents
    assert study.claim2_verdict(2.34, True, 4.00) == holds  # Hopper's study
    assert study.claim2_verdict(1.23, True, 0.86) == part  # Walker2d's study
    assert study.claim2_verdict(2.5, True, 0.86) == part  # the cut is the fragile agents'
    assert study.claim2_verdict(2.5, True, np.nan) == holds  # no steady agents to ask
    assert study.claim2_verdict(2.5, False, 3.0) == no  # the return was lowered
    assert study.claim2_verdict(0.9, True, 2.0) == no
    assert study.claim2_verdict(np.nan, True) == no


def test_training_cost_times_each_methods_plain_chunks(tmp_path):
    def run(name, walls, evals=()):
        d = tmp_path / name
        d.mkdir()
        rows = [
            {"seed": 7, "step": 500 * c, "chunk": c, "wall_s": w}
            | ({"eval_return": 1.0} if c in evals else {})
            for c, w in enumerate(walls, start=1)
        ]
        rows.append({"seed": 8, "step": 500, "chunk": 1, "wall_s": 0.0})  # a later seed: not read
        (d / train.METRICS_FILE).write_text("".join(json.dumps(r) + "\n" for r in rows))
        return d

    runs = {
        "sac": run("sac", [30.0, 32.0, 34.0, 36.0]),  # 2 s a chunk of 500 steps
        "sta": run("sta", [30.0, 32.5, 45.0, 47.5], evals=(2,)),  # 2.5 s; the 10 s evaluation
        "naive": run("naive", [30.0]),  # one chunk: nothing to time, left out
        "td3": run("td3", [30.0, 31.0, 32.0]),  # not a Table 4 method
    }
    cost = study.training_cost(runs)
    assert sorted(cost) == ["sac", "sta"]
    assert cost["sac"]["s_per_kstep"] == pytest.approx(4.0)
    assert cost["sta"]["s_per_kstep"] == pytest.approx(5.0)
    assert cost["sta"]["eval_s"] == pytest.approx(10.0) and cost["sta"]["chunks"] == 2


def test_claim_numbers_weigh_stranger_groups_and_give_verdicts():
    pairs, evaluation = _hand_made_pairs()
    cols = ["sac", "sta"]
    relay_table = ablations.table_from_pairs(
        "table4",
        "relay failure rate (%)",
        pairs,
        [(study.LABELS[c], lambda p, c=c: p["test_group"] == c, "failure_rate") for c in cols],
        row_order=["ppo", "td3"],
    )
    same = {"return": (100.0, 10.0, 2), "failure": (0.0, 0.0, 2)}
    t4 = study.Table4(cols, {"sac": same, "sta": same}, relay_table)
    cost = {"sac": {"s_per_kstep": 0.5}, "sta": {"s_per_kstep": 0.55}}
    c = study.claim_numbers(pairs, t4, ["sac"], evaluation, cost)
    c1, c2 = c["claim1"], c["claim2"]
    # SAC test agents: PPO stranger (0.4, 0.9, 1.0), TD3 strangers (0.2, 0.8, 1.0, 0.6); the
    # one reference (sac_s0 on its own states, 0.9) is above both groups' relay failure
    assert c1["relay"] == pytest.approx((2.3 / 3 + 2.6 / 4) / 2)
    assert c1["reference"] == pytest.approx(0.9)
    assert not c1["every_row"] and c1["verdict"] == study.VERDICTS[2] and not c1["holds"]
    # STA: 0.2 from the PPO stranger, 0.1 from the TD3 one; steady agents 0.4 vs 0.15
    assert c2["sac_relay"] == pytest.approx(c1["relay"]) and c2["sta_relay"] == pytest.approx(0.15)
    assert c2["steady"]["ratio"] == pytest.approx(0.4 / 0.15)
    assert c2["verdict"] == study.VERDICTS[0] and c2["holds"]
    md, text = study.claims_markdown(c), study.claims_text(c)
    assert "Claim 1 (every row, and at least 2x over the groups): **does not hold**" in md
    assert "**holds**." in md and text.endswith("training cost STA 1.10x SAC's -> holds")
    assert c2["cost"]["ratio"] == pytest.approx(1.1) and "STA **1.10x** SAC's" in md
    lowered = {"return": (50.0, 10.0, 2), "failure": (0.0, 0.0, 2)}  # STA below SAC by > std
    t4 = study.Table4(cols, {"sac": same, "sta": lowered}, relay_table)
    c2 = study.claim_numbers(pairs, t4, ["sac"], evaluation)["claim2"]
    assert not c2["keeps_return"] and c2["verdict"] == study.VERDICTS[2]


def test_a_bundle_over_its_limit_leaves_out_the_oldest_compile_cache_entries(tmp_path):
    tree, rng = tmp_path / "tree", np.random.default_rng(1)
    files = {"study.json": rng.bytes(1000), "matrix/pairs/p.npz": rng.bytes(60_000)}
    cache = tree / "jax_cache"  # --compile-cache inside --out, so that it rides in the bundle
    files |= {f"jax_cache/jit_f{k}-cache": rng.bytes(50_000) for k in range(6)}
    for k, (rel, data) in enumerate(files.items()):
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        (tree / rel).write_bytes(data)
        os.utime(tree / rel, (1e9 + k, 1e9 + k))  # the cache's jit_f5 is its newest entry
    notes: list[str] = []
    # 62 kB of study files, 64 KiB of slack for the parts' ends: room for 3 entries of 50 kB
    kw = dict(part_bytes=120_000, total_bytes=320_000, cache=cache)
    parts = study.write_bundle(tree, tmp_path / "b.tar.gz", notes.append, **kw)
    assert sum(p.stat().st_size for p in parts) <= 320_000 - 50_000
    fresh = tmp_path / "fresh"
    study.unpack_bundle(tmp_path / "b.tar.gz", fresh, print)
    # every study file, and as many of the newest entries as fit (incompressible: 3 of 50 kB)
    kept = {str(p.relative_to(fresh)) for p in fresh.rglob("*") if p.is_file()}
    assert kept == {
        "study.json",
        "matrix/pairs/p.npz",
        *(f"jax_cache/jit_f{k}-cache" for k in (3, 4, 5)),
    }
    assert all((fresh / rel).read_bytes() == files[rel] for rel in kept)
    assert any("left out the 3 oldest of the compile cache's 6 entries" in n for n in notes)
    assert not any("warning" in n for n in notes)
    # a cache elsewhere, or none named, leaves the members as they were: all of them go
    parts = study.write_bundle(tree, tmp_path / "all.tar.gz", notes.append, part_bytes=120_000)
    assert study.unpack_bundle(tmp_path / "all.tar.gz", tmp_path / "f2", print) == len(files)


def test_bundle_limits_are_the_callers_and_none_by_default(tmp_path):
    tree, rng = tmp_path / "tree", np.random.default_rng(2)
    for i in range(4):
        (tree / f"p{i}.npz").parent.mkdir(parents=True, exist_ok=True)
        (tree / f"p{i}.npz").write_bytes(rng.bytes(100_000))  # incompressible
    notes: list[str] = []
    assert len(study.write_bundle(tree, tmp_path / "one.tar.gz", notes.append)) == 1
    assert not any("warning" in n for n in notes)
    parts = study.write_bundle(tree, tmp_path / "b.tar.gz", notes.append, part_bytes=150_000)
    assert len(parts) == 4
    study.write_bundle(tree, tmp_path / "c.tar.gz", notes.append, part_bytes=150_000, max_parts=3)
    assert "past its limits (3 parts)" in notes[-1]  # the study's own files are never left out
    args = [*ARGS, "--out", "x", "--bundle", "b.tar.gz", "--bundle-part-mib", "14"]
    args += ["--bundle-max-parts", "7", "--bundle-max-mib", "44"]
    config = study.config_from_args(study.build_parser().parse_args(args), "cmd")
    assert config.bundle_limits == study.BundleLimits(14 << 20, 7, 44 << 20)
    bare = study.config_from_args(study.build_parser().parse_args([*ARGS, "--out", "x"]), "")
    assert bare.bundle_limits == study.BundleLimits(None, None, None)


def test_figure_1_takes_kept_strangers_before_flagged_ones_then_the_best_returns():
    @dataclasses.dataclass
    class States:  # what best_strangers reads of a relay.StateSet
        meta: dict
        n: int

        @property
        def flagged(self):
            return self.meta.get("flagged", False)

        def __len__(self):
            return self.n

    sets = [
        ("td3_s100", States({"mean_episode_return": 3933.0, "flagged": True}, 500)),
        ("td3_s101", States({"mean_episode_return": 4677.0}, 500)),
        ("td3_s102", States({"mean_episode_return": 1516.0}, 500)),
        ("td3_s103", States({"mean_episode_return": 9999.0}, 0)),  # no state kept
        ("td3_s104", States({"mean_episode_return": None}, 500)),
    ]
    names = [a for a, _ in study.best_strangers(sets, 2)]
    assert names == ["td3_s101", "td3_s102"]  # the flagged s100 only after every kept one
    assert [a for a, _ in study.best_strangers(sets, 4)] == [*names, "td3_s104", "td3_s100"]


def test_a_big_bundle_goes_in_parts_that_unpack_together_and_only_together(tmp_path):
    tree, rng = tmp_path / "tree", np.random.default_rng(0)
    files = {f"matrix/pairs/p{i}.npz": rng.bytes(100_000) for i in range(7)}  # incompressible
    for rel, data in files.items():
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        (tree / rel).write_bytes(data)
    out = tmp_path / "out"
    parts = study.write_bundle(tree, out / "b.tar.gz", print, part_bytes=250_000)
    assert [p.name for p in parts] == ["b.tar.gz", "b.1.tar.gz", "b.2.tar.gz", "b.3.tar.gz"]
    assert all(p.stat().st_size < 250_000 + 110_000 for p in parts)
    fresh = tmp_path / "fresh"
    assert study.unpack_bundle(out / "b.tar.gz", fresh, print) == len(files)
    assert {str(p.relative_to(fresh)) for p in fresh.rglob("*") if p.is_file()} == set(files)
    assert all((fresh / rel).read_bytes() == data for rel, data in files.items())

    # a shell glob's expansion names the same bundle; parts of two bundles do not
    glob = sorted(out.glob("b*.tar.gz"))
    assert study.bundle_head(glob) == out / "b.tar.gz" == study.bundle_head([out / "b.tar.gz"])
    assert study.bundle_head([out / "b.3.tar.gz", out / "b.tar.gz"]) == out / "b.tar.gz"
    # a quoted glob reaches --from-bundle unexpanded: it is expanded there, not read as a file
    assert study.bundle_paths([str(out / "b*.tar.gz")]) == glob
    assert study.bundle_head(study.bundle_paths([str(out / "b*.tar.gz")])) == out / "b.tar.gz"
    assert study.bundle_paths([str(out / "none*.tar.gz")]) == [out / "none*.tar.gz"]
    for stranger in (out / "c.1.tar.gz", tmp_path / "b.1.tar.gz"):  # another name, another dir
        with pytest.raises(ValueError, match="not a part of the bundle"):
            study.bundle_head([out / "b.tar.gz", stranger])
    with pytest.raises(ValueError, match="give one bundle's part 0"):
        study.bundle_head([out / "b.1.tar.gz", out / "b.2.tar.gz"])

    # a part missing, or one of another call's bundle, is an error naming it
    (out / "b.2.tar.gz").rename(tmp_path / "b.2.tar.gz")
    with pytest.raises(FileNotFoundError, match="b.2.tar.gz is missing"):
        study.unpack_bundle(out / "b.tar.gz", tmp_path / "f2", print)
    (tree / "matrix/pairs/p0.npz").write_bytes(rng.bytes(100_000))  # a later call's bundle
    other = study.write_bundle(tree, tmp_path / "o" / "b.tar.gz", print, part_bytes=250_000)
    other[2].replace(out / "b.2.tar.gz")
    with pytest.raises(ValueError, match="b.2.tar.gz is not part 2 of the bundle"):
        study.unpack_bundle(out / "b.tar.gz", tmp_path / "f3", print)

    # a smaller bundle at the same place deletes the longer one's extra parts
    for rel in list(files)[2:]:
        (tree / rel).unlink()
    assert len(study.write_bundle(tree, out / "b.tar.gz", print, part_bytes=250_000)) == 1
    assert sorted(p.name for p in out.iterdir()) == ["b.tar.gz"]
    assert study.unpack_bundle(out / "b.tar.gz", tmp_path / "f4", print) == 2


def test_a_file_larger_than_a_part_goes_in_pieces_and_comes_back_whole(tmp_path):
    tree, rng = tmp_path / "tree", np.random.default_rng(1)
    files = {
        "runs/ppo/checkpoints/28/d/big": rng.bytes(700_000),  # incompressible, 2.8 parts
        "runs/ppo/checkpoints/28/d/mid": rng.bytes(200_000),  # within a piece: whole
        "runs/ppo/run.json": b"{}",
        "matrix/pairs/p.npz": rng.bytes(50_000),
    }
    for rel, data in files.items():
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        (tree / rel).write_bytes(data)
    out = tmp_path / "out"
    parts = study.write_bundle(tree, out / "b.tar.gz", print, part_bytes=250_000)
    assert len(parts) == 5  # big's 3 pieces a part each, mid one, the small files with them
    assert all(p.stat().st_size < 250_000 + 4096 for p in parts)
    names = []
    for p in parts:
        with tarfile.open(p) as tar:
            names += tar.getnames()
    assert sum(".relayjax-piece-" in n for n in names) == 3
    assert "runs/ppo/checkpoints/28/d/mid" in names
    fresh = tmp_path / "fresh"
    assert study.unpack_bundle(out / "b.tar.gz", fresh, print) == len(files)
    assert {str(p.relative_to(fresh)) for p in fresh.rglob("*") if p.is_file()} == set(files)
    assert all((fresh / rel).read_bytes() == data for rel, data in files.items())
    big = tree / "runs/ppo/checkpoints/28/d/big"
    assert (fresh / "runs/ppo/checkpoints/28/d/big").stat().st_mtime == int(big.stat().st_mtime)
    # a part of the pieces missing is an error naming it, as for any part
    parts[2].rename(tmp_path / "gone.tar.gz")
    with pytest.raises(FileNotFoundError, match="b.2.tar.gz is missing"):
        study.unpack_bundle(out / "b.tar.gz", tmp_path / "f2", print)


@pytest.mark.slow
def test_study_end_to_end(done, tmp_path, monkeypatch, capsys):
    out, bundle = done
    # a) populations, STA and the naive method, each with an exported policy
    for m in ("sac", "sta", "naive"):
        assert len(list((out / "runs" / m / "policies").glob("*.policy"))) == 2, m
    # only SAC's critics, the ones Q detection reads, stay in the exported policies
    for m, kept in (("sac", True), ("sta", False), ("naive", False)):
        for f in (out / "runs" / m / "policies").glob("*.policy"):
            assert (checkpoint.load_policy(f).critic is not None) == kept, f
    naive = train.load_spec(out / "runs" / "naive").source.init_states
    assert naive and all("matrix/states" in f for f in naive)
    # b) / c) one matrix with every test group; the naive pairs were added to the same caches
    pairs = (out / "matrix" / "pairs.csv").read_text()
    for g in ("sac", "sta", "naive"):
        assert f",{g}," in pairs, g
    assert "Reference" in (out / "matrix" / "matrix_failure.md").read_text()
    # d) tables and figures
    t4 = (out / "table4.md").read_text()
    assert "ordinary return" in t4 and "| SAC | Naive | STA |" in t4
    assert "relay, stranger sac" in t4
    # the ordinary rows come from relayjax.evaluate of every run's agents (the tiny preset's
    # 4 episodes of 200 steps), and they are what the table shows
    ev = json.loads((out / "ordinary" / "summary.json").read_text())
    assert (ev["episodes"], ev["steps"], len(ev["agents"])) == (4, 200, 6)
    assert "ordinary rows: 4 episodes of up to 200 steps per agent" in t4
    sta_returns = [a["return_mean"] for a in ev["agents"] if a["method"] == "sta"]
    ordinary = study.ordinary_from_evaluation(ev, {"sta": out / "runs" / "sta"})
    assert ordinary["sta"]["return"][:2] == pytest.approx(
        (np.mean(sta_returns), np.std(sta_returns))
    )
    assert (out / "q_detection" / "detection.md").stat().st_size > 0
    assert (out / "tsne" / "tsne_agents.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "tsne" / "tsne_relay_sta.png").is_file()
    # e) study.md: the claims with numbers, the device, the stage times
    md = (out / "study.md").read_text()
    assert re.search(r"\*\*Claim 1\*\*.*\n(.*\n)*Here: relay \d+\.\d% vs reference \d+\.\d%", md)
    assert re.search(r"\*\*Claim 2\*\*.*\n(.*\n)*Here: relay failure SAC \d+\.\d% vs STA", md)
    assert "Among steady test agents only (ordinary failure <= 10.0%" in md
    assert "## Test agents: their own falls against their relay falls" in md
    assert (out / "agents.md").read_text() in md and len(read_csv(out / "agents.csv")) == 6
    assert (out / "agents.png").read_bytes()[:4] == b"\x89PNG"
    assert "device: cpu" in md.lower() and "| train:naive | yes |" in md
    steps = study.run_progress(out / "runs" / "naive")
    assert steps[0] >= steps[1] and f"| {steps[0]:,} |" in md  # a finished run: its steps
    assert "| ordinary | yes |" in md
    assert "python -m relayjax.study --env hopper" in md
    # the paper's Table 1 beside ours: Reference and SAC -> SAC measured, the rest the paper's only
    assert re.search(r"\| sac \| \d+\.\d / 0\.4 \| \d+\.\d / 32\.6 \| - / 44\.1 \|", md)

    # a second call is a no-op: nothing is trained or rolled out again
    _forbid_work(monkeypatch)
    capsys.readouterr()
    t = time.monotonic()
    assert study.main([*ARGS, "--out", str(out)]) == 0
    assert time.monotonic() - t < 60
    assert "claim 1: relay failure" in capsys.readouterr().out

    # g) the bundle: small, no checkpoints of finished runs, and enough to finish elsewhere
    assert 0 < bundle.stat().st_size < 14 << 20 and not study.bundle_part(bundle, 1).exists()
    with tarfile.open(bundle) as tar:
        names = tar.getnames()
    assert not [n for n in names if "/checkpoints/" in n]
    assert "matrix/pairs.csv" in names and "runs/sta/policies/sta_s500.policy" in names
    fresh = tmp_path / "fresh"
    assert study.main([*ARGS, "--out", str(fresh), "--from-bundle", str(bundle)]) == 0
    assert (fresh / "table4.md").read_text() == t4
    # the matrix was re-collected from the caches with the new paths (Q detection reads them)
    assert str(fresh) in (fresh / "matrix" / "pairs.csv").read_text()


def _side_by_side(tmp_path, jobs, outcome, notes):
    """A tiny study of SAC, TD3, PPO and STA whose `train_job` is `outcome(name)`, in
    threads; its off-policy runs (--train-only off)."""
    import concurrent.futures
    import threading

    config = study.StudyConfig(
        "hopper", tmp_path, preset="tiny", algos=("sac", "td3", "ppo"), train_only="off", jobs=jobs
    )
    s = study.Study(config, log=notes.append)
    s.executor = concurrent.futures.ThreadPoolExecutor
    lock, now, seen = threading.Lock(), [0], {"max": 0, "started": []}

    def fake_job(job):
        with lock:
            now[0] += 1
            seen["max"] = max(seen["max"], now[0])
            seen["started"].append(job["name"])
        try:
            return outcome(job["name"])
        finally:
            with lock:
                now[0] -= 1

    methods = s.independent_runs()
    return s, methods, fake_job, seen


def test_jobs_train_runs_side_by_side_at_most_n_at_once(tmp_path, monkeypatch):
    notes = []

    def outcome(name):
        time.sleep(0.3)
        return "done"

    s, methods, fake_job, seen = _side_by_side(tmp_path, 2, outcome, notes)
    monkeypatch.setattr(study.pipeline, "train_job", fake_job)
    assert [m.name for m in methods] == ["sac", "td3", "sta"]
    s._train_side_by_side(methods)
    assert seen["max"] == 2 and sorted(seen["started"]) == ["train:sac", "train:sta", "train:td3"]
    recs = s.state["stages"]
    assert sorted(recs) == ["train:sac", "train:sta", "train:td3"]
    assert all(r["done"] and r["wall_s"] >= 0.3 for r in recs.values())
    assert "train:td3: running beside sac" in notes
    assert json.loads((tmp_path / "study.json").read_text())["stages"] == recs


def test_jobs_a_budget_stop_or_an_error_starts_no_more_runs_and_is_raised(tmp_path, monkeypatch):
    def outcome(name):  # td3 stops (or fails) at once while sac still trains
        if name == "train:td3":
            if mode == "error":
                raise RuntimeError("td3 blew up")
            return "budget: training td3 stopped at chunk 3"
        time.sleep(0.5)
        return "done"

    for mode, err, match in (
        ("budget", study.BudgetReached, "td3 stopped at chunk 3"),
        ("error", RuntimeError, "td3 blew up"),
    ):
        notes = []
        s, methods, fake_job, seen = _side_by_side(tmp_path / mode, 2, outcome, notes)
        monkeypatch.setattr(study.pipeline, "train_job", fake_job)
        with pytest.raises(err, match=match):
            s._train_side_by_side(methods)
        assert seen["started"] == ["train:sac", "train:td3"]  # sta never started
        recs = s.state["stages"]
        assert recs["train:sac"]["done"] and not recs["train:td3"]["done"]
        assert "train:sta" not in recs


@pytest.mark.slow
def test_jobs_train_in_processes_the_same_agents_as_one_after_another(done, tmp_path):
    """SAC and STA of the tiny study, trained in two spawned processes at once, are the agents
    that the fixture's call trained one after another (the same parameters, bit for bit)."""
    out = tmp_path / "s"
    assert study.main([*ARGS, "--out", str(out), "--train-only", "off", "--jobs", "2"]) == 0
    for m in ("sac", "sta"):
        mine = checkpoint.find_policies([out / "runs" / m])
        ref = checkpoint.find_policies([done[0] / "runs" / m])
        assert len(mine) == len(ref) == 2
        digests = [
            [checkpoint.params_sha256(checkpoint.load_policy(f)) for f in fs] for fs in (mine, ref)
        ]
        assert digests[0] == digests[1]
    stages = json.loads((out / "study.json").read_text())["stages"]
    assert stages["train:sac"]["done"] and stages["train:sta"]["done"]
