"""The paper's transcribed tables (relayjax.paper) and study.md's side-by-side rendering."""

import math

import numpy as np

from relayjax import paper, study
from relayjax.analysis.ablations import AblationTable


def test_transcribed_tables_have_every_cell_of_the_paper():
    for env in ("humanoid", "walker2d", "hopper", "ant"):
        t1 = paper.table1(env)
        robust = paper.ROBUST[env]
        assert list(t1) == ["sac", "td3", "ppo", robust]
        assert all(list(r) == ["Reference", "sac", "td3", "ppo", robust] for r in t1.values())
    # a few cells read back from the .tex by hand
    assert paper.table1("hopper")["td3"]["td3"] == (19.8, 22.1)
    assert paper.table1("humanoid")["sappo"]["td3"] == (96.2, 5.66)
    assert paper.table1("walker2d")["ppo"]["Reference"] == (0.0, 0.0)
    assert paper.table4("hopper")["ordinary"]["sta"] == {
        "return": (3686, 58),
        "failure": (0.42, 0.77),
    }
    assert paper.table4("humanoid")["sappo"]["naive"]["failure"] == (58.1, 49.3)
    assert set(paper.table4("walker2d")) == {"ordinary", "sac", "td3", "ppo", "atla"}
    assert paper.table4("ant") == {} and paper.table1("inverted_pendulum") == {}


def test_beside_the_paper_puts_ours_and_theirs_in_one_cell():
    rows = [  # matrix_failure.csv: % and pair counts; td3 -> ppo had no pairs
        {"stranger": "sac", "Reference": "1.5", "Reference_n": "5", "sac": "12.25", "sac_n": "20"},
        {"stranger": "td3", "Reference": "0", "Reference_n": "5", "ppo": "nan", "ppo_n": "0"},
    ]
    relay = AblationTable(
        "t", "failure_rate", ["sac", "td3"], ["SAC", "STA"],
        mean=np.array([[0.30, 0.10], [0.25, math.nan]]), std=np.zeros((2, 2)),
        n=np.array([[20, 25], [25, 0]]),
    )  # fmt: skip
    ordinary = {
        m: {"return": (3000.0, 10.0, 5), "failure": (0.02, 0.01, 5)} for m in ("sac", "sta")
    }
    t4 = study.Table4(["sac", "sta"], ordinary, relay)
    md = study.beside_paper_markdown("hopper", rows, t4)
    assert "| sac | 1.5 / 0.4 | 12.2 / 32.6 | - / 44.1 | - / 62.1 | - / 40.8 |" in md
    assert "| td3 | 0.0 / 0.5 | - / 31.9 | - / 19.8 | - / 70.2 | - / 43.8 |" in md
    assert "| ordinary return | 3000 / 3662 | - / 3609 | 3000 / 3686 |" in md
    assert "| ordinary failure (%) | 2.0 / 5.8 | - / 0.3 | 2.0 / 0.4 |" in md
    assert "| relay, stranger sac (%) | 30.0 / 32.6 | - / 2.6 | 10.0 / 9.8 |" in md
    assert "| relay, stranger atla (%) | - / 30.6 | - / 4.7 | - / 10.2 |" in md
    assert "no tables" in study.beside_paper_markdown("inverted_pendulum", rows, t4)
