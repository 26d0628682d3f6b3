"""The workaround for jaxlib 0.10's CPU deadlock in batched LAPACK calls (relayjax.xla_cpu)."""

import os
import subprocess
import sys
import textwrap

import pytest

from relayjax import xla_cpu

# Two independent batched Cholesky factorisations in one program, each after a parallel kernel:
# on a 2-thread intra-op pool (PJRT_NPROC=2) both workers end up waiting in jaxlib's
# ParallelBatchMap and the program never returns, unless relayjax.xla_cpu's flag is set.
# 200 calls take about 2 s when they do not hang.
_TWO_CHOLESKYS = textwrap.dedent(
    """
    import relayjax  # first: it sets XLA_FLAGS
    import jax, jax.numpy as jnp

    def spd(x):
        x = jnp.tanh(x)
        return x @ jnp.swapaxes(x, -1, -2) + 9 * jnp.eye(x.shape[-1])

    @jax.jit
    def f(a, b):
        return jnp.linalg.cholesky(spd(a)).sum(), jnp.linalg.cholesky(spd(2 * b)).sum()

    a, b = (jax.random.normal(jax.random.key(i), (4096, 9, 9)) for i in range(2))
    for _ in range(200):
        jax.block_until_ready(f(a, b))
    print("done")
    """
)


def _run(xla_flags: str | None, timeout: float) -> bool:
    """Whether the program finished within `timeout` seconds (False: it hung)."""
    env = {**os.environ, "PJRT_NPROC": "2", "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    try:
        out = subprocess.run(
            [sys.executable, "-c", _TWO_CHOLESKYS],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return False
    assert out.returncode == 0, out.stderr[-2000:]
    return "done" in out.stdout


def test_with_flag_respects_the_users_setting():
    assert xla_cpu.with_flag("") == f"--{xla_cpu.FLAG}=false"
    assert xla_cpu.with_flag("--xla_foo=1") == f"--xla_foo=1 --{xla_cpu.FLAG}=false"
    mine = f"--{xla_cpu.FLAG}=true"
    assert xla_cpu.with_flag(mine) == mine


def test_only_affected_jaxlib_versions():
    assert xla_cpu.needs_workaround("0.10.2")
    assert not xla_cpu.needs_workaround("0.11.2")
    assert not xla_cpu.needs_workaround("0.9.2")


def test_apply_sets_xla_flags_once():
    env = {"XLA_FLAGS": "--xla_foo=1"}
    changed = xla_cpu.apply(env)
    assert changed == xla_cpu.needs_workaround()
    if changed:
        assert env["XLA_FLAGS"] == f"--xla_foo=1 --{xla_cpu.FLAG}=false"
        assert xla_cpu.apply(env) is False  # already there


@pytest.mark.skipif(not xla_cpu.needs_workaround(), reason="this jaxlib has no such hang")
def test_importing_relayjax_avoids_the_hang():
    assert _run(None, timeout=120), "two concurrent Choleskys hung although relayjax set the flag"


@pytest.mark.skipif(not xla_cpu.needs_workaround(), reason="this jaxlib has no such hang")
def test_the_program_does_hang_without_the_workaround():
    # the control: with the scheduler back on, the same program hangs, so the test above would
    # catch the workaround going missing (a finished run here means the program no longer
    # reproduces the hang: make it harder, or drop the workaround if jaxlib fixed it)
    assert not _run(f"--{xla_cpu.FLAG}=true", timeout=30)
