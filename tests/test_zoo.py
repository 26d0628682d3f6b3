"""The zoo: the shipped agents and state files match their manifest, `zoo:` specs resolve
wherever policies are taken, `add_runs` / `add_states` write folders that verify, `verify` catches
a changed, missing or stray file, and relay_matrix takes shipped states instead of playing the
strangers' episodes. Only the last two tests compile programs."""

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import pytest
import relay_helpers as H

from relayjax import checkpoint, relay, relay_matrix, zoo
from relayjax.relay import Protocol


def test_the_shipped_zoo_matches_its_manifests():
    assert "hopper" in zoo.envs()
    for env in zoo.envs():
        assert zoo.verify(env) == [], env
        files = zoo.policy_files(env)
        assert files and all(f.parent.name == env for f in files)
        # strangers of more than one method: the relay matrix has off-diagonal cells to show
        assert len({checkpoint.load_policy(f).meta["method"] for f in files}) >= 2
        # every agent's states, for the protocol the manifest names, where relay_matrix looks
        proto, states = zoo.protocol(env), zoo.manifest(env)["states"]["files"]
        assert [e["agent"] for e in states] == [f.name for f in files]
        env_obj, agents = relay_matrix.load_agents([f"zoo:{env}"])
        for a in agents:
            path = relay_matrix.shipped_states_path(a, env_obj, proto)
            assert path.is_file() and relay.load_states(path).meta["policy_sha256"] == a.sha256


def test_state_file_specs_name_the_shipped_states_of_those_agents():
    sac = zoo.state_files("hopper", "sac")
    assert [relay.load_states(f).meta["policy_file"] for f in sac] == [
        f.name for f in zoo.policy_files("hopper", "sac")
    ]
    assert zoo.expand_state_files(["zoo:hopper/sac", "x.npz"]) == sac + [Path("x.npz")]
    assert zoo.expand_state_files(["zoo:hopper/sta_s1"]) == zoo.state_files("hopper", "sta_s1")
    assert len(zoo.expand_state_files(["zoo:hopper"])) == len(zoo.policy_files("hopper"))
    with pytest.raises(ValueError, match="zoo:hopper has no 'td4' agents"):
        zoo.expand_state_files(["zoo:hopper/td4"])


def test_verify_catches_changed_stale_and_stray_state_files(tmp_path):
    z = tmp_path / "zoo"
    shutil.copytree(zoo.ZOO_DIR / "hopper", z / "hopper")
    assert zoo.verify("hopper", z) == []
    states = z / "hopper" / "states"
    first, second = sorted(states.glob("*.npz"))[:2]
    first.write_bytes(second.read_bytes())
    shutil.copyfile(second, states / "stray.npz")
    problems = zoo.verify("hopper", z)
    assert f"states/{first.name}: sha256 differs from the manifest's" in problems
    assert any(p.startswith(f"states/{first.name}: meta policy_sha256 is not") for p in problems)
    assert "states/stray.npz: not in zoo.json" in problems
    # the protocol's digest (or relay.CACHE_VERSION) changed: no file is where relay_matrix looks
    m = zoo.manifest("hopper", z)
    m["states"]["protocol"]["episodes"] += 1
    (z / "hopper" / "zoo.json").write_text(json.dumps(m))
    looks = [p for p in zoo.verify("hopper", z) if "relay_matrix looks for" in p]
    assert len(looks) == len(m["states"]["files"])


def test_protocol_flags_start_from_the_protocol_of_protocol(tmp_path):
    base = relay_matrix.protocol_base(["zoo:hopper", "--protocol", "zoo:hopper", "--out", "x"])
    assert base == zoo.protocol("hopper") and base != Protocol()
    args = relay_matrix.build_parser(base).parse_args(["a", "--out", "x", "--max-states", "7"])
    assert relay_matrix.protocol_from_args(args, base) == Protocol(
        **{**base.to_dict(), "max_states": 7}
    )
    # an earlier matrix's summary.json (or its directory), and a plain JSON of fields
    (tmp_path / "summary.json").write_text(json.dumps({"protocol": {"episodes": 3}, "x": 1}))
    assert relay_matrix.load_protocol(tmp_path) == Protocol(episodes=3)
    (tmp_path / "p.json").write_text(json.dumps({"episodes": 3, "lenght": 9}))
    with pytest.raises(ValueError, match=r"unknown protocol fields \['lenght'\]; allowed"):
        relay_matrix.load_protocol(tmp_path / "p.json")
    with pytest.raises(FileNotFoundError, match="--protocol nope.json: no such file; allowed"):
        relay_matrix.load_protocol("nope.json")
    assert relay_matrix.main(["zoo:hopper", "--out", "x", "--protocol", "nope.json"]) == 2


