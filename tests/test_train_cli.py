"""The train CLI end to end on a tiny config: outputs, exported policies, crash + resume equal to
an uninterrupted run, a population equal to single-seed runs, and one-line errors."""

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import checkpoint, train

# compile-bound: see conftest.cheap_compiles
pytestmark = pytest.mark.cheap_compile

# The tiny preset: 8 envs x 10 iterations = 80 steps a chunk, updates from step 500 on. Same
# config and evaluation as tests/test_sac.py's learning run (which compiles its programs
# optimised, so the two files no longer share them through the compile cache).
ENV, STEPS = "inverted_pendulum", 800
# (total_steps is pinned to the preset's 12000: an explicit --steps would otherwise write itself
# into the config, and a different config means retracing the same programs)
ARGS = ["--env", ENV, "--algo", "sac", "--preset", "tiny", "--steps", str(STEPS)]
ARGS += ["--set", "total_steps=12000"]
ARGS += ["--eval-steps", "200", "--checkpoint-minutes", "0", "--quiet"]
KWARGS = dict(preset="tiny", eval_steps=200, checkpoint_minutes=0, progress=False)
KWARGS["overrides"] = {"total_steps": 12_000}


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    run_dir = train.main([*ARGS, "--seeds", "2", "--out", str(out)])
    assert run_dir == out
    return out


def _policy(run_dir, seed):
    return checkpoint.load_policy(run_dir / "policies" / f"sac_s{seed}.policy")


def _assert_same_policy(a, b, exact=True):
    for name in ("params", "normalizer", "critic"):
        x_leaves, y_leaves = (jax.tree.leaves(getattr(p, name)) for p in (a, b))
        pairs = zip(x_leaves, y_leaves, strict=True)
        for x, y in pairs:
            if exact:
                np.testing.assert_array_equal(x, y, err_msg=name)
            else:
                np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6, err_msg=name)


def _rows(run_dir):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in train.read_metrics(run_dir)]


def test_cli_writes_policies_metrics_curve_and_checkpoints(cli_run):
    assert sorted(p.name for p in (cli_run / "policies").iterdir()) == [
        "sac_s0.policy",
        "sac_s1.policy",
    ]
    assert (cli_run / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert any((cli_run / "tb" / "seed_0").iterdir()) and any((cli_run / "tb" / "seed_1").iterdir())
    assert any((cli_run / "checkpoints").iterdir())
    rows = train.read_metrics(cli_run)
    for s in (0, 1):
        mine = [r for r in rows if r["seed"] == s]
        assert max(r["step"] for r in mine) == STEPS
        assert sum(r.get("episodes", 0) for r in mine) > 0
        assert len([r for r in mine if "eval_return" in r]) == 5  # before training + 4
        assert any(np.isfinite(r["critic_loss"]) for r in mine if r.get("critic_loss") is not None)
    summary = json.loads((cli_run / "summary.json").read_text())
    assert [r["seed"] for r in summary] == [0, 1]


def test_exported_policy_loads_and_acts(cli_run):
    pol = _policy(cli_run, 1)
    m = pol.meta
    assert (m["env"], m["algo"], m["seed"], m["kind"]) == (ENV, "sac", 1, "tanh_gaussian")
    assert (m["method"], m["name"], m["source"]) == ("sac", "sac_s1", "D0Source")
    assert (m["critic_kind"], m["hidden"], m["normalize"]) == ("twin_q", [32, 32], True)
    assert m["train_steps"] == STEPS and 0.0 <= m["eval_failure_rate"] <= 1.0
    assert np.isfinite(m["eval_return"])
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, m["obs_size"]))
    a = checkpoint.act_fn(m)(pol.params, pol.normalizer, obs)
    assert a.shape == (5, m["action_size"]) and float(jnp.max(jnp.abs(a))) <= 1.0
    v = checkpoint.value_fn(m)(pol.params, pol.critic, pol.normalizer, obs)
    assert v.shape == (5,) and bool(jnp.all(jnp.isfinite(v)))


class _Crash(Exception):
    pass


