"""Raw physics stepping, MJX's JAX implementation against MuJoCo Warp (`impl="warp"`).

    python benchmarks/bench_physics.py --out results/physics.json          # GPU: 4 envs x 1k-32k
    python benchmarks/bench_physics.py --quick                              # CPU smoke test

Each env's own model: brax's `sys.mj_model` with the solver options brax sets on its `sys`
(Ant and Humanoid: Newton, 1 iteration, 4 line-search steps, Euler damping off; Hopper and
Walker2d: MuJoCo's defaults), so both implementations integrate what our envs integrate. A timed
program is a `lax.scan` of `--steps` physics steps of `jax.vmap(mjx.step)` over N worlds, each
step with fresh uniform random controls; worlds start at qpos0 with small random velocities.
Env steps/s = physics steps/s / the env's frame skip (brax's `n_frames`).

Warp sizes its contact and constraint buffers up front: `naconmax` (contacts over all worlds)
and `njmax` (constraints per world). They are set from a CPU MuJoCo rollout of the same model
under random controls (its largest ncon / nefc, doubled, plus a margin); a world that needs more
than that drops contacts, so the agreement columns (the largest |qpos| difference between the
two implementations after 1 and after `--agree-steps` env steps of the same controls from the
same start) are the check that the bounds hold: chaotic models drift apart over long rollouts
in any case, but a one-step gap far above float32 rounding means the two do not integrate the
same model, or that the solver stops short of convergence (brax's 1-iteration Humanoid does:
docs/results.md).

Columns: compile_s (lower + compile; an env's JAX programs compile in parallel threads, so
each is its own time, not a share of a wall time), physics_steps_per_s and env_steps_per_s
(median of 3), temp_mib and argument_mib (XLA's memory analysis of the compiled program: its
scratch, and its inputs, the worlds), and the agreement gaps. The JSON is written after every
row: the same command with the same --out goes on where a call was cut short (on the same kind
of device). Without warp-lang (`pip install 'relayjax[warp]'`) only the JAX rows are measured
and the JSON says why. Our auto-reset step and relay chunk on Warp need the env layer on it,
which is built only if this raw comparison pays for it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MJX_WARP_ENABLED", "true")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (  # noqa: E402
    compile_all,
    device_info,
    previous_payload,
    print_table,
    time_fn,
    write_json,
)

from relayjax import physics  # noqa: E402
from relayjax.envs import PAPER_ENVS, make_env  # noqa: E402


def physics_model(name: str) -> tuple[mujoco.MjModel, int]:
    """The env's MuJoCo model with brax's solver options, and its frame skip."""
    brax_env = make_env(name).brax_env
    return physics.mj_model(brax_env), int(brax_env._n_frames)


def start_data(m: mujoco.MjModel, mx: Any, n: int, bounds: tuple[int, int], key: jax.Array):
    """N worlds at qpos0 with velocities ~ N(0, 0.01^2)."""
    impl = str(mx.impl.value if hasattr(mx.impl, "value") else mx.impl)
    kw = {"naconmax": n * bounds[0], "njmax": bounds[1]} if impl == "warp" else {}

    @jax.jit
    def init(keys):
        def one(k):
            d = mjx.make_data(m, impl=impl, **kw)
            return d.replace(qvel=0.01 * jax.random.normal(k, (m.nv,)))

        return jax.vmap(one)(keys)

    return init(jax.random.split(key, n))


def rollout(mx: Any, m: mujoco.MjModel, steps: int):
    """jit(d, key) -> d after `steps` physics steps of random controls (the same controls for
    every impl, given the key)."""
    lo = jnp.asarray(m.actuator_ctrlrange[:, 0], jnp.float32)
    hi = jnp.asarray(m.actuator_ctrlrange[:, 1], jnp.float32)
    step = jax.vmap(mjx.step, in_axes=(None, 0))

    def run(d, key):
        def body(d, k):
            u = jax.random.uniform(k, d.ctrl.shape, minval=lo, maxval=hi)
            return step(mx, d.replace(ctrl=u)), None

        return jax.lax.scan(body, d, jax.random.split(key, steps))[0]

    return jax.jit(run)


def put_model(m: mujoco.MjModel, impl: str) -> Any:
    """mjx.put_model; Warp's with its overflow prints off (relayjax.physics.put_warp_model)."""
    return physics.put_warp_model(m) if impl == "warp" else mjx.put_model(m, impl=impl)


def program(impl: str, n: int, steps: int, bounds, m) -> tuple[Any, Any, Any]:
    """(jitted rollout, its abstract data, the model on device) of one row; no world is made."""
    mx = put_model(m, impl)
    abstract = jax.eval_shape(lambda k: start_data(m, mx, n, bounds, k), jax.random.PRNGKey(1))
    return rollout(mx, m, steps), abstract, mx


