"""The Colab notebooks run top to bottom with their own small default config (nbclient); a cell
that raises fails the test, with the cell's traceback.

The three notebooks run in order in ONE kernel, as a user would run them one after another:
02 and 03 then find 01's trained agents and relay matrix on disk (each notebook also recreates
them itself when they are missing), and the kernel keeps JAX's compiled MJX programs between
them. The user namespace is cleared (`%reset -f`) before 02 and 03, so that a notebook cannot
lean on a variable that only an earlier notebook defined.
"""

import os
import time
from pathlib import Path

import pytest
from conftest import CHEAP_XLA_FLAGS

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
jupyter_client = pytest.importorskip("jupyter_client")

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
ORDER = ("01_quickstart.ipynb", "02_relay_matrix.ipynb", "03_analysis.ipynb")
CELL_TIMEOUT = 900  # seconds per cell: MJX compiles slowly on a loaded 2-core CPU


def test_every_notebook_is_listed():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == sorted(ORDER)


@pytest.mark.slow
def test_notebooks_run_top_to_bottom(tmp_path):
    import jax

    env = dict(os.environ)
    env["RELAYJAX_NB_WORKDIR"] = str(tmp_path)
    # share the test suite's persistent compilation cache (conftest.py), so that programs the
    # other tests compiled are not compiled again
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        env["RELAYJAX_JAX_CACHE"] = str(cache)
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    # XLA's CPU backend without its expensive optimisations: compiling the notebooks' MJX programs
    # dominates their run time (about 40% less here), and their tiny runs hardly notice slower code
    if not os.environ.get("RELAYJAX_TEST_OPTIMIZE"):
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {CHEAP_XLA_FLAGS}".strip()
    # the video cell compiles its own MJX program; rendering is tested in test_render.py
    env["RELAYJAX_NB_VIDEO"] = "0"
    # the zoo's relay run compiles programs of another architecture; test_zoo.py runs the zoo
    env["RELAYJAX_NB_ZOO"] = "0"
    km = jupyter_client.KernelManager(kernel_name="python3")
    km.start_kernel(env=env, cwd=str(tmp_path))
    times = {}
    try:
        for i, name in enumerate(ORDER):
            nb = nbformat.read(NOTEBOOKS / name, as_version=4)
            if i:
                nb.cells.insert(0, nbformat.v4.new_code_cell("%reset -f"))
            t0 = time.perf_counter()
            client = nbclient.NotebookClient(
                nb, km=km, timeout=CELL_TIMEOUT, allow_errors=False, kernel_name="python3"
            )
            client.execute()
            times[name] = time.perf_counter() - t0
            errors = [
                o
                for c in nb.cells
                if c.cell_type == "code"
                for o in c.get("outputs", [])
                if o.get("output_type") == "error"
            ]
            assert not errors, f"{name}: {errors}"
    finally:
        km.shutdown_kernel(now=True)
    print("notebook wall times (s):", {k: round(v, 1) for k, v in times.items()})
    # what the notebooks claim to produce is on disk
    expected = [
        "runs/hopper/sac/policies/sac_s0.policy",
        "runs/hopper/sta/policies/sta_s100.policy",
        "matrix/hopper/heatmap_failure.png",
        "matrix/hopper/pairs.csv",
        "ablations/table_L.md",
        "analysis/q_detection/q_hist.png",
        "analysis/tsne/tsne_agents.png",
        "analysis/tsne/tsne_relay_sta_s100.png",
        "analysis/tsne/tsne_sta_pool.png",
    ]
    missing = [p for p in expected if not (tmp_path / p).is_file()]
    assert not missing, f"notebooks did not write {missing}"
    assert all((tmp_path / p).stat().st_size > 0 for p in expected)
