"""benchmarks/bench_presets.py's bookkeeping: the runs it starts and what it reads back from
their metrics.jsonl. The runs themselves are measured on the GPU (docs/results.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_presets  # noqa: E402


def test_a_run_is_a_preset_with_its_own_overrides():
    assert bench_presets.split_run("paper") == ("paper", [])
    assert bench_presets.split_run("paper:num_envs=128,updates_per_step=128") == (
        "paper",
        ["num_envs=128", "updates_per_step=128"],
    )
    a = argparse.Namespace(
        env="walker2d", algo="sac", seeds=5, eval_episodes=20, budget_s=400.0, set=["gamma=0.98"]
    )
    cmd = bench_presets.train_cmd(a, "paper:num_envs=128", 10_000, Path("/tmp/r"))
    # the paper preset's 3M steps, an evaluation every 10k of them, the overrides passed on
    assert cmd[cmd.index("--steps") + 1] == "3000000"
    assert cmd[cmd.index("--evals") + 1] == "300"
    assert cmd[cmd.index("--budget-s") + 1] == "400.0"
    sets = [cmd[i + 1] for i, x in enumerate(cmd) if x == "--set"]
    assert sets == ["num_envs=128", "gamma=0.98"]


def test_evaluations_pool_the_seeds_and_skip_an_unfinished_one(tmp_path):
    rows = [
        {"seed": 0, "step": 0, "chunk": 0, "eval_return": 1.0, "eval_failure_rate": 1.0},
        {"seed": 1, "step": 0, "chunk": 0, "eval_return": 3.0, "eval_failure_rate": 0.5},
        {"seed": 0, "step": 100, "chunk": 1, "wall_s": 50.0},
        {"seed": 1, "step": 100, "chunk": 1, "wall_s": 50.0},
        {"seed": 0, "step": 200, "chunk": 2, "wall_s": 60.0, "eval_return": 10.0}
        | {"eval_failure_rate": 0.25},
        {"seed": 1, "step": 200, "chunk": 2, "wall_s": 61.0, "eval_return": 20.0}
        | {"eval_failure_rate": 0.0},
        # the budget stopped the run while only one seed's row of this evaluation was logged
        {"seed": 0, "step": 300, "chunk": 3, "wall_s": 70.0, "eval_return": 99.0}
        | {"eval_failure_rate": 0.0},
    ]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    got = bench_presets.evaluations(tmp_path, seeds=2)
    assert [r["env_steps"] for r in got] == [0, 200]
    assert got[0]["wall_s"] == 0.0 and got[1]["wall_s"] == 61.0
    assert got[1]["return"] == pytest.approx(15.0) and got[1]["return_std"] == pytest.approx(5.0)
    assert got[1]["failure_rate"] == pytest.approx(0.125)
    assert got[1]["returns"] == [10.0, 20.0] and got[1]["failure_rates"] == [0.25, 0.0]
    # 200 env steps per seed in the 20 s between chunk 1 and chunk 3
    assert bench_presets.steps_per_s(tmp_path) == pytest.approx(200 / 20.0)


def test_a_resume_goes_on_with_the_runs_it_finds_and_only_those(tmp_path):
    a = argparse.Namespace(
        env="walker2d", algo="sac", seeds=2, eval_episodes=20, budget_s=300.0, set=None
    )
    run = tmp_path / "run0"
    a.resume = True
    with pytest.raises(ValueError, match="no run of 'default'"):
        bench_presets.command(a, "default", 10_000, run)
    run.mkdir()
    (run / "run.json").write_text("{}")
    cmd = bench_presets.command(a, "default", 10_000, run)
    assert cmd[cmd.index("--resume") + 1] == str(run)
    assert cmd[cmd.index("--budget-s") + 1] == "300.0"
    assert "--preset" not in cmd and "--seeds" not in cmd  # the run's own settings
    a.resume = False
    with pytest.raises(ValueError, match="give --resume"):
        bench_presets.command(a, "default", 10_000, run)


def test_an_evaluation_logged_again_by_a_resume_counts_each_seed_once(tmp_path):
    rows = [
        {"seed": 0, "step": 100, "chunk": 1, "wall_s": 50.0, "eval_return": 1.0}
        | {"eval_failure_rate": 1.0},
        # stopped before the checkpoint: the resume plays this evaluation again
        {"seed": 0, "step": 100, "chunk": 1, "wall_s": 80.0, "eval_return": 5.0}
        | {"eval_failure_rate": 0.0},
        {"seed": 1, "step": 100, "chunk": 1, "wall_s": 81.0, "eval_return": 3.0}
        | {"eval_failure_rate": 0.5},
    ]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    (got,) = bench_presets.evaluations(tmp_path, seeds=2)
    assert got["return"] == pytest.approx(4.0) and got["failure_rate"] == pytest.approx(0.25)
    assert got["wall_s"] == 81.0


def test_the_tail_pools_the_last_evaluations_falls_and_keeps_each_seed():
    rows = [
        {"env_steps": 100 * i, "return": 10.0 * i, "failure_rate": 0.1 * i}
        | {"returns": [10.0 * i - 1, 10.0 * i + 1], "failure_rates": [0.0, 0.2 * i]}
        for i in range(4)
    ]
    t = bench_presets.tail(rows, 2, episodes=40)
    assert t["from_env_steps"] == 200 and t["episodes"] == 80
    assert t["falls"] == 20 and t["failure_rate"] == pytest.approx(0.25)  # 8 + 12 of 80
    assert t["ci95"][0] < 0.25 < t["ci95"][1]
    assert t["return"] == pytest.approx(25.0)
    assert t["per_seed_return"] == pytest.approx([24.0, 26.0])
    assert t["per_seed_failure_rate"] == pytest.approx([0.0, 0.5])
    assert bench_presets.tail(rows, 5, episodes=40) is None