def measure(row: dict[str, Any], compiled: Any, compile_s: float, mx: Any, m, bounds, frames):
    """Time one compiled row on freshly made worlds."""
    n, steps = row["envs"], row["steps"]
    d = start_data(m, mx, n, bounds, jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    timing = time_fn(lambda: compiled(d, key).qpos)
    mem = compiled.memory_analysis()
    phys = n * steps / timing["median_s"]
    return {
        **row,
        "compile_s": compile_s,
        "physics_steps_per_s": phys,
        "env_steps_per_s": phys / frames,
        "temp_mib": getattr(mem, "temp_size_in_bytes", 0) / 2**20 if mem else None,
        "argument_mib": getattr(mem, "argument_size_in_bytes", 0) / 2**20 if mem else None,
        **timing,
    }


def measure_env(name: str, impls, batches, steps: int, done: set, record) -> tuple:
    """Every (impl, batch) row of one env not in `done`: the JAX programs compiled in parallel
    threads first (XLA compiles one program per thread; Warp builds its kernels itself, once),
    then each row timed alone; `record(row)` gets each as it is measured. Returns the env's
    model, frame skip and Warp buffer bounds, for the agreement check."""
    m, frames = physics_model(name)
    bounds = physics.contact_bounds(m)
    print(f"{name}: frame skip {frames}, warp bounds {bounds} per world", file=sys.stderr)
    todo = [(i, n) for n in batches for i in impls if (name, i, n, steps) not in done]
    progs = {(i, n): program(i, n, steps, bounds, m) for i, n in todo}
    key = jax.random.PRNGKey(2)
    jobs = {(i, n): (progs[i, n][0], (progs[i, n][1], key)) for i, n in todo if i == "jax"}
    compiled = compile_all(jobs) if jobs else {}
    for i, n in todo:
        fn, abstract, mx = progs[i, n]
        if (i, n) in compiled:
            exe, compile_s = compiled[i, n]
        else:
            t = time.perf_counter()
            exe = fn.lower(abstract, key).compile()
            compile_s = time.perf_counter() - t
        row = {"env": name, "impl": i, "envs": n, "steps": steps}
        record(measure(row, exe, compile_s, mx, m, bounds, frames))
    return m, frames, bounds


def agreement(m, frames: int, bounds, env_steps: int, n: int = 64) -> dict[str, float]:
    """Largest |qpos| gap between the two implementations after 1 and after `env_steps` env
    steps from the same start and controls."""
    out = {}
    for label, k in (("gap_1", frames), (f"gap_{env_steps}", frames * env_steps)):
        finals = []
        for impl in ("jax", "warp"):
            mx = put_model(m, impl)
            d = start_data(m, mx, n, bounds, jax.random.PRNGKey(1))
            finals.append(np.asarray(rollout(mx, m, k)(d, jax.random.PRNGKey(3)).qpos))
        out[label] = float(np.nanmax(np.abs(finals[0] - finals[1])))
    return out


def warp_available() -> str | None:
    try:
        import warp  # noqa: F401
    except ImportError as e:
        return f"warp-lang is not installed ({e}); pip install 'relayjax[warp]'"
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--envs", nargs="+", default=list(PAPER_ENVS), choices=PAPER_ENVS)
    p.add_argument("--batch", nargs="+", type=int, default=[1024, 4096, 8192, 32768])
    p.add_argument("--steps", type=int, default=200, help="physics steps per timed program")
    p.add_argument("--impl", nargs="+", default=["jax", "warp"], choices=["jax", "warp"])
    p.add_argument("--agree-steps", type=int, default=50, help="env steps of the agreement check")
    p.add_argument("--quick", action="store_true", help="CPU smoke test: hopper, 32 worlds")
    p.add_argument("--out")
    args = p.parse_args(argv)
    if args.quick:
        args.envs, args.batch, args.steps, args.agree_steps = ["hopper"], [32], 20, 5
    missing = warp_available()
    impls = [i for i in args.impl if i == "jax" or missing is None]
    if missing:
        print(f"note: {missing}; measuring jax only", file=sys.stderr)
    info = device_info()
    old = previous_payload(args.out, info)
    rows, agree = list(old.get("rows", [])), dict(old.get("agreement", {}))
    done = {(r["env"], r["impl"], r["envs"], r["steps"]) for r in rows}

    def record(row: dict[str, Any]) -> None:
        rows.append(row)
        print_table([row], ["env", "impl", "envs", "env_steps_per_s", "compile_s"])
        write_json(
            args.out, {**info, "command": " ".join(sys.argv), "rows": rows, "agreement": agree}
        )

    for name in args.envs:
        m, frames, bounds = measure_env(name, impls, args.batch, args.steps, done, record)
        if "warp" in impls and "jax" in impls and name not in agree:
            agree[name] = agreement(m, frames, bounds, args.agree_steps)
            print(f"{name} agreement: {agree[name]}", file=sys.stderr)
    jax_rows = {(x["env"], x["envs"]): x for x in rows if x["impl"] == "jax"}
    for r in rows:
        base = jax_rows.get((r["env"], r["envs"]))
        r["vs_jax"] = r["env_steps_per_s"] / base["env_steps_per_s"] if base else None
    cols = ["env", "impl", "envs", "env_steps_per_s", "vs_jax", "compile_s", "temp_mib"]
    print_table(rows, cols)
    write_json(
        args.out,
        {
            **info,
            "command": " ".join(sys.argv),
            "warp_missing": missing,
            "rows": rows,
            "agreement": agree,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
