"""benchmarks/bench_sac.py's bookkeeping: the update-cost split and joining calls with --merge.

The GPU runs themselves are not tested here (they are measured, see docs/results.md);
this pins the arithmetic that turns their timings into the per-update figures, and that results
from different cards are never put in one file.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_sac  # noqa: E402

H100 = {"device": "NVIDIA H100 80GB HBM3", "platform": "gpu"}


def test_split_update_cost_on_hand_numbers():
    # 100 vectorised steps: 2.4 s with 64 updates each, 1.2 s with 1
    split = bench_sac.split_update_cost(2.4, 1.2, 100, 64)
    assert split["iteration_s"] == pytest.approx(0.024)
    assert split["env_and_one_update_s"] == pytest.approx(0.012)
    assert split["per_update_s"] == pytest.approx(0.012 / 63)
    assert split["update_share"] == pytest.approx(0.5)


def _write(path: Path, runs: dict, device: dict) -> str:
    path.write_text(json.dumps({"runs": runs, "device": device, "settings": {}}))
    return str(path)


def _brax(sps: float) -> dict:
    curve = [{"step": 1000, "wall_s": 10.0, "return": 100.0}]
    return {"steps_per_s": sps, "final_return": 100.0, "train_wall_s": 10.0, "curve": curve}


def test_merge_joins_calls_and_computes_the_comparison(tmp_path):
    a = _write(
        tmp_path / "a.json",
        {"hopper": {"brax": _brax(6400.0), "brax_lean": {"steps": 1000, "steps_per_s": 12800.0}}},
        H100,
    )
    ours = {
        **_brax(5760.0),
        "compile_s": 20.0,
        "curve": [{"step": 1000, "wall_s": 9.0, "return": 90.0}],
    }
    b = _write(tmp_path / "b.json", {"hopper": {"ours": ours}}, H100)
    out = tmp_path / "c.json"
    bench_sac.main(["--envs", "hopper", "--parts", "", "--merge", a, b, "--out", str(out)])
    merged = json.loads(out.read_text())
    r = merged["runs"]["hopper"]
    assert merged["device"] == H100  # kept from the merged files, not this machine's
    assert set(r) >= {"brax", "brax_lean", "ours", "comparison", "brax_split"}
    assert r["comparison"]["speedup"] == pytest.approx(0.9)
    assert r["comparison"]["ours ret@wall"] == 90.0
    # brax: 128 envs / 6400 = 20 ms a vectorised step with 64 updates, 10 ms with 1
    assert r["brax_split"]["per_update_s"] == pytest.approx(0.010 / 63)


def test_merge_refuses_results_of_different_cards(tmp_path):
    a = _write(tmp_path / "a.json", {"hopper": {"brax": _brax(6400.0)}}, H100)
    b = _write(tmp_path / "b.json", {"hopper": {}}, {"device": "NVIDIA H200"})
    with pytest.raises(SystemExit, match="different cards"):
        bench_sac.main(["--envs", "hopper", "--parts", "", "--merge", a, b])
    with pytest.raises(SystemExit, match="not found"):
        bench_sac.main(["--parts", "", "--merge", str(tmp_path / "missing.json")])


def test_kernel_count_counts_loop_bodies_once_per_iteration():
    import jax
    import jax.numpy as jnp
    import update_kernels

    def program(trips):
        def f(x, w):
            return jax.lax.fori_loop(0, trips, lambda i, y: jnp.tanh(y @ w) + 1.0, x)

        x, w = jnp.ones((4, 8)), jnp.ones((8, 8))
        return update_kernels.count_kernels(jax.jit(f).lower(x, w).compile().as_text())

    five, ten = program(5), program(10)
    (loop,) = [lp for lp in ten["loops"] if lp["trip"] == 10]
    assert loop["body_kernels"] >= 1
    per_iteration = loop["body_kernels"] + loop["cond_kernels"]
    assert ten["kernels"] - five["kernels"] == 5 * per_iteration
    assert sum(ten["by_op"].values()) == ten["kernels"]
