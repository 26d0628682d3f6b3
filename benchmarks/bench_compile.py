"""Compile time of the MJX programs of relay evaluation, split into trace, lowering and XLA
compile: the d0 program (the strangers' episode starts: brax resets, a forward pass each), the
generation program (strangers' episodes from those starts, with their candidate snapshots) and
the relay program (restored states, L steps per test agent). The first two compile side by side
in `relay.sample_states`. Compile, not stepping, is what keeps a cold 10 x 10 relay matrix above
a minute (docs/results.md).

    python benchmarks/bench_compile.py --env humanoid --out results/compile.json
    python benchmarks/bench_compile.py --quick                      # CPU smoke test (Hopper)

Each program is compiled once, ahead of time, from abstract inputs (no stepping). Trace and
lowering are Python (they hold the GIL); the XLA compile is native and, on a GPU, also covers
autotuning. Figures depend on the card, the jax version and the shapes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_relay import random_policies  # noqa: E402
from common import device_info, print_table, write_json  # noqa: E402

from relayjax import checkpoint, relay  # noqa: E402
from relayjax.envs import make_env  # noqa: E402
from relayjax.relay import generate, kernels  # noqa: E402


def stages(jitted, *args, **static) -> dict[str, float]:
    """Seconds to trace, lower and compile `jitted` at these (abstract) arguments."""
    t0 = time.perf_counter()
    traced = jitted.trace(*args, **static)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    lowered.compile()
    t3 = time.perf_counter()
    return {"trace_s": t1 - t0, "lower_s": t2 - t1, "compile_s": t3 - t2, "total_s": t3 - t0}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="humanoid")
    p.add_argument("--agents", type=int, default=10, help="P: strangers / test agents stacked")
    p.add_argument("--states", type=int, default=819, help="relay states per agent per call")
    p.add_argument("--episodes", type=int, default=200, help="M: episodes per stranger")
    p.add_argument("--out", default=None, help="write JSON results here")
    p.add_argument("--quick", action="store_true", help="tiny CPU smoke test")
    args = p.parse_args(argv)
    if args.quick:
        args.env, args.agents, args.states, args.episodes = "hopper", 2, 8, 4

    info = device_info()
    print(info, flush=True)
    env = make_env(args.env)
    proto = relay.Protocol()
    stack = checkpoint.stack_policies(
        random_policies(env, args.agents, (256, 256), jax.random.PRNGKey(0))
    )
    arch = checkpoint.arch_of(stack.meta)
    snaps = kernels.abstract(env.snapshot_spec(), (args.agents, args.states))
    keys = jax.ShapeDtypeStruct((args.agents, 2), jnp.uint32)
    episodes = (args.agents, args.episodes)
    starts = kernels.abstract(env.snapshot_spec(), episodes)
    time_keys = kernels.abstract(keys, episodes, 1)  # one key per episode, as d0_kernel's
    rows = [
        {
            "program": "d0",
            "shape": f"{args.agents} x {args.episodes} resets",
            **stages(generate.d0_kernel, keys, env=env, episodes=args.episodes),
        },
        {
            "program": "generate",
            "shape": f"{args.agents} x {args.episodes} episodes x {proto.horizon} steps",
            **stages(
                generate.generate_kernel,
                stack.params,
                stack.normalizer,
                starts,
                time_keys,
                env=env,
                arch=arch,
                horizon=proto.horizon,
                candidates=proto.candidates,
                length=proto.length,
            ),
        },
        {
            "program": "relay",
            "shape": f"{args.agents} x {args.states} states x {proto.length} steps",
            **stages(
                kernels.relay_kernel,
                stack.params,
                stack.normalizer,
                snaps,
                **kernels.relay_statics(env, stack.meta, proto.length, proto.checkpoints, None),
            ),
        },
    ]
    print_table(rows, ["program", "shape", "trace_s", "lower_s", "compile_s", "total_s"])
    write_json(args.out, {"info": info, "env": args.env, "args": vars(args), "rows": rows})


if __name__ == "__main__":
    main()
