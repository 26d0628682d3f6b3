"""The relay_matrix CLI and API end to end on hand-made Hopper agents (CPU, tiny protocol), and
resuming after a kill.

Four agents of one architecture are strangers and test agents (two 'sac' that stand, a 'td3'
that applies no torque, a 'td3' that falls at once); a 'ppo' agent of another architecture is
test-only. Shapes match test_relay.py, so the two files share compiled programs.
"""

import csv
import json
import shutil

import jax
import numpy as np
import pytest
import relay_helpers as H

from relayjax import checkpoint, relay, relay_matrix
from relayjax.checkpoint import Policy, load_policy, save_policy

FLAGS = [
    "--episodes", "4", "--horizon", "60", "--states-per-episode", "2", "--length", "20",
    "--lengths", "5", "10", "20", "--thresholds", "10", "15", "19", "--max-batch", "64",
    "--no-progress",
]  # fmt: skip
PROTO = relay.Protocol(
    episodes=4,
    horizon=60,
    eta=0.5,
    states_per_episode=2,
    length=20,
    lengths=(5, 10, 20),
    thresholds=(10.0, 15.0, 19.0),
)


@pytest.fixture(scope="module")
def agent_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("agents")
    main = [H.stand(), H.stand("sac", 1, kp=4.0), H.zero(), H.fall()]
    for p in main:
        save_policy(root / "run" / "policies" / p.name, p)
    tiny = save_policy(root / "sta" / "ppo_rand0", H.tiny_random())
    return root / "run", tiny


@pytest.fixture(scope="module")
def full_run(agent_dirs, tmp_path_factory):
    run_dir, tiny = agent_dirs
    out = tmp_path_factory.mktemp("full")
    rc = relay_matrix.main([str(run_dir), "--test-only", str(tiny), "--out", str(out), *FLAGS])
    assert rc == 0
    return out