def test_crash_then_resume_equals_uninterrupted_run(cli_run, tmp_path):
    out = tmp_path / "crashed"

    def crash_at_chunk_8(info):
        # after chunk 8 ran and was logged, before its checkpoint: like a kill at that moment
        # (updates started in chunk 7, so the resumed part trains)
        if info["chunk"] == 8:
            raise _Crash

    with pytest.raises(_Crash):
        train.train(ENV, "sac", 2, STEPS, out, callback=crash_at_chunk_8, **KWARGS)
    assert not (out / "policies").exists()
    assert max(r["chunk"] for r in train.read_metrics(out)) == 8
    assert checkpoint.TrainCheckpointer(out / "checkpoints").latest_step() == 7

    train.main(["--resume", str(out), "--quiet"])
    for s in (0, 1):
        _assert_same_policy(_policy(out, s), _policy(cli_run, s), exact=True)
    assert _rows(out) == _rows(cli_run)  # no duplicated or missing rows, same numbers


@pytest.mark.slow
def test_a_callback_stop_checkpoints_its_chunk_and_the_resume_goes_on_from_it(cli_run, tmp_path):
    out = tmp_path / "stopped"

    def stop_at_chunk_8(info):  # a deadline (the study's budget): chunk 8 is kept
        if info["chunk"] == 8:
            raise train.StopTraining("time is up")

    with pytest.raises(train.StopTraining):
        train.train(ENV, "sac", 2, STEPS, out, callback=stop_at_chunk_8, **KWARGS)
    assert checkpoint.TrainCheckpointer(out / "checkpoints").latest_step() == 8
    train.resume(out, progress=False, tensorboard=False)
    for s in (0, 1):
        _assert_same_policy(_policy(out, s), _policy(cli_run, s), exact=True)
    assert _rows(out) == _rows(cli_run)


@pytest.mark.slow
def test_a_stop_after_the_last_chunk_finishes_and_a_run_left_unexported_resumes(tmp_path):
    # 760 steps end in chunk 10 at 800 (80 a chunk): a run goes past its steps by up to a chunk
    out = tmp_path / "odd"

    def stop_at_chunk_10(info):
        if info["chunk"] == 10:
            raise train.StopTraining("time is up")

    train.train(ENV, "sac", 2, 760, out, callback=stop_at_chunk_10, **KWARGS)
    assert train.is_finished(out)
    before = [_policy(out, s) for s in (0, 1)]
    # a run checkpointed after its last chunk but not exported (as a stop there once left
    # it): its resume only exports, though its 800 steps are more than its own 760
    (out / train.SUMMARY_FILE).unlink()
    shutil.rmtree(out / "policies")
    train.resume(out, progress=False, tensorboard=False)
    for s in (0, 1):
        _assert_same_policy(_policy(out, s), before[s], exact=True)
    with pytest.raises(ValueError, match="--steps 700 is fewer than the 800 env steps"):
        train.resume(out, 700, progress=False, tensorboard=False)


@pytest.mark.slow
def test_checkpoints_keep_envs_lean_and_a_whole_one_still_resumes(cli_run, tmp_path, monkeypatch):
    from relayjax.train import loop

    out = tmp_path / "whole"

    def stop_at_chunk_8(info):
        if info["chunk"] == 8:
            raise train.StopTraining("time is up")

    # checkpoints as they were before lean envs: whole, and their info without the key
    monkeypatch.setattr(loop._Setup, "lean_envs", property(lambda self: False))
    with pytest.raises(train.StopTraining):
        train.train(ENV, "sac", 2, STEPS, out, callback=stop_at_chunk_8, **KWARGS)
    ckpt = checkpoint.TrainCheckpointer(out / "checkpoints")
    info = ckpt.read_info(8)
    ckpt.close()
    assert info[train.LEAN_ENVS] is False
    monkeypatch.undo()
    train.resume(out, progress=False, tensorboard=False)
    for s in (0, 1):
        _assert_same_policy(_policy(out, s), _policy(cli_run, s), exact=True)
    assert _rows(out) == _rows(cli_run)
    ckpt = checkpoint.TrainCheckpointer(out / "checkpoints")
    assert ckpt.read_info(ckpt.latest_step())[train.LEAN_ENVS] is True
    ckpt.close()


