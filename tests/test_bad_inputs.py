"""Bad inputs and faults against the CLIs: each gives a one-line error naming the culprit (or the
documented fallback), and nothing is lost or half-written. Training runs share test_train_cli's
tiny config, so their programs come from the compile cache."""

import errno
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import serialization

from relayjax import (
    checkpoint,
    evaluate,
    nonfinite,
    outputs,
    relay,
    relay_matrix,
    statefile,
    train,
    zoo,
)
from relayjax.envs import make_env
from relayjax.naive import NaiveSource

pytestmark = pytest.mark.cheap_compile

ENV, STEPS = "inverted_pendulum", 800
ARGS = ["--env", ENV, "--algo", "sac", "--preset", "tiny", "--steps", str(STEPS)]
ARGS += ["--set", "total_steps=12000", "--seeds", "2"]
ARGS += ["--eval-steps", "200", "--checkpoint-minutes", "0", "--quiet"]
KWARGS = dict(preset="tiny", eval_steps=200, checkpoint_minutes=0, progress=False)
KWARGS["overrides"] = {"total_steps": 12_000}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bad") / "run"
    train.main([*ARGS, "--out", str(out)])
    return out


def _one_line_exit(argv, *words):
    with pytest.raises(SystemExit) as e:
        train.main(argv)
    text = str(e.value)
    assert text.startswith("error: ") and "\n" not in text, text
    for w in words:
        assert w in text, text
    return text


def _policy_file(run_dir, seed=0):
    return run_dir / "policies" / f"sac_s{seed}.policy"


def _same_policies(a, b):
    for name in ("params", "normalizer", "critic"):
        for x, y in zip(*(jax.tree.leaves(getattr(p, name)) for p in (a, b)), strict=True):
            np.testing.assert_array_equal(x, y, err_msg=name)


# --------------------------------------------------------------------------------------------
# non-finite training


@pytest.mark.slow
def test_non_finite_training_stops_naming_seed_step_and_quantity(tmp_path):
    out = tmp_path / "nan"
    lrs = ["--set", "actor_lr=1e9", "--set", "critic_lr=1e9", "--set", "alpha_lr=1e9"]
    text = _one_line_exit([*ARGS, *lrs, "--out", str(out)], "seed 0 went non-finite by step")
    assert "_loss = nan" in text and "nothing exported" in text
    assert not (out / "policies").exists() and not (out / "summary.json").exists()
    raw = [json.loads(x) for x in (out / train.METRICS_FILE).read_text().splitlines()]
    losses = [r["critic_loss"] for r in raw if r["seed"] == 0 and "critic_loss" in r]
    assert losses[0] is None  # before the first update: no value, not "nan"
    assert losses[-1] == "nan"  # the chunk that broke, logged as not finite
    assert np.isnan(train.read_metrics(out)[-1]["critic_loss"])
    # the checkpoints kept are all from before it, with finite parameters
    last = max(r["chunk"] for r in raw)
    kept = checkpoint.TrainCheckpointer(out / "checkpoints").steps()
    assert kept and max(kept) < last


def test_non_finite_learning_rate_is_refused():
    _one_line_exit([*ARGS, "--set", "actor_lr=1e999"], "actor_lr takes a finite number")
    _one_line_exit([*ARGS, "--set", "critic_lr=nan"], "critic_lr takes a finite number")


