"""relayjax.host_eval: one evaluation at a time in a background thread, on the host device."""

import subprocess
import sys
import textwrap
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import host_eval


def test_an_evaluation_runs_on_the_host_and_comes_back_with_its_tag():
    dev = host_eval.host_device()
    assert dev is not None and dev.platform == "cpu"
    gate = threading.Event()

    @jax.jit
    def program(params, normalizer, keys):
        return {"eval_return": params["w"].sum(1) + normalizer + keys[:, 0]}

    def gated(*args):
        gate.wait(10)  # the evaluation is still playing until the test lets it finish
        return program(*args)

    ev = host_eval.HostEval(dev)
    params = {"w": jnp.ones((2, 3))}
    keys = jnp.zeros((2, 2), jnp.uint32)
    ev.submit(gated, params, 1.0, keys, {"steps": [5, 5]})
    params["w"] = params["w"] * 0  # a later update of the training state does not reach it
    assert ev.busy and ev.collect() is None  # still playing
    with pytest.raises(RuntimeError, match="still in flight"):
        ev.submit(gated, params, 1.0, keys, {})
    gate.set()
    out, tag = ev.collect(wait=True)
    np.testing.assert_array_equal(out["eval_return"], [4.0, 4.0])
    assert isinstance(out["eval_return"], np.ndarray) and tag == {"steps": [5, 5]}
    assert not ev.busy and ev.collect(wait=True) is None  # nothing in flight

    def boom(*_):
        raise ValueError("bad device")

    ev.submit(boom, params, 1.0, keys, {})
    with pytest.raises(ValueError, match="bad device"):  # an error surfaces in collect
        ev.collect(wait=True)
    ev.close()


@pytest.mark.slow  # three child processes, ~33 s
def test_an_abandoned_evaluation_ends_before_the_process_exits_cleanly(tmp_path):
    # a child submits an evaluation (JAX work after a pause, then a mark in a file), abandons
    # it, and exits. A daemon thread was killed where the interpreter's exit found it, and
    # inside JAX that aborted the process (SIGABRT) about one exit in six; the exit now waits
    # for the evaluation to end
    mark = tmp_path / "played"
    child = textwrap.dedent(
        f"""
        import pathlib, time
        import jax.numpy as jnp
        from relayjax import host_eval

        def program(*args):
            time.sleep(2)
            out = jnp.ones(3).sum()
            pathlib.Path({str(mark)!r}).write_text("done")
            return out

        ev = host_eval.HostEval(host_eval.host_device())
        ev.submit(program, {{}}, 0.0, [0], {{}})
        ev.close(wait=False)
        print("closed", flush=True)
        """
    )
    for _ in range(3):
        mark.unlink(missing_ok=True)
        out = subprocess.run(
            [sys.executable, "-c", child], capture_output=True, text=True, timeout=120
        )
        assert out.returncode == 0 and "closed" in out.stdout, out.stderr
        assert mark.read_text() == "done"
