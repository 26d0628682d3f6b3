"""The workaround for jaxlib 0.10's CPU deadlock in batched LAPACK calls (relayjax.xla_cpu)."""

import os
import select
import subprocess
import sys
import tempfile
import textwrap

import pytest

from relayjax import xla_cpu

# Each hang program below calls its jitted function for SECONDS of wall time and then prints
# "done". Whether a call hangs is a race (two pool workers must both be waiting in jaxlib's
# ParallelBatchMap at once), so the programs make many calls rather than a fixed few: on the
# 2-core VM, with both cores busy with other work (CI runs two test files at once), the
# four-Cholesky program hung within 41 calls (about 1 s) in six runs out of six, and the
# two-device one within 42 (0.6 s), where a program of two Choleskys and 200 calls had once
# finished. The controls look for a call that does not return (`_hangs`), and give the race
# CONTROL_SECONDS of calls: with a training run beside the suite, the four-Cholesky program
# once made its 10 s of calls without hanging, and alone beside a training run the two-device
# one took 71 s, its start included, to hang.
SECONDS = 10
CONTROL_SECONDS = 120
STARTUP_S = 90  # for the first call: interpreter, jax and the compile, on a busy machine
STALL_S = 10  # for each later call (milliseconds when it returns): none back by then is a hang

# Four independent batched Cholesky factorisations in one program, each after a parallel
# kernel: on a 2-thread intra-op pool (PJRT_NPROC=2) two workers end up waiting in
# ParallelBatchMap and the program never returns, unless relayjax.xla_cpu's flag is set.
_FOUR_CHOLESKYS = textwrap.dedent(
    f"""
    import relayjax  # first: it sets XLA_FLAGS
    import os, time
    import jax, jax.numpy as jnp

    def spd(x):
        x = jnp.tanh(x)
        return x @ jnp.swapaxes(x, -1, -2) + 9 * jnp.eye(x.shape[-1])

    @jax.jit
    def f(xs):
        return [jnp.linalg.cholesky(spd(k * x)).sum() for k, x in enumerate(xs, 1)]

    xs = [jax.random.normal(jax.random.key(i), (4096, 9, 9)) for i in range(4)]
    start = time.monotonic()
    while time.monotonic() - start < float(os.environ.get("HANG_SECONDS", {SECONDS})):
        jax.block_until_ready(f(xs))
        print("call", flush=True)
    print("done")
    """
)


def _env(env_vars: dict[str, str]) -> dict[str, str]:
    """Our environment without XLA_FLAGS and PJRT_NPROC, with `env_vars`."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PJRT_NPROC")}
    env.update(JAX_PLATFORMS="cpu", **env_vars)
    return env


def _output(program: str, env_vars: dict[str, str], timeout: float) -> str | None:
    """`program`'s stdout, run with `_env(env_vars)`, or None if it hung for `timeout` s."""
    env = _env(env_vars)
    cmd = [sys.executable, "-c", program]
    try:
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def _hangs(program: str, env_vars: dict[str, str]) -> bool:
    """Whether a call of `program` (one of the hang programs, calling for CONTROL_SECONDS) did
    not return: no line within STARTUP_S of the start, or within STALL_S of the last line,
    before "done". Where it hangs at once this takes STALL_S after the start; where the machine
    is busy it gives the race longer than a fixed timeout would."""
    env = _env({**env_vars, "HANG_SECONDS": str(CONTROL_SECONDS)})
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", program], env=env, stdout=subprocess.PIPE, stderr=err
        )
        out, wait = b"", STARTUP_S
        try:
            while b"done" not in out:
                if not select.select([proc.stdout], [], [], wait)[0]:
                    return True
                chunk = os.read(proc.stdout.fileno(), 1 << 16)
                if not chunk:  # it exited before "done": an error, not a hang
                    err.seek(0)
                    raise AssertionError(f"exit {proc.wait()}: {err.read()[-2000:].decode()}")
                out, wait = out + chunk, STALL_S
            return False
        finally:
            proc.kill()
            proc.wait()