def test_drop_mode_goes_on_without_the_broken_seed(run, tmp_path, monkeypatch):
    real = nonfinite.problems

    def seed1_breaks_at_chunk_8(row, flags):
        broke = row["seed"] == 1 and row["chunk"] >= 8
        return real(row, flags) + (["policy parameters"] if broke else [])

    monkeypatch.setattr(nonfinite, "problems", seed1_breaks_at_chunk_8)
    out = tmp_path / "drop"
    train.main([*ARGS, "--on-nonfinite", "drop", "--out", str(out)])
    assert sorted(p.name for p in (out / "policies").iterdir()) == ["sac_s0.policy"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary[1]["policy"] is None and "seed 1 went non-finite" in summary[1]["dropped"]
    load = checkpoint.load_policy
    _same_policies(load(_policy_file(out)), load(_policy_file(run)))


# --------------------------------------------------------------------------------------------
# resume: flags applied or refused, nothing written before the checks


@pytest.mark.parametrize(
    "flags",
    [
        ["--sta"],
        ["--preset", "default"],  # equal to the parser's default: still given, still refused
        ["--preset", "tiny"],
        ["--seeds", "2"],
        ["--set", "hidden=3"],
        ["--eval-episodes", "4"],
        ["--out", "elsewhere"],
        ["--checkpoint-replay", "never"],
    ],
)
def test_resume_refuses_flags_that_would_change_the_run(run, flags):
    before = (run / train.RUN_FILE).read_bytes()
    _one_line_exit(["--resume", str(run), *flags], "reuses the run's own settings", flags[0])
    assert (run / train.RUN_FILE).read_bytes() == before


def test_resume_refuses_fewer_steps_than_done_before_writing(run):
    before = (run / train.RUN_FILE).read_bytes()
    _one_line_exit(["--resume", str(run), "--steps", "400", "--quiet"], "fewer than the 800")
    assert (run / train.RUN_FILE).read_bytes() == before


def test_resume_applies_steps_evals_and_checkpoint_minutes(tmp_path):
    out = tmp_path / "stopped"

    def stop(info):
        if info["chunk"] == 8:
            raise train.StopTraining("deadline")

    with pytest.raises(train.StopTraining):
        train.train(ENV, "sac", 2, STEPS, out, seed=0, callback=stop, **KWARGS)
    argv = ["--resume", str(out), "--evals", "2", "--checkpoint-minutes", "7", "--quiet"]
    train.main([*argv, "--no-tensorboard"])
    spec = train.load_spec(out)
    assert (spec.evals, spec.checkpoint_minutes) == (2, 7.0)
    assert (out / "summary.json").is_file()


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--steps", "inf"], ["--steps must be a positive whole number, got inf"]),
        (["--steps", "nan"], ["--steps must be a positive whole number, got nan"]),
        (["--set", "hidden=abc"], ["hidden takes a comma-separated list of ints"]),
        (["--set", "hidden=64,x"], ["hidden takes"]),
        (["--checkpoint-minutes", "inf"], ["--checkpoint-minutes must be a finite number"]),
    ],
)
def test_bad_values_name_the_flag_or_field(argv, words, tmp_path):
    _one_line_exit([*ARGS, *argv, "--out", str(tmp_path / "x")], *words)
    assert not (tmp_path / "x").exists()


