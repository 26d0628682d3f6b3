"""benchmarks/sta_variants.py's table: a run's failure per stranger group from per-policy
counts, a tested policy's own states left out (as the relay matrix leaves out self pairs).

The relay itself runs on the GPU (docs/results.md), not here.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import sta_variants  # noqa: E402


def _policy(run: str, name: str, relay: dict, falls: float = 0.0) -> dict:
    return {
        "policy": f"runs/{run}/policies/{name}.policy",
        "run": run,
        "relay": relay,
        "ordinary_return": 1000.0,
        "ordinary_falls": falls,
        "buffers_lost": 0,
    }


def _row(md: str, run: str) -> list[str]:
    line = next(x for x in md.splitlines() if x.startswith(f"| {run} "))
    return [c.strip() for c in line.strip("|").split("|")]


def test_a_policys_own_states_are_not_one_of_its_strangers():
    strangers = ["sac_s0", "sac_s1", "ppo_s2"]
    relay = {"sac_s0": [0, 100], "sac_s1": [40, 100], "ppo_s2": [10, 100]}
    res = {
        "strangers": strangers,
        "policies": [
            _policy("sac", "sac_s0", relay),  # stranger sac_s0 itself: its 0% is left out
            _policy("sta", "sta_s500", relay),  # not a stranger: every cell counts
        ],
    }
    md = sta_variants.table([res])
    sac, sta = _row(md, "sac"), _row(md, "sta")
    # columns: variant, seeds, sac strangers, ppo strangers, all, return, falls
    assert sac[2] == "40.0 ± 0.0" and sta[2] == "20.0 ± 0.0"
    assert sac[3] == sta[3] == "10.0 ± 0.0"
    assert sac[4] == "25.0 ± 0.0"  # mean of 40 and 10
    assert sta[4] == f"{100 * (0 + 0.4 + 0.1) / 3:.1f} ± 0.0"


def test_a_runs_figure_is_mean_and_std_over_its_seeds_and_marks_lost_buffers():
    res = {
        "strangers": ["td3_s0"],
        "policies": [
            _policy("sta", "sta_s0", {"td3_s0": [10, 100]}, falls=0.1),
            _policy("sta", "sta_s1", {"td3_s0": [30, 100]}, falls=0.3),
        ],
    }
    res["policies"][1]["buffers_lost"] = 1
    row = _row(sta_variants.table([res]), "sta (1 resumed without buffers)")
    assert row[1] == "2" and row[2] == "20.0 ± 10.0" and row[-2] == "20.0 ± 10.0"
    # steady: falls in at most 10% of ordinary episodes, so only the first agent
    assert row[-1] == "1: 10.0 ± 0.0"


def test_a_run_without_steady_agents_says_so():
    res = {"strangers": ["td3_s0"], "policies": [_policy("sac", "sac_s0", {"td3_s0": [1, 2]}, 0.5)]}
    assert _row(sta_variants.table([res]), "sac")[-1] == "0"