@pytest.mark.slow
def test_budget_s_stops_with_exit_3_and_the_resume_goes_on_from_it(cli_run, tmp_path, capsys):
    out = tmp_path / "budget"
    # 16 s of budget, 15 of them kept for the end: spent before the first chunk is played
    with pytest.raises(SystemExit) as stop:
        train.main([*ARGS, "--seeds", "2", "--out", str(out), "--budget-s", "16"])
    assert stop.value.code == 3
    assert f"stopped at chunk 1; continue it with --resume {out}" in capsys.readouterr().err
    assert checkpoint.TrainCheckpointer(out / "checkpoints").latest_step() == 1
    assert not (out / "policies").exists()
    train.main(["--resume", str(out), "--quiet", "--budget-s", "3600"])
    for s in (0, 1):
        _assert_same_policy(_policy(out, s), _policy(cli_run, s), exact=True)
    assert _rows(out) == _rows(cli_run)


@pytest.mark.slow
def test_local_buffers_resume_exactly_here_and_refill_without_them(cli_run, tmp_path):
    out, moved = tmp_path / "local", tmp_path / "moved"

    def stop(info):
        if info["chunk"] == 8:
            raise train.StopTraining("time is up")

    kw = dict(KWARGS, checkpoint_replay="local")
    with pytest.raises(train.StopTraining):
        train.train(ENV, "sac", 2, STEPS, out, callback=stop, **kw)
    ckpt = checkpoint.TrainCheckpointer(out / "checkpoints")
    assert ckpt.latest_step() == 8
    assert (out / train.BUFFERS_DIR / "8").is_dir()
    shutil.copytree(out, moved)  # another machine's copy, as a bundle brings it: no buffers
    shutil.rmtree(moved / train.BUFFERS_DIR)

    # on the same machine: the buffers come back and the run is the uninterrupted one
    train.resume(out, progress=False, tensorboard=False)
    for s in (0, 1):
        _assert_same_policy(_policy(out, s), _policy(cli_run, s), exact=True)
    assert _rows(out) == _rows(cli_run)
    assert checkpoint.load_policy(out / "policies" / "sac_s0.policy").meta["buffers_lost"] == []

    # elsewhere: empty buffers, refilled (chunk 9 starts from 0 rows), and the run says so
    train.resume(moved, progress=False, tensorboard=False)
    rows = [r for r in train.read_metrics(moved) if r["seed"] == 0 and "buffer_size" in r]
    size = {r["chunk"]: r["buffer_size"] for r in rows}
    assert size[8] == 8 * 80 and size[9] == 80
    marked = {r["chunk"] for r in rows if r.get("resumed_without_buffers")}
    assert marked == {9}  # the first chunk after the resume, once
    meta = checkpoint.load_policy(moved / "policies" / "sac_s0.policy").meta
    assert meta["buffers_lost"] == [8 * 80]  # env steps per seed at the resume
    summary = json.loads((moved / "summary.json").read_text())
    assert [r["buffers_lost"] for r in summary] == [[640], [640]]


@pytest.mark.slow
def test_local_buffers_go_with_a_stop_not_with_periodic_checkpoints(tmp_path):
    out = tmp_path / "killed"

    def crash_at_chunk_8(info):  # a kill after chunk 7's periodic checkpoint
        if info["chunk"] == 8:
            raise _Crash

    kw = dict(KWARGS, checkpoint_replay="local")
    with pytest.raises(_Crash):
        train.train(ENV, "sac", 2, STEPS, out, callback=crash_at_chunk_8, **kw)
    assert checkpoint.TrainCheckpointer(out / "checkpoints").latest_step() == 7
    assert not (out / train.BUFFERS_DIR).is_dir() or not any((out / train.BUFFERS_DIR).iterdir())
    train.resume(out, progress=False, tensorboard=False)  # from 7, the buffers refilled
    meta = checkpoint.load_policy(out / "policies" / "sac_s0.policy").meta
    assert meta["buffers_lost"] == [7 * 80]