def test_damaged_run_json_is_named(run, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    (copy / train.RUN_FILE).write_text("{not json")
    _one_line_exit(["--resume", str(copy)], "run.json: not valid json")
    d = json.loads((run / train.RUN_FILE).read_text())
    d["seeds"] = "two"
    (copy / train.RUN_FILE).write_text(json.dumps(d))
    _one_line_exit(["--resume", str(copy)], "run.json: field 'seeds'")


# --------------------------------------------------------------------------------------------
# damaged checkpoints


def _damage(step_dir):
    for f in (step_dir / "state" / "d").iterdir():
        b = bytearray(f.read_bytes())
        b[len(b) // 3 : len(b) // 3 + 64] = b"\xff" * 64
        f.write_bytes(bytes(b))


def test_damaged_latest_checkpoint_falls_back_to_the_older_one(run, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    newest = max(checkpoint.TrainCheckpointer(copy / "checkpoints").steps())
    _damage(copy / "checkpoints" / str(newest))
    train.main(["--resume", str(copy), "--quiet", "--no-tensorboard"])
    err = capsys.readouterr().err
    assert f"checkpoint {newest} is damaged" in err and f"from checkpoint {newest - 1}" in err
    assert (copy / "checkpoints.damaged" / str(newest)).is_dir()
    for s in (0, 1):  # chunk `newest` trained again: the same policies
        _same_policies(
            checkpoint.load_policy(_policy_file(copy, s)),
            checkpoint.load_policy(_policy_file(run, s)),
        )


def test_no_intact_checkpoint_is_one_line_and_rewrites_nothing(run, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    for step in checkpoint.TrainCheckpointer(copy / "checkpoints").steps():
        _damage(copy / "checkpoints" / str(step))
    before = (copy / train.RUN_FILE).read_bytes()
    _one_line_exit(["--resume", str(copy), "--evals", "3"], "no intact checkpoint", "DATA_LOSS")
    assert (copy / train.RUN_FILE).read_bytes() == before


# --------------------------------------------------------------------------------------------
# damaged policies


def _largest_leaf(tree):
    return max(jax.tree.leaves(tree), key=lambda a: np.size(a))


def test_flipped_bytes_in_a_policy_are_refused(run, tmp_path):
    path = tmp_path / "p.policy"
    shutil.copy(_policy_file(run), path)
    raw = bytearray(path.read_bytes())
    kernel = _largest_leaf(serialization.msgpack_restore(bytes(raw))["params"])
    i = raw.find(kernel.tobytes()[:16])
    assert i > 0
    raw[i] ^= 0x01  # the lowest mantissa bit: still a finite number, just not the one saved
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="do not match their checksum"):
        checkpoint.load_policy(path)


def _old_style(src, dst, nan=False):
    """A policy file as written before checksums (the zoo ships some), NaN inside if `nan`."""
    payload = serialization.msgpack_restore(src.read_bytes())
    meta = json.loads(payload["meta"])
    del meta[checkpoint.CHECKSUM_KEY]
    payload["meta"] = json.dumps(meta)
    if nan:
        payload["params"] = jax.tree.map(np.array, payload["params"])  # writeable copies
        _largest_leaf(payload["params"])[0] = np.nan
    dst.write_bytes(serialization.msgpack_serialize(payload))
    return dst


def test_old_policies_without_checksum_load_and_are_checked_for_finiteness(run, tmp_path):
    old = _old_style(_policy_file(run), tmp_path / "old.policy")
    _same_policies(checkpoint.load_policy(old), checkpoint.load_policy(_policy_file(run)))
    bad = _old_style(_policy_file(run), tmp_path / "nan.policy", nan=True)
    with pytest.raises(ValueError, match=r"nan.policy: params.* not finite"):
        checkpoint.load_policy(bad)
    # and the tools that read it refuse it, in one line
    assert evaluate.main([str(bad), "--episodes", "1", "--no-progress"]) == 2


def test_a_non_finite_policy_is_never_written(run, tmp_path):
    pol = checkpoint.load_policy(_policy_file(run))
    pol.params = jax.tree.map(lambda x: x * np.nan, pol.params)
    with pytest.raises(ValueError, match="not written"):
        checkpoint.save_policy(tmp_path / "nan", pol)
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------------------------
# output locations and OS errors


def test_out_under_a_file_is_refused_before_any_work(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("")
    _one_line_exit([*ARGS, "--out", str(f / "run")], "not a directory", str(f))
    agents = str(tmp_path / "none")
    for main in (evaluate.main, relay_matrix.main):
        assert main([agents, "--out", str(f / "out")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "not a directory" in err and "\n" not in err


def test_read_only_location_is_refused(tmp_path, monkeypatch):
    def read_only(*a, **kw):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(outputs.tempfile, "mkstemp", read_only)
    with pytest.raises(outputs.OutputNotWritable, match="Read-only file system"):
        outputs.check_writable(tmp_path / "a" / "b")
    _one_line_exit([*ARGS, "--out", str(tmp_path / "x")], "cannot write there", "Read-only")
    assert not (tmp_path / "x").exists()


def test_a_full_disk_during_training_is_one_line_and_keeps_the_checkpoints(
    run, tmp_path, monkeypatch
):
    save = checkpoint.TrainCheckpointer.save

    def fills_at_5(self, step, state, info):
        if step >= 5:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.directory))
        save(self, step, state, info)

    monkeypatch.setattr(checkpoint.TrainCheckpointer, "save", fills_at_5)
    out = tmp_path / "full"
    _one_line_exit([*ARGS, "--out", str(out)], "checkpoints: No space left on device")
    monkeypatch.undo()
    train.main(["--resume", str(out), "--quiet", "--no-tensorboard"])  # the space is back
    for s in (0, 1):
        _same_policies(
            checkpoint.load_policy(_policy_file(out, s)),
            checkpoint.load_policy(_policy_file(run, s)),
        )


def test_damaged_protocol_file_is_named(tmp_path, capsys):
    p = tmp_path / "protocol.json"
    p.write_text("[1, 2")
    assert relay_matrix.main([str(tmp_path), "--protocol", str(p), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "protocol.json: not valid json" in err and "\n" not in err


# --------------------------------------------------------------------------------------------
# state files (relayjax's own format), checked where they are read

ZOO_STATES = sorted((Path(zoo.__file__).parent / "hopper" / "states").glob("sac_*.npz"))


def _state_arrays():
    with np.load(ZOO_STATES[0], allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _rows_cut(a):
    a["episode"] = a["episode"][:-1]
    return a


def _nan_qpos(a):
    a["snap_qpos"] = a["snap_qpos"].copy()
    a["snap_qpos"][2, 1] = np.nan
    return a


@pytest.mark.parametrize(
    "damage, words",
    [
        (b"garbage, not a zip", ["not a relayjax state file, damaged or not an .npz"]),
        ("truncated", ["not a relayjax state file, damaged or not an .npz"]),
        (lambda a: {k: v for k, v in a.items() if k != "snap_qvel"}, ["missing field 'snap_qvel'"]),
        (lambda a: {k: v for k, v in a.items() if k != "meta"}, ["missing field 'meta'"]),
        (_nan_qpos, ["field 'snap_qpos' has non-finite values in 1 state(s), the first state 2"]),
        (_rows_cut, ["field 'episode' has", "rows, field 'snap_qpos' has"]),
    ],
)
def test_a_bad_state_file_is_one_line_naming_file_and_field(tmp_path, damage, words):
    path = tmp_path / "bad.npz"
    if isinstance(damage, bytes):
        path.write_bytes(damage)
    elif damage == "truncated":
        path.write_bytes(ZOO_STATES[0].read_bytes()[:5000])
    else:
        np.savez(path, **damage(_state_arrays()))
    with pytest.raises(ValueError) as e:
        relay.load_states(path)
    text = str(e.value)
    assert text.startswith(f"{path}: ") and "\n" not in text, text
    for w in words:
        assert w in text, text


def test_state_files_are_checked_against_the_env_by_every_reader(tmp_path):
    hopper = make_env("hopper")
    for f in ZOO_STATES:  # the shipped files still load, and fit their env
        assert len(relay.load_states(f, hopper)) > 0
    a = _state_arrays()
    a["snap_qpos"] = a["snap_qpos"][:, :3]
    path = tmp_path / "narrow.npz"
    np.savez(path, **a)
    relay.load_states(path)  # consistent in itself; only the env can tell
    want = f"{path}: field qpos has shape (3,) per state; env hopper has (6,)"
    readers = [
        lambda: relay.load_states(path, hopper),
        lambda: statefile.load_any(path, hopper),
        lambda: NaiveSource.from_files(hopper, [ZOO_STATES[0], path]),
    ]
    for read in readers:
        with pytest.raises(ValueError) as e:
            read()
        assert str(e.value) == want
    a = _state_arrays()
    meta = json.loads(str(a["meta"]))
    a["meta"] = np.array(json.dumps({**meta, "env": "walker2d"}))
    np.savez(path, **a)
    with pytest.raises(ValueError, match=f"{path}: states of env 'walker2d', not 'hopper'"):
        relay.load_states(path, hopper)