def _finishes(xla_flags: str | None, timeout: float) -> bool:
    """Whether the four-Cholesky program finished on a 2-thread pool within `timeout` seconds."""
    flags = {} if xla_flags is None else {"XLA_FLAGS": xla_flags}
    out = _output(_FOUR_CHOLESKYS, {"PJRT_NPROC": "2", **flags}, timeout)
    return out is not None and "done" in out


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


@pytest.mark.slow  # a child process, ~20 s
@pytest.mark.skipif(not xla_cpu.needs_workaround(), reason="this jaxlib has no such hang")
def test_importing_relayjax_avoids_the_hang():
    assert _finishes(None, timeout=120), "concurrent Choleskys hung although relayjax set the flag"


@pytest.mark.slow
@pytest.mark.skipif(not xla_cpu.needs_workaround(), reason="this jaxlib has no such hang")
def test_the_program_does_hang_without_the_workaround():
    # the control: with the scheduler back on, the same program hangs, so the test above would
    # catch the workaround going missing (a finished run here means the program no longer
    # reproduces the hang: make it harder, or drop the workaround if jaxlib fixed it)
    flags = {"PJRT_NPROC": "2", "XLA_FLAGS": f"--{xla_cpu.FLAG}=true"}
    assert _hangs(_FOUR_CHOLESKYS, flags), f"{CONTROL_SECONDS} s of calls and no hang"


# The same wait across devices: a Cholesky sharded over two CPU devices, on a process pinned to
# two cores. Each device's share runs on a worker of the one pool, so on a 2-thread pool both
# workers wait and nothing runs the pieces. use_cpu_cores widens the pool to 3 threads.
_TWO_DEVICES = textwrap.dedent(
    f"""
    import os, time
    os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:2])
    import relayjax
    from relayjax import sharding
    import jax, jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec as P

    assert sharding.use_cpu_cores(2)
    print("PJRT_NPROC", os.environ.get("PJRT_NPROC"))
    rows = NamedSharding(jax.make_mesh((2,), ("d",)), P("d"))

    @jax.jit
    def f(a):
        x = jnp.tanh(a)
        return jnp.linalg.cholesky(x @ jnp.swapaxes(x, -1, -2) + 9 * jnp.eye(9)).sum((-1, -2))

    a = jax.device_put(jax.random.normal(jax.random.key(0), (8192, 9, 9)), rows)
    start = time.monotonic()
    while time.monotonic() - start < float(os.environ.get("HANG_SECONDS", {SECONDS})):
        jax.block_until_ready(f(a))
        print("call", flush=True)
    print("done")
    """
)


def test_widen_pool_only_where_devices_fill_it():
    env: dict[str, str] = {}
    assert not xla_cpu.widen_pool(1, env) and env == {}
    mine = {"PJRT_NPROC": "2"}
    assert not xla_cpu.widen_pool(64, mine) and mine == {"PJRT_NPROC": "2"}
    many = xla_cpu.cores() + 1  # more devices than cores: no spare thread without the fix
    assert xla_cpu.widen_pool(many, env) == xla_cpu.needs_workaround()
    if env:
        assert env == {"PJRT_NPROC": str(many + 1)}


@pytest.mark.slow  # a child process, ~18 s
@pytest.mark.skipif(not xla_cpu.needs_workaround(), reason="this jaxlib has no such hang")
@pytest.mark.skipif(xla_cpu.cores() < 2, reason="needs two cores")
def test_two_cpu_devices_do_not_hang():
    out = _output(_TWO_DEVICES, {}, timeout=120)
    assert out is not None, "a Cholesky sharded over 2 CPU devices hung on a 2-core process"
    assert "PJRT_NPROC 3" in out and "done" in out


@pytest.mark.slow
@pytest.mark.skipif(not xla_cpu.needs_workaround(), reason="this jaxlib has no such hang")
@pytest.mark.skipif(xla_cpu.cores() < 2, reason="needs two cores")
def test_two_cpu_devices_hang_on_a_two_thread_pool():
    # the control: the user's PJRT_NPROC=2 is kept, and the program hangs, so the test above
    # would catch widen_pool going missing
    assert _hangs(_TWO_DEVICES, {"PJRT_NPROC": "2"}), f"{CONTROL_SECONDS} s of calls and no hang"