def _csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_cli_writes_every_output(full_run):
    out = full_run
    for name in (
        "pairs.csv",
        "strangers.csv",
        "matrix_failure.md",
        "matrix_failure.tex",
        "matrix_failure.csv",
        "matrix_return.md",
        "matrix_return.tex",
        "matrix_return.csv",
        "matrix_variants.md",
        "matrix_variants.csv",
        "summary.json",
    ):
        assert (out / name).stat().st_size > 0, name
    assert (out / "heatmap_failure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    # the falling agent has no controllable state: flagged and left out as a stranger
    assert summary["flagged"] == ["td3_fall0"] == summary["excluded"]
    # 3 included strangers x 4 other agents (3 of the main set + the test-only one)
    assert summary["n_pairs"] == 12
    # a fresh run generated the states: its time splits into generation and reference replay
    t = summary["timings_s"]
    assert t["generate_s"] > 0 and t["replay_s"] > 0
    assert t["generate_s"] + t["replay_s"] <= t["states_s"] <= t["total_s"]
    # every agent's provenance: a policy file is its own source
    agents = {a["label"]: a for a in summary["agents"]}
    assert len(agents) == 5 and agents["ppo_rand0"]["stranger"] is False
    for a in agents.values():
        assert a["kind"] == "relayjax policy" and a["source_file"] == a["file"]
        assert a["source_sha256"] == a["sha256"] == relay.file_sha256(a["file"])
    assert "$\\pm$" in (out / "matrix_failure.tex").read_text()


def test_pairs_and_matrix_agree_with_what_the_agents_do(full_run):
    pairs = _csv(full_run / "pairs.csv")
    by = {(p["stranger"], p["test"]): p for p in pairs}
    assert len(pairs) == 3 * 5  # 3 strangers x (self + 4 others)
    assert not any(p["stranger"] == "td3_fall0" for p in pairs)
    for s in ("sac_stand0", "sac_stand1", "td3_zero1"):
        assert by[s, s]["self"] == "True" and float(by[s, s]["failure_rate"]) == 0.0
        assert float(by[s, "td3_fall0"]["failure_rate"]) == 1.0
        assert int(by[s, "td3_fall0"]["n_states"]) == 4
        assert float(by[s, "td3_fall0"]["failure_L5"]) == 0.0  # falls later than 5 steps
        assert float(by[s, "td3_fall0"]["failure_ret_lt10"]) == 1.0
        for t in ("sac_stand0", "sac_stand1"):
            if t != s:
                assert float(by[s, t]["failure_rate"]) == 0.0
                assert float(by[s, t]["mean_return"]) > 15.0
    # the matrix is the mean over pairs: sac strangers vs td3 tests = {zero: 0, fall: 1}
    rows = {r["stranger"]: r for r in _csv(full_run / "matrix_failure.csv")}
    assert set(rows) == {"sac", "td3"}
    assert float(rows["sac"]["td3"]) == pytest.approx(50.0)
    assert float(rows["sac"]["td3_std"]) == pytest.approx(50.0)
    assert int(rows["sac"]["td3_n"]) == 4
    assert float(rows["td3"]["td3"]) == pytest.approx(100.0)  # zero's states, fall tested
    assert float(rows["sac"]["Reference"]) == 0.0 and int(rows["sac"]["Reference_n"]) == 2
    md = (full_run / "matrix_failure.md").read_text()
    assert "| sac | 0.0 ± 0.0 | 0.0 ± 0.0 | 50.0 ± 50.0 |" in md
    variants = _csv(full_run / "matrix_variants.csv")
    assert {v["metric"] for v in variants} == {
        "failure_L5",
        "failure_L10",
        "failure_L20",
        "failure_ret_lt10",
        "failure_ret_lt15",
        "failure_ret_lt19",
    }


def test_state_files_are_loadable_and_keyed_by_file(full_run, agent_dirs):
    run_dir, _ = agent_dirs
    files = sorted((full_run / "states").glob("*.npz"))
    assert len(files) == 4  # one per stranger; the test-only agent has none
    s = relay.load_states(next(f for f in files if f.name.startswith("sac_stand0.")))
    want = relay.file_sha256(run_dir / "policies" / "sac_stand0.policy")
    assert s.meta["policy_sha256"] == want and s.meta["agent"] == "sac_stand0"
    assert s.meta["env"] == "hopper" and s.meta["algo"] == "sac" and s.meta["seed"] == 0
    assert s.meta["protocol"]["episodes"] == 4 and len(s) == 4 and s.passed.all()


def test_states_depend_on_the_params_not_the_file(agent_dirs, full_run, tmp_path):
    """The same network exported again, from another run directory, draws the same states and
    gets the same matrix: strangers' keys hash the params, not the file (whose meta differs)."""
    run_dir, tiny = agent_dirs
    moved = tmp_path / "moved" / "policies"
    for f in sorted((run_dir / "policies").glob("*.policy")):
        p = load_policy(f)
        if p.name == "sac_stand0":
            p = Policy({**p.meta, "run_dir": "/elsewhere/run", "note": "re-exported"}, p.params)
        save_policy(moved / f.name, p)
    old, new = run_dir / "policies" / "sac_stand0.policy", moved / "sac_stand0.policy"
    assert relay.file_sha256(old) != relay.file_sha256(new)
    assert checkpoint.params_sha256(load_policy(old)) == checkpoint.params_sha256(load_policy(new))
    out = tmp_path / "out"
    kwargs = dict(test_only=[tiny], max_batch=64, progress=False, log=lambda m: None)
    relay_matrix.relay_matrix([moved.parent], out, PROTO, **kwargs)
    a, b = (
        relay.load_states(next((d / "states").glob("sac_stand0.*.npz"))) for d in (full_run, out)
    )
    assert a.meta["policy_sha256"] != b.meta["policy_sha256"]
    assert a.meta["params_sha256"] == b.meta["params_sha256"]
    for x, y in zip(jax.tree.leaves(a.snapshots), jax.tree.leaves(b.snapshots), strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.time, b.time)
    assert _numbers(out / "pairs.csv") == _numbers(full_run / "pairs.csv")


class Killed(Exception):
    pass


def test_resume_after_a_kill_gives_the_same_matrix(agent_dirs, full_run, tmp_path):
    run_dir, tiny = agent_dirs
    kwargs = dict(test_only=[tiny], max_batch=64, progress=False, log=lambda m: None)
    done = []

    def kill_after_5(s, t):
        done.append((s, t))
        if len(done) == 5:
            raise Killed

    with pytest.raises(Killed):
        relay_matrix.relay_matrix([run_dir], tmp_path, PROTO, on_pair_done=kill_after_5, **kwargs)
    assert not (tmp_path / "pairs.csv").exists()
    logs, later = [], []
    kwargs["log"] = logs.append
    res = relay_matrix.relay_matrix(
        [run_dir], tmp_path, PROTO, on_pair_done=lambda s, t: later.append((s, t)), **kwargs
    )
    # state files were reused, only the missing pairs ran, and nothing ran twice
    assert not any("generating" in m for m in logs)
    assert "generate_s" not in res.timings and "replay_s" not in res.timings
    assert len(later) == 12 - 5 and not set(later) & set(done)
    for name in ("pairs.csv", "matrix_failure.csv", "matrix_return.csv", "matrix_variants.csv"):
        want = (full_run / name).read_text()
        got = (tmp_path / name).read_text()
        if name == "pairs.csv":  # file paths are the same files, other folders: compare numbers
            want, got = _numbers(full_run / name), _numbers(tmp_path / name)
        assert got == want, name
    assert res.failure.cell(0, 2) == "50.0 ± 50.0"

    # deleted cache entries are recomputed, to the same numbers
    for f in sorted((tmp_path / "pairs").glob("*.npz"))[:3]:
        f.unlink()
    again = relay_matrix.relay_matrix([run_dir], tmp_path, PROTO, **kwargs)
    assert _numbers(tmp_path / "pairs.csv") == _numbers(full_run / "pairs.csv")
    np.testing.assert_array_equal(again.failure.mean, res.failure.mean)


def test_damaged_cache_files_are_set_aside_and_computed_again(agent_dirs, full_run, tmp_path):
    run_dir, tiny = agent_dirs
    out = tmp_path / "out"
    for sub in ("states", "pairs"):
        shutil.copytree(full_run / sub, out / sub)
    sac1 = relay.file_sha256(run_dir / "policies" / "sac_stand1.policy")[:16]
    zero = relay.file_sha256(run_dir / "policies" / "td3_zero1.policy")[:16]
    pair = next((out / "pairs").glob(f"{sac1}-{zero}-*.npz"))
    pair.write_bytes(b"garbage, not a zip")
    states = next((out / "states").glob("sac_stand1.*.npz"))
    states.write_bytes(states.read_bytes()[:1000])  # truncated
    logs, later = [], []
    kwargs = dict(test_only=[tiny], max_batch=64, progress=False, log=logs.append)
    res = relay_matrix.relay_matrix(
        [run_dir], out, PROTO, on_pair_done=lambda s, t: later.append((s, t)), **kwargs
    )
    # each damaged file: one warning naming it, moved aside, computed again; nothing else ran
    for f, kind in ((pair, "pairs"), (states, "states")):
        warned = [m for m in logs if m.startswith("warning: ") and str(f) in m]
        assert len(warned) == 1 and "\n" not in warned[0], logs
        assert (out / f"{kind}.damaged" / f.name).is_file() and f.is_file()
    assert later == [("sac_stand1", "td3_zero1")]
    relay.load_states(states)
    relay_matrix.load_pair(pair)
    assert _numbers(out / "pairs.csv") == _numbers(full_run / "pairs.csv")
    assert res.failure.cell(0, 2) == "50.0 ± 50.0"


def _numbers(path):
    return [{k: v for k, v in r.items() if not k.endswith("_file")} for r in _csv(path)]


def _write(path, meta_over):
    p = H.stand()
    return save_policy(path, Policy({**p.meta, **meta_over}, p.params))


def test_bad_inputs_give_one_line_errors(tmp_path, capsys):
    ok = _write(tmp_path / "ok", {})
    walker = _write(tmp_path / "walker", {"env": "walker2d", "name": "w"})
    big = _write(tmp_path / "big", {"obs_size": 12, "name": "big"})
    junk = tmp_path / "junk.policy"
    junk.write_text("hello")
    cases = [
        ([str(ok), str(walker)], "different envs"),
        ([str(tmp_path / "nope.policy")], "no such file"),
        ([str(junk)], "not a relayjax policy file"),
        ([str(ok), str(big)], "obs_size 12"),
        ([str(ok), "--length", "2000"], "Protocol.length"),
    ]
    for args, msg in cases:
        rc = relay_matrix.main([*args, "--out", str(tmp_path / "o"), "--no-progress"])
        err = capsys.readouterr().err.strip()
        assert rc == 2, args
        assert err.startswith("error: ") and msg in err and "\n" not in err, (args, err)