@pytest.mark.slow
def test_resume_without_replay_in_checkpoints_refills(cli_run, tmp_path):
    out = tmp_path / "noreplay"

    def crash(info):
        if info["chunk"] == 8:
            raise _Crash

    kw = dict(KWARGS, checkpoint_replay="never", evals=0)
    with pytest.raises(_Crash):
        train.train(ENV, "sac", 2, STEPS, out, callback=crash, **kw)
    # (a deadline-driven caller, the study, sets its own checkpoint interval on resume)
    train.resume(out, progress=False, checkpoint_minutes=2.5)
    assert train.load_spec(out).checkpoint_minutes == 2.5
    rows = [r for r in train.read_metrics(out) if r["seed"] == 0]
    size = {r["chunk"]: r["buffer_size"] for r in rows}
    assert size[7] == 7 * 80 and size[8] == 80  # the resumed chunk 8 began with an empty buffer
    updates = {r["chunk"]: r["update_iters"] for r in rows}
    assert updates[7] > 0 and updates[8] == 0  # and waits for learning_starts rows again
    assert (out / "policies" / "sac_s0.policy").exists()


def _evals(run_dir):
    """{(seed, step): eval metrics} of a run's logged evaluations."""
    rows = [r for r in train.read_metrics(run_dir) if "eval_return" in r]
    metrics = [{k: v for k, v in r.items() if k.startswith("eval_")} for r in rows]
    out = {(r["seed"], r["step"]): m for r, m in zip(rows, metrics, strict=True)}
    assert len(out) == len(rows)  # no step evaluated twice
    return out


@pytest.mark.slow
def test_evaluations_on_the_host_log_what_evaluations_on_the_device_log(cli_run, tmp_path):
    """On the CPU the host is the device: the on-host path (a background thread, rows of their
    own) must give the inline evaluations' numbers at the same steps, and not touch training."""
    out = tmp_path / "host"
    train.train(ENV, "sac", 2, STEPS, out, eval_on_host=True, tensorboard=False, **KWARGS)
    for s in (0, 1):
        _assert_same_policy(_policy(out, s), _policy(cli_run, s), exact=True)
    assert _evals(out) == _evals(cli_run) and len(_evals(out)) == 2 * 5
    summary = json.loads((out / "summary.json").read_text())
    assert [r["eval_return"] for r in summary] == [
        r["eval_return"] for r in json.loads((cli_run / "summary.json").read_text())
    ]

    # a crash while one plays: the resumed run plays it again (on the same starts), once
    crashed = tmp_path / "host_crashed"

    def crash(info):
        if info["chunk"] == 8:  # its evaluation at 640 steps was submitted in this chunk
            raise _Crash

    with pytest.raises(_Crash):
        kw = dict(KWARGS, eval_on_host=True, tensorboard=False)
        train.train(ENV, "sac", 2, STEPS, crashed, callback=crash, **kw)
    train.resume(crashed, progress=False, tensorboard=False, eval_on_host=True)
    assert _evals(crashed) == _evals(cli_run)


@pytest.mark.slow
def test_a_failing_host_evaluation_turns_the_runs_evaluations_back_onto_the_device(
    cli_run, tmp_path, monkeypatch, capsys
):
    from relayjax import host_eval

    submit = host_eval.HostEval.submit
    calls = []

    def failing_first(self, program, *args, **kw):
        def boom(*_):
            raise RuntimeError("incompatible devices")

        calls.append(1)
        return submit(self, boom if len(calls) == 1 else program, *args, **kw)

    monkeypatch.setattr(host_eval.HostEval, "submit", failing_first)
    out = tmp_path / "fallback"
    train.train(ENV, "sac", 2, STEPS, out, eval_on_host=True, tensorboard=False, **KWARGS)
    assert "evaluating on the device from now on" in capsys.readouterr().err
    assert len(calls) == 1  # the rest played on the device
    evals, want = _evals(out), _evals(cli_run)
    assert len(evals) == len(want)  # the failed one (before training) played a chunk later
    later = sorted(set(want) - set(evals))
    assert [step for _, step in later] == [0, 0]
    for k in set(evals) & set(want):
        assert evals[k] == want[k]


