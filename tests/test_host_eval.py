"""relayjax.host_eval: one evaluation at a time in a background thread, on the host device."""

import subprocess
import sys
import textwrap
import threading
import time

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


def test_an_abandoned_evaluation_does_not_hold_the_process_exit():
    # a child submits an evaluation that would play for a minute, abandons it, and exits: with
    # an executor's worker thread the exit waited for the minute
    child = textwrap.dedent(
        """
        import time
        from relayjax import host_eval
        ev = host_eval.HostEval(host_eval.host_device())
        ev.submit(lambda *a: time.sleep(60), {}, 0.0, [0], {})
        ev.close(wait=False)
        print("closed", flush=True)
        """
    )
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "closed" in out.stdout, out.stderr
    assert time.perf_counter() - t0 < 40  # import jax and go: seconds, not the minute
