"""Multi-device scaling: a SAC population and relay evaluation on 1, 2, 4 (8) devices.

    python benchmarks/bench_scaling.py --devices 1,2,4,8 --out results/scaling.json   # 8 GPUs
    python benchmarks/bench_scaling.py --quick                # CPU smoke test, 4 forced devices

Each device count runs in its own child process that sees only that many devices
(`CUDA_VISIBLE_DEVICES=0..D-1` on GPUs; `--xla_force_host_platform_device_count=D` on the CPU), so
every child uses `relayjax.sharding` exactly as a user's run on a D-device machine would:

  population  weak scaling: `--seeds-per-device` SAC agents per device (seeds = k * D), the seed
              axis sharded over the D devices (train.py's program: collect + replay + updates).
              Throughput = total env steps/s over the population, timed over `--repeats` chunks
              after a compile chunk (median).
  relay       weak scaling: `relay.relay_evaluate` of P random-init (256, 256) policies on
              `--states-per-device` * D restored states for L steps, one chunk, the state axis
              sharded over the devices. Throughput = P * states * L / wall, timed on a second
              call (compile excluded).

Scaling efficiency at D devices = throughput(D) / (D * throughput(1)); the goal is
>= 0.85. Results are only comparable on the same machine: the JSON records the device.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent


def child(args: argparse.Namespace) -> dict[str, Any]:
    """One device count: runs in a process whose visible devices are exactly the D to use."""
    import jax
    import numpy as np

    sys.path.insert(0, str(HERE))
    from bench_relay import random_policies
    from common import device_info, time_population

    from relayjax import checkpoint, relay, sharding
    from relayjax import train as rtrain
    from relayjax.envs import make_env, snapshot

    d = jax.device_count()
    out: dict[str, Any] = {"devices": d, "device": device_info()}
    if "population" in args.parts:
        seeds = args.seeds_per_device * d
        over = {"num_envs": args.num_envs, "chunk_iters": args.chunk_iters}
        if args.quick:
            over.update(hidden=(32, 32), learning_starts=0)
        spec = rtrain.make_spec(
            args.env, "sac", seeds, 10**9, args.preset, over, evals=0, eval_episodes=1
        )
        pop = rtrain.build_population(spec)
        assert sharding.is_sharded(pop.sharding) == (d > 1), pop.sharding
        t = time_population(pop, args.repeats)
        out["population"] = {
            "seeds": seeds,
            "num_envs": pop.cfg.num_envs,
            "chunk_iters": pop.cfg.chunk_iters,
            "chunk_s": t["chunk_s"],
            "warmup_chunks": t["warmup_chunks"],
            "warmup_s": t["warmup_s"],
            "steps_per_s": t["steps_per_s"],
        }
        print(f"[{d} dev] population {out['population']}", flush=True)
    if "relay" in args.parts:
        env = make_env(args.env)
        hidden = (32, 32) if args.quick else (256, 256)
        pols = random_policies(env, args.agents, hidden, jax.random.PRNGKey(0))
        stack = checkpoint.stack_policies(pols)
        n = args.states_per_device * d
        reset = jax.jit(jax.vmap(lambda k: snapshot(env.reset(k), 0)))
        states = jax.tree.map(np.asarray, reset(jax.random.split(jax.random.PRNGKey(1), n)))
        kw = dict(env=env, checkpoints=(args.length,), chunk=n)
        t = time.perf_counter()
        relay.relay_evaluate(stack, states, args.length, **kw)
        first = time.perf_counter() - t
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            relay.relay_evaluate(stack, states, args.length, **kw)
            times.append(time.perf_counter() - t)
        med = float(np.median(times))
        out["relay"] = {
            "agents": args.agents,
            "states": n,
            "length": args.length,
            "wall_s": med,
            "first_call_s": first,
            "steps_per_s": args.agents * n * args.length / med,
        }
        print(f"[{d} dev] relay {out['relay']}", flush=True)
    return out


def device_env(d: int, platform: str) -> dict[str, str]:
    env = dict(os.environ)
    if platform == "cpu":
        flags = env.get("XLA_FLAGS", "")
        env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={d}".strip()
        env["JAX_PLATFORMS"] = "cpu"
    else:
        env["CUDA_VISIBLE_DEVICES"] = ",".join(str(i) for i in range(d))
    return env


def efficiency(results: list[dict[str, Any]], part: str) -> list[dict[str, Any]]:
    base = next((r[part]["steps_per_s"] for r in results if r["devices"] == 1 and part in r), None)
    rows = []
    for r in results:
        if part not in r:
            continue
        sps = r[part]["steps_per_s"]
        eff = sps / (r["devices"] * base) if base else None
        rows.append({"devices": r["devices"], "steps_per_s": sps, "efficiency": eff})
    return rows


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--devices", default="1,2,4,8", help="device counts (those above the machine's "
                   "are skipped)")  # fmt: skip
    p.add_argument("--parts", default="population,relay", help="population, relay")
    p.add_argument("--env", default="humanoid")
    p.add_argument("--preset", default="default")
    p.add_argument("--seeds-per-device", type=int, default=4)
    p.add_argument("--num-envs", type=int, default=128, help="envs per SAC agent")
    p.add_argument("--chunk-iters", type=int, default=50, help="vectorised steps per chunk")
    p.add_argument("--agents", type=int, default=8, help="P relay test agents")
    p.add_argument("--states-per-device", type=int, default=512)
    p.add_argument("--length", type=int, default=500, help="relay L")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="CPU smoke test: Hopper, tiny sizes")
    p.add_argument("--platform", default=None, help="cpu or gpu (default: what jax finds)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    args.parts = [x.strip() for x in args.parts.split(",") if x.strip()]
    bad = sorted(set(args.parts) - {"population", "relay"})
    if bad:
        p.error(f"unknown parts {bad}; choose from population, relay")
    if args.quick:
        args.env, args.preset, args.devices = "hopper", "tiny", "1,2,4"
        args.seeds_per_device, args.num_envs, args.chunk_iters = 1, 8, 4
        args.agents, args.states_per_device, args.length, args.repeats = 2, 4, 10, 1
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    if args.child:
        print("RESULT " + json.dumps(child(args)), flush=True)
        return 0
    platform = args.platform
    available = None
    if platform is None or platform != "cpu":
        try:
            out = subprocess.run(
                ["nvidia-smi", "--list-gpus"], capture_output=True, text=True, timeout=20
            )
            gpus = [ln for ln in out.stdout.splitlines() if ln.strip()]
        except (OSError, subprocess.SubprocessError):
            gpus = []
        platform = platform or ("gpu" if gpus else "cpu")
        available = len(gpus) if platform == "gpu" else None
    counts = [int(x) for x in args.devices.split(",") if x.strip()]
    if available is not None:
        skipped = [c for c in counts if c > available]
        counts = [c for c in counts if c <= available]
        if skipped:
            print(f"# skipping device counts {skipped}: this machine has {available} GPUs")
    print(f"# bench_scaling on {platform}: device counts {counts}, parts {args.parts}", flush=True)
    results = []
    passthrough = [a for a in (argv if argv is not None else sys.argv[1:]) if a != "--quick"]
    for d in counts:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", *passthrough]
        if args.quick:
            cmd.append("--quick")
        proc = subprocess.run(cmd, env=device_env(d, platform), capture_output=True, text=True)
        sys.stdout.write(proc.stdout)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode or not lines:
            sys.stderr.write(proc.stderr[-4000:])
            print(f"# {d} devices: the child failed (exit {proc.returncode})", flush=True)
            continue
        results.append(json.loads(lines[-1][len("RESULT ") :]))
    summary = {part: efficiency(results, part) for part in args.parts}
    for part, rows in summary.items():
        for r in rows:
            eff = "" if r["efficiency"] is None else f"  efficiency {r['efficiency']:.2f}"
            print(f"{part:10s} {r['devices']} devices: {r['steps_per_s']:,.0f} steps/s{eff}")
    payload = {"settings": {k: v for k, v in vars(args).items() if k != "child"},
               "platform": platform, "runs": results, "scaling": summary}  # fmt: skip
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(payload, indent=1, default=float))
        print(f"wrote {args.out}")
    return 0 if len(results) == len(counts) else 1


if __name__ == "__main__":
    sys.exit(main())
