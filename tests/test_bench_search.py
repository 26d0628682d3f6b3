"""benchmarks/bench_search.py: a row's arithmetic on hand-made outcomes, and (slow) one small
CEM search on Hopper with the zoo's agents, written as a row and a state file, that a second
call with the same --out does not measure again.

The suites at their real sizes are measured on the GPU (docs/results.md), not here.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_search  # noqa: E402
import common  # noqa: E402

from relayjax import relay, search  # noqa: E402


def test_wilson_interval_brackets_the_rate_and_is_nan_without_states():
    lo, hi = bench_search.ci95(5, 10)
    assert lo < 0.5 < hi and lo == pytest.approx(0.2366, abs=1e-3)
    assert bench_search.ci95(0, 20)[0] == 0.0 and bench_search.ci95(20, 20)[1] == 1.0
    assert all(math.isnan(x) for x in bench_search.ci95(0, 0))


def test_a_row_compares_the_suite_with_as_many_random_seeds():
    seed_failed = np.array([True] + [False] * 9)  # the test agent fails from 1 of 10 seeds
    found = search.SearchResult(
        states=None,
        seed_index=np.array([2, 5, 7, 9]),
        test_failure_step=np.array([10, 20, 30, 40]),
        seeds_test_failed=seed_failed,
        seeds_reference_failure_rate=0.0,
        evaluated=80,
        env_steps=1000,
        seconds=2.0,
    )
    row = bench_search.row_of(
        "t", "cem", found, np.array([False, False, False, True]), np.ones(4, bool)
    )
    assert row["suite"] == 4 and row["seeds"] == 10
    assert row["reference_survival"] == 0.75 and row["replay_failure"] == 1.0
    assert row["seeds_failure"] == pytest.approx(0.1) and row["found_per_s"] == 2.0
    # 4 of the 10 seeds, drawn the same way every time
    fails, n = bench_search.random_sample_failure(seed_failed, 4)
    assert n == 4 and row["random_failure"] == fails / 4
    assert bench_search.random_sample_failure(seed_failed, 4) == (fails, n)
    assert bench_search.random_sample_failure(seed_failed, 50)[1] == 10  # at most every seed


def test_an_earlier_output_of_another_device_is_refused(tmp_path):
    out = tmp_path / "rows.json"
    out.write_text(json.dumps({"device": "NVIDIA H200", "rows": [{"a": 1}]}))
    assert common.previous_payload(str(out), {"device": "NVIDIA H200"})["rows"] == [{"a": 1}]
    assert common.previous_payload(str(tmp_path / "none.json"), {"device": "cpu"}) == {}
    with pytest.raises(ValueError, match="measured on NVIDIA H200, not cpu: give another --out"):
        common.previous_payload(str(out), {"device": "cpu"})


@pytest.mark.slow
def test_a_tiny_cem_search_is_a_row_and_a_state_file_and_is_not_run_twice(tmp_path, capsys):
    out, states = tmp_path / "search.json", tmp_path / "states"
    argv = [
        "--reference", "zoo:hopper/sac_s1", "--seeds", "zoo:hopper/sac_s1",
        "--tests", "zoo:hopper/ppo_s200", "--methods", "cem", "--max-seeds", "8",
        "--length", "100", "--candidates", "8", "--iterations", "2",
        "--out", str(out), "--states-out", str(states),
    ]  # fmt: skip
    assert bench_search.main(argv) == 0
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 1 and rows[0]["test"] == "ppo_s200" and rows[0]["method"] == "cem"
    row = rows[0]
    # the zoo's PPO agent stands from all 8 seeds but not from every state near them (as in
    # tests/test_search.py, with the same settings)
    assert row["seeds"] == 8 and row["seeds_failure"] == 0.0 and row["first_of_method"]
    assert 1 <= row["suite"] <= 8 and row["random_failure"] == 0.0
    st = relay.load_states(row["states_file"])
    assert len(st) == row["suite"] and st.meta["search_test"] == "ppo_s200"
    # the reference survived every returned state (the search's constraint), and the test
    # agent fails on them again in a separate evaluation (the CPU is bit-exact)
    assert row["reference_survival"] == 1.0 and st.passed.all()
    assert row["replay_failure"] == 1.0
    capsys.readouterr()
    assert bench_search.main(argv) == 0  # the row is there: nothing is measured again
    assert json.loads(out.read_text())["rows"] == rows
    assert "[ppo_s200 cem]" not in capsys.readouterr().err