@pytest.mark.slow
def test_population_equals_single_seed_runs(cli_run, tmp_path):
    for s in (0, 1):
        out = tmp_path / f"single{s}"
        # no evaluation: the parameters are what is compared, and it saves compiling one program
        train.train(ENV, "sac", 1, STEPS, out, seed=s, evals=0, tensorboard=False, **KWARGS)
        # equal up to float32 rounding (XLA orders a batched matmul's sums differently)
        _assert_same_policy(_policy(out, s), _policy(cli_run, s), exact=False)


def test_methods_share_the_start_and_evaluation_programs(cli_run):
    """SAC and SAC + STA of one env and size start their envs and evaluate their policies through
    the same compiled programs (the MJX resets and the evaluation rollout are not compiled per
    method), and the start is the one each agent's own `init` makes."""
    from jax import monitoring

    from relayjax.analysis.ablations import SMALL_STA_ARGS

    kw = dict(preset="tiny", overrides={"total_steps": 12_000}, eval_steps=200)
    sac = train.build_population(train.make_spec(ENV, "sac", 2, STEPS, **kw))
    sta_args = {"sta": True, **SMALL_STA_ARGS}
    sta = train.build_population(train.make_spec(ENV, "sac", 2, STEPS, source_args=sta_args, **kw))
    assert sta.source is not sac.source  # two methods: their own init and chunk programs
    jax.block_until_ready(sac.evaluate(sac.init(sac.keys), sac.eval_keys))  # compiled (cli_run)

    traced = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/jaxpr_trace_duration":
            traced.append(kw.get("fun_name"))

    monitoring.register_event_duration_secs_listener(listen)
    try:
        state = sta.init(sta.keys)
        ev = sta.evaluate(state, sta.eval_keys)
    finally:
        monitoring.unregister_event_duration_listener(listen)
    assert "<lambda>" in traced  # STA's own init (its pool) was traced ...
    assert "start_envs" not in traced and "one" not in traced  # ... its start and eval were not
    assert set(ev) == {"eval_return", "eval_failure_rate", "eval_length"}
    own = jax.jit(jax.vmap(lambda k: sta.agent.init(sta.cfg, sta.env, sta.source, k)))(sta.keys)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(own), strict=True):
        np.testing.assert_array_equal(a, b)


def test_existing_run_dir_is_refused_and_resume_of_finished_run_is_a_no_op(cli_run, tmp_path):
    with pytest.raises(SystemExit, match="already holds a run"):
        train.main([*ARGS, "--out", str(cli_run)])
    copy = tmp_path / "copy"
    shutil.copytree(cli_run, copy)
    before = _policy(copy, 0)
    train.main(["--resume", str(copy), "--quiet"])
    _assert_same_policy(_policy(copy, 0), before)
    with pytest.raises(SystemExit, match="reuses the run's own settings"):
        train.main(["--resume", str(copy), "--algo", "td3"])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--env", "pong"], "unknown env 'pong'; choose one of humanoid"),
        (["--algo", "dqn"], "unknown algorithm 'dqn'; choose one of sac"),
        (["--preset", "huge"], "unknown preset 'huge'; choose one of default"),
        (["--set", "bogus=1"], "unknown config field 'bogus'; allowed:"),
        (["--set", "batch_size=big"], "batch_size takes an integer"),
        (["--set", "gamma=1.5"], "gamma must be in"),
        (["--set", "hidden"], "KEY=VALUE"),
        (["--seeds", "0"], "--seeds must be >= 1"),
        (["--steps", "-5"], "--steps must be a positive whole number"),
        (["--checkpoint-minutes", "-1"], "--checkpoint-minutes must be a finite number >= 0"),
        (["--resume", "/nonexistent/run"], "is not a run directory"),
    ],
)
def test_bad_flags_give_one_line_errors(argv, message, tmp_path):
    with pytest.raises(SystemExit) as e:
        train.main([*argv, "--out", str(tmp_path / "x"), "--quiet"])
    text = str(e.value)
    assert text.startswith("error: ") and message in text and "\n" not in text
    assert not (tmp_path / "x").exists()


def test_help_explains_every_flag():
    parser = train.build_parser()
    text = parser.format_help()
    for action in parser._actions:
        assert action.help, action.option_strings
        for opt in action.option_strings:
            assert opt in text