def test_zoo_specs_resolve_wherever_policies_are_taken():
    every = zoo.policy_files("hopper")
    assert checkpoint.find_policies(["zoo:hopper"]) == every
    sta = checkpoint.find_policies(["zoo:hopper/sta"])
    assert sta and set(sta) < set(every)
    assert {checkpoint.load_policy(f).meta["method"] for f in sta} == {"sta"}
    env, agents = relay_matrix.load_agents(["zoo:hopper/sac"], test_only=["zoo:hopper/sta"])
    n_sac_sta = len(zoo.policy_files("hopper", "sac")) + len(zoo.policy_files("hopper", "sta"))
    assert env.name == "hopper" and len(agents) == n_sac_sta
    assert {a.group for a in agents if a.stranger} == {"sac"}
    with pytest.raises(ValueError, match=r"no zoo for env 'walker9'.*hopper"):
        checkpoint.find_policies(["zoo:walker9"])
    with pytest.raises(
        ValueError,
        match=r"no 'td4' agents; methods: atla, ppo, sac, sappo, sta, td3; agents: sac_s0",
    ):
        zoo.resolve("zoo:hopper/td4")
    # one agent by its name, where a tool loads a single policy
    one = checkpoint.load_policy("zoo:hopper/sac_s1")
    assert one.meta["seed"] == 1 and one.meta["method"] == "sac"
    with pytest.raises(ValueError, match=r"zoo:hopper/sta names 2 agents.*zoo:hopper/sta_s0"):
        checkpoint.load_policy("zoo:hopper/sta")


def _fake_run(root, env, method, seeds):
    run = root / method
    (run / "policies").mkdir(parents=True)
    summary = []
    for s in seeds:
        pol = H.stand("sac", seed=s)
        pol.meta.update(env=env, method=method, name=f"{method}_s{s}")
        path = checkpoint.save_policy(run / "policies" / f"{method}_s{s}", pol)
        summary.append({"seed": s, "policy": str(path), "env_steps": 1000, "eval_return": 12.5})
    (run / "run.json").write_text(json.dumps({"env": env, "preset": "tiny", "steps": 1000}))
    (run / "summary.json").write_text(json.dumps(summary))
    return run


def test_add_runs_writes_a_zoo_that_verifies_and_verify_catches_changes(tmp_path):
    runs = [_fake_run(tmp_path, "hopper", "sac", [0, 1]), _fake_run(tmp_path, "hopper", "sta", [0])]
    z = tmp_path / "zoo"
    zoo.add_runs("hopper", runs, "a test", "pytest", zoo_dir=z)
    assert zoo.envs(z) == ["hopper"] and zoo.verify("hopper", z) == []
    names = [p.name for p in zoo.policy_files("hopper", zoo_dir=z)]
    assert names == ["sac_s0.policy", "sac_s1.policy", "sta_s0.policy"]
    entry = zoo.manifest("hopper", z)["agents"][0]
    assert entry["eval_return"] == 12.5 and entry["env_steps"] == 1000
    assert "| sac_s1.policy | sac | 1 | 1,000 | 12 |" in zoo.describe("hopper", z)

    folder = z / "hopper"
    (folder / "sac_s0.policy").write_bytes((folder / "sta_s0.policy").read_bytes())
    (folder / "sac_s1.policy").unlink()
    (folder / "stray.policy").write_bytes((folder / "sta_s0.policy").read_bytes())
    problems = zoo.verify("hopper", z)
    assert any(p.startswith("sac_s0.policy: sha256 differs") for p in problems)
    assert any("sac_s0.policy: meta method = 'sta', manifest 'sac'" in p for p in problems)
    assert "sac_s1.policy: missing" in problems
    assert "stray.policy: not in zoo.json" in problems

    with pytest.raises(ValueError, match="a run of env 'walker2d', not 'hopper'"):
        zoo.add_runs("hopper", [_fake_run(tmp_path / "w", "walker2d", "sac", [0])], "", "", z)


def test_add_runs_keep_adds_agents_with_their_own_provenance(tmp_path):
    z = tmp_path / "zoo"
    zoo.add_runs("hopper", [_fake_run(tmp_path, "hopper", "sac", [0])], "cpu", "first", zoo_dir=z)
    td3 = _fake_run(tmp_path, "hopper", "td3", [0, 1])
    zoo.add_runs("hopper", [td3], "a GPU", "second", "late", zoo_dir=z, keep=True)
    assert zoo.verify("hopper", z) == []
    names = [p.name for p in zoo.policy_files("hopper", zoo_dir=z)]
    assert names == ["sac_s0.policy", "td3_s0.policy", "td3_s1.policy"]
    text = zoo.describe("hopper", z)
    assert "trained on cpu" in text and "td3_s0, td3_s1: trained on a GPU" in text
    assert "`second`. late" in text
    with pytest.raises(ValueError, match="two agents would both be td3_s0.policy"):
        zoo.add_runs("hopper", [td3], "a GPU", "again", zoo_dir=z, keep=True)
    # added to the shipped zoo: the kept agents keep their states, the new have none yet
    z2 = tmp_path / "zoo2"
    shutil.copytree(zoo.ZOO_DIR / "hopper", z2 / "hopper")
    naive = _fake_run(tmp_path, "hopper", "naive", [0, 1, 2])
    with pytest.raises(ValueError, match=r"naive has no policy of seed 3, 5; its seeds: 0, 1, 2"):
        zoo.add_runs("hopper", [naive], "a GPU", "", zoo_dir=z2, keep=True, seeds=[0, 3, 5])
    zoo.add_runs("hopper", [naive], "a GPU", "second", zoo_dir=z2, keep=True, seeds=[0, 2])
    assert zoo.verify("hopper", z2) == [] and len(zoo.state_files("hopper", "sac", z2)) == 2
    assert [p.name for p in zoo.policy_files("hopper", "naive", z2)] == [
        "naive_s0.policy",
        "naive_s2.policy",
    ]
    with pytest.raises(ValueError, match="no state files for naive_s0.policy, naive_s2.policy"):
        zoo.state_files("hopper", zoo_dir=z2)


