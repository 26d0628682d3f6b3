"""The zoo: the shipped agents match their manifest, `zoo:` specs resolve wherever policies are
taken, `add_runs` writes a folder that verifies, and `verify` catches a changed, missing or stray
file. Nothing here compiles a program."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import relay_helpers as H

from relayjax import checkpoint, relay, relay_matrix, zoo


def test_the_shipped_zoo_matches_its_manifests():
    assert "hopper" in zoo.envs()
    for env in zoo.envs():
        assert zoo.verify(env) == [], env
        files = zoo.policy_files(env)
        assert files and all(f.parent.name == env for f in files)
        # strangers of more than one method: the relay matrix has off-diagonal cells to show
        assert len({checkpoint.load_policy(f).meta["method"] for f in files}) >= 2


def test_zoo_specs_resolve_wherever_policies_are_taken():
    every = zoo.policy_files("hopper")
    assert checkpoint.find_policies(["zoo:hopper"]) == every
    sta = checkpoint.find_policies(["zoo:hopper/sta"])
    assert sta and set(sta) < set(every)
    assert {checkpoint.load_policy(f).meta["method"] for f in sta} == {"sta"}
    env, agents = relay_matrix.load_agents(["zoo:hopper/sac"], test_only=["zoo:hopper/sta"])
    assert env.name == "hopper" and len(agents) == len(every)
    assert {a.group for a in agents if a.stranger} == {"sac"}
    with pytest.raises(ValueError, match=r"no zoo for env 'walker9'.*hopper"):
        checkpoint.find_policies(["zoo:walker9"])
    with pytest.raises(ValueError, match=r"no 'td4' agents; methods: sac, sta; agents: sac_s0"):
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


@pytest.mark.cheap_compile
def test_relay_matrix_of_the_zoos_agents(tmp_path):
    out = tmp_path / "m"
    flags = [
        "--episodes", "2", "--horizon", "40", "--states-per-episode", "2", "--length", "10",
        "--lengths", "5", "10", "--thresholds", "5", "--max-batch", "64", "--no-progress",
    ]  # fmt: skip
    rc = relay_matrix.main(
        ["zoo:hopper/sac", "--test-only", "zoo:hopper/sta", "--out", str(out)] + flags
    )
    assert rc == 0
    with open(out / "pairs.csv") as f:
        pairs = list(csv.DictReader(f))
    n_sac, n_sta = len(zoo.policy_files("hopper", "sac")), len(zoo.policy_files("hopper", "sta"))
    # every stranger x every agent; a stranger on its own states is the reference replay
    assert len(pairs) == n_sac * (n_sac + n_sta)
    assert sum(r["self"] == "True" for r in pairs) == n_sac
    assert {r["stranger"].split("_")[0] for r in pairs} == {"sac"}
    states = [relay.load_states(p) for p in (out / "states").glob("*.npz")]
    assert len(states) == n_sac
    assert all(Path(s.meta["policy_file"]).parent == zoo.ZOO_DIR / "hopper" for s in states)