def test_run_spec_is_frozen_hashable_and_reads_back_from_run_json(tmp_path):
    from relayjax.sources import SourceSpec

    over = {"hidden": [32, 32]}  # a json list: frozen as the config holds it
    spec = train.make_spec(ENV, "sac", 2, STEPS, "tiny", over, {"sta": True}, eval_steps=200)
    assert spec.config.hidden == (32, 32) and spec.overrides == (("hidden", (32, 32)),)
    assert spec.source == SourceSpec(sta=True) and spec.config.total_steps == STEPS
    assert hash(spec) == hash(dataclasses.replace(spec))
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.steps = 1  # type: ignore[misc]
    train.save_spec(tmp_path, spec)
    d = json.loads((tmp_path / train.RUN_FILE).read_text())
    assert d["overrides"] == over and d["config"]["hidden"] == [32, 32]
    assert d["source_args"] == SourceSpec(sta=True).to_dict() and "source" not in d
    assert train.load_spec(tmp_path) == spec
    del d["on_nonfinite"]  # a run folder from before that field
    (tmp_path / train.RUN_FILE).write_text(json.dumps(d))
    assert train.load_spec(tmp_path).on_nonfinite == "stop"
    with pytest.raises(ValueError, match="--evals must be >= 0, got -1"):
        dataclasses.replace(spec, evals=-1)
    with pytest.raises(ValueError, match="--steps must be >= 1, got 0"):
        train.resumed_spec(spec, steps=0)
    d["source_args"]["sta_lamda"] = 3
    (tmp_path / train.RUN_FILE).write_text(json.dumps(d))
    with pytest.raises(ValueError, match="run.json: unknown reset-source option 'sta_lamda'"):
        train.load_spec(tmp_path)


def test_list_config_and_typed_overrides(capsys):
    argv = ["--algo", "td3", "--preset", "cpu", "--set", "hidden=32,32", "--list-config"]
    assert train.main(argv) is None
    out = capsys.readouterr().out
    assert "hidden = (32, 32)" in out and "policy_delay = 2" in out
    cfg = train.get_agent("sac").default_config("hopper", "cpu")
    got = train.parse_overrides(
        cfg, ["hidden=64", "learn_alpha=false", "actor_lr=1", "total_steps=1e5", "activation=tanh"]
    )
    assert got == {
        "hidden": (64,),
        "learn_alpha": False,
        "actor_lr": 1.0,
        "total_steps": 100_000,
        "activation": "tanh",
    }


def test_method_names_the_reset_source():
    from relayjax import naive, rollout, sta

    assert checkpoint.method_name("sac", rollout.D0Source.method) == "sac"
    assert checkpoint.method_name("sac", sta.STASource.method) == "sta"
    assert checkpoint.method_name("sac", naive.NaiveSource.method) == "naive"
    assert checkpoint.method_name("td3", sta.STASource.method) == "td3+sta"


@pytest.mark.slow
def test_robust_ppo_strangers_through_the_cli_and_into_relay_matrix(tmp_path):
    """SA-PPO and ATLA-PPO train, checkpoint and export on the same CLI as PPO, and relay_matrix
    takes their policies as strangers of their own groups."""
    from relayjax import relay_matrix

    runs = []
    for algo in ("sappo", "atla"):
        out = tmp_path / algo
        argv = ["--env", ENV, "--algo", algo, "--preset", "tiny", "--steps", "128", "--out"]
        train.main([*argv, str(out), "--evals", "0", "--quiet", "--no-tensorboard"])
        pol = checkpoint.load_policy(out / "policies" / f"{algo}_s0.policy")
        assert (pol.meta["algo"], pol.meta["method"], pol.meta["critic_kind"]) == (
            algo, algo, "value",
        )  # fmt: skip
        assert any((out / "checkpoints").iterdir())
        obs = jax.random.normal(jax.random.PRNGKey(0), (3, pol.meta["obs_size"]))
        act = checkpoint.act_fn(pol.meta)(pol.params, pol.normalizer, obs)
        assert act.shape == (3, pol.meta["action_size"]) and bool(jnp.all(jnp.isfinite(act)))
        runs.append(out)
    env, agents = relay_matrix.load_agents(runs)
    assert env.name == ENV and sorted(a.group for a in agents) == ["atla", "sappo"]