def test_states_cli_defaults_to_the_envs_shipped_protocol():
    from relayjax.zoo import __main__ as cli

    assert cli._states_protocol(["states", "--env", "walker2d"]) == zoo.protocol("walker2d")
    assert cli._states_protocol(["states", "--env", "ant"]) == Protocol(**zoo.STATES_PROTOCOL)


def test_cli_lists_and_verifies_the_zoo():
    out = subprocess.run(
        [sys.executable, "-m", "relayjax.zoo", "verify"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert "zoo:hopper: ok" in out.stdout
    listing = subprocess.run(
        [sys.executable, "-m", "relayjax.zoo"], capture_output=True, text=True, check=True
    )
    assert "**zoo:hopper**: trained on" in listing.stdout


def test_relay_matrix_takes_the_zoos_shipped_states(tmp_path, capsys):
    out = tmp_path / "m"
    flags = ["--protocol", "zoo:hopper", "--max-states", "6", "--max-batch", "64", "--no-progress"]
    rc = relay_matrix.main(
        ["zoo:hopper/sac", "--test-only", "zoo:hopper/sta", "--out", str(out)] + flags
    )
    assert rc == 0
    err = capsys.readouterr().err
    assert "states of 2 stranger(s) from state files beside their policies" in err
    assert "generating" not in err  # no stranger episodes played
    with open(out / "pairs.csv") as f:
        pairs = list(csv.DictReader(f))
    n_sac, n_sta = len(zoo.policy_files("hopper", "sac")), len(zoo.policy_files("hopper", "sta"))
    # every stranger x every agent; a stranger on its own states is the reference replay
    assert len(pairs) == n_sac * (n_sac + n_sta)
    assert sum(r["self"] == "True" for r in pairs) == n_sac
    assert {r["stranger"].split("_")[0] for r in pairs} == {"sac"}
    assert {r["n_states"] for r in pairs if r["self"] == "False"} == {"6"}
    # the cache holds the shipped states, naming the policy where it was found
    states = [relay.load_states(p) for p in (out / "states").glob("*.npz")]
    assert len(states) == n_sac
    assert all(Path(s.meta["policy_file"]).parent == zoo.ZOO_DIR / "hopper" for s in states)


@pytest.mark.cheap_compile
def test_add_states_ships_states_that_relay_matrix_then_takes(tmp_path, capsys):
    z = tmp_path / "zoo"
    (z / "hopper").mkdir(parents=True)
    for f in zoo.policy_files("hopper", "sac"):
        shutil.copyfile(f, z / "hopper" / f.name)
    m = zoo.manifest("hopper")
    m["agents"] = [a for a in m["agents"] if a["method"] == "sac"]
    del m["states"]
    (z / "hopper" / "zoo.json").write_text(json.dumps(m))
    proto = Protocol(episodes=2, horizon=40, states_per_episode=2, length=10, lengths=(5,))
    made = zoo.add_states("hopper", proto, zoo_dir=z, max_batch=64, progress=False)
    assert zoo.verify("hopper", z) == [] and zoo.protocol("hopper", z) == proto
    assert "generating controllable states for 2 stranger(s)" in capsys.readouterr().err
    entries = zoo.manifest("hopper", z)["states"]["files"]
    assert [e["n_states"] for e in entries] == [2, 2]
    assert [e["devices"] for e in entries] == [jax.device_count()] * 2
    assert all(e["file"].startswith("states/") for e in entries)

    again = relay_matrix.relay_matrix(
        [z / "hopper"], tmp_path / "m", proto, max_batch=64, progress=False
    )
    err = capsys.readouterr().err
    assert "from state files beside their policies" in err and "generating" not in err
    # the same states, so the same matrix as the run that made them
    assert again.failure.markdown() == made.failure.markdown()
    assert again.pairs == made.pairs

    # a rerun keeps each state file and the device count it was made with, not this run's
    m = zoo.manifest("hopper", z)
    for e in m["states"]["files"]:
        e["devices"] = 7
    (z / "hopper" / "zoo.json").write_text(json.dumps(m))
    zoo.add_states("hopper", proto, zoo_dir=z, max_batch=64, progress=False)
    kept = zoo.manifest("hopper", z)["states"]["files"]
    assert [(e["file"], e["sha256"]) for e in kept] == [(e["file"], e["sha256"]) for e in entries]
    assert [e["devices"] for e in kept] == [7, 7]
    assert zoo.verify("hopper", z) == []
