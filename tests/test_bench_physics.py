"""benchmarks/bench_physics.py: the model it times is the one our envs integrate, and without
warp-lang it measures the JAX rows alone and says why.

The GPU comparison itself is measured, not tested (docs/results.md).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_physics  # noqa: E402

from relayjax import physics  # noqa: E402

pytestmark = pytest.mark.cheap_compile


@pytest.mark.parametrize("name", ["hopper", "humanoid"])
def test_physics_model_carries_braxs_solver_options(name):
    from relayjax.envs import make_env

    m, frames = bench_physics.physics_model(name)
    sys_ = make_env(name).brax_env.sys
    assert frames == make_env(name).brax_env._n_frames
    assert m.opt.timestep == pytest.approx(float(sys_.opt.timestep))
    for f in ("iterations", "ls_iterations", "solver", "disableflags"):
        assert getattr(m.opt, f) == int(getattr(sys_.opt, f)), f
    # brax overrides Humanoid's solver on its sys only; the copy must not touch brax's model
    if name == "humanoid":
        assert m.opt.iterations == 1 and sys_.mj_model.opt.iterations != 1


def test_contact_bounds_cover_a_random_rollout():
    import mujoco

    m, _ = bench_physics.physics_model("hopper")
    ncon, nefc = physics.contact_bounds(m, steps=300)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(5)
    for _ in range(300):
        d.ctrl[:] = rng.uniform(-1, 1, m.nu)
        mujoco.mj_step(m, d)
        assert d.ncon <= ncon and d.nefc <= nefc


@pytest.mark.slow
def test_quick_run_writes_rows(tmp_path, monkeypatch):
    # as on a machine without warp-lang, whether or not this one has it
    monkeypatch.setattr(bench_physics, "warp_available", lambda: "warp-lang is not installed")
    out = tmp_path / "physics.json"
    assert bench_physics.main(["--quick", "--impl", "jax", "warp", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["warp_missing"] == "warp-lang is not installed"
    (row,) = res["rows"]
    assert row["impl"] == "jax" and row["envs"] == 32 and row["vs_jax"] == 1.0
    assert row["env_steps_per_s"] == pytest.approx(row["physics_steps_per_s"] / 4)
    assert res["agreement"] == {}


@pytest.mark.slow
def test_a_second_call_goes_on_where_the_first_stopped(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_physics, "warp_available", lambda: "warp-lang is not installed")
    out = tmp_path / "physics.json"
    argv = ["--envs", "hopper", "--batch", "8", "16", "--steps", "5", "--impl", "jax"]
    assert bench_physics.main([*argv[:3], "8", *argv[5:], "--out", str(out)]) == 0
    first = json.loads(out.read_text())["rows"]
    assert [r["envs"] for r in first] == [8]
    measured = []
    real = bench_physics.measure
    monkeypatch.setattr(
        bench_physics, "measure", lambda row, *a: measured.append(row["envs"]) or real(row, *a)
    )
    assert bench_physics.main([*argv, "--out", str(out)]) == 0
    assert measured == [16]  # the row of 8 worlds is not measured again
    rows = json.loads(out.read_text())["rows"]
    assert [r["envs"] for r in rows] == [8, 16] and rows[0] == {**first[0], "vs_jax": 1.0}


def test_rows_of_another_device_are_refused(tmp_path):
    out = tmp_path / "physics.json"
    out.write_text(json.dumps({"device": "NVIDIA H200", "rows": []}))
    with pytest.raises(ValueError, match="measured on NVIDIA H200"):
        bench_physics.main(["--quick", "--impl", "jax", "--out", str(out)])


def test_the_layer_benchmark_names_a_bad_job(tmp_path):
    import bench_physics_layers

    with pytest.raises(SystemExit, match="bad job 'relay:hopper'"):
        bench_physics_layers.main(["--jobs", "relay:hopper", "--out", str(tmp_path / "x.json")])
    with pytest.raises(ValueError, match="bad job 'train:hopper:ppo'"):
        bench_physics_layers.measure("train:hopper:ppo", "jax", True, tmp_path, 1.0)
