"""Relay evaluation throughput on one card, against raw vectorised MJX stepping on the same card.

    python benchmarks/bench_relay.py --out bench_relay.json            # GPU: Humanoid, ~3-5 min
    python benchmarks/bench_relay.py --paper --out bench_relay.json    # + the 40 x 40 matrix
    python benchmarks/bench_relay.py --quick                           # CPU smoke test (Hopper)

1. raw: `vmap(brax_env.step)` under a 500-step `lax.scan` with uniform random actions, from d0,
   at 1024 / 4096 / 8192 envs.
2. relay: `relay.relay_evaluate` of P random-init (256, 256) policies on B / P restored states
   for L = 500 steps, at the same B envs; env-steps/s = P * (B / P) * 500 / wall (restore, the
   policy networks, the host transfer and all bookkeeping included; compile excluded: timed on
   a second call). Goal: >= 0.8x raw at the same B.
3. matrix: `relay_matrix.relay_matrix` on 10 random-init Humanoid agents, 500 states per
   stranger, every agent tested on every stranger's states (10 x 10 x 500 x 500 = 25M env
   steps), wall time from an empty output dir, compile included; then a warm rerun into a fresh
   dir (same process: compiled programs reused) to separate compile from run. Random agents fall
   at once, so no state of theirs is controllable by the paper's rule: the benchmark uses
   `require_survival=False` (states at t <= T - L regardless) and keeps all states and all
   strangers. The physics cost per step does not depend on that. Goal: < 60 s. The relay
   program compiles during the generation (`relay_matrix(overlap_compile=True)`, its default);
   `--no-overlap` measures the serial order, in a fresh process for a cold figure.
4. --paper: the same at 40 x 40 agents (400M env steps). Goal: < 15 min.

`--generate-option KEY=VALUE` (repeatable) compiles the generation program with these XLA
options on top of `relay.generate.GENERATE_COMPILER_OPTIONS`, to try cheaper compiles of that
program (its compile, not its few seconds of stepping, is on a cold matrix's critical path)
without touching the relay program's, e.g. `xla_backend_optimization_level=0`.

Throughput figures are only comparable on the same card: the script prints the device.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import checkpoint, networks, relay, relay_matrix
from relayjax.checkpoint import Policy
from relayjax.envs import make_env, snapshot
from relayjax.relay import generate

ALGOS = ("sac", "td3", "ppo", "sappo")


def random_policies(env, n: int, hidden: tuple[int, ...], key: jax.Array) -> list[Policy]:
    """n random-init tanh-Gaussian policies (flax default init), algorithms cycling ALGOS."""
    obs_size = relay.env_obs_size(env)
    net = networks.policy_network("tanh_gaussian", env.action_size, hidden, "relu")
    out = []
    for i, k in enumerate(jax.random.split(key, n)):
        params = net.init(k, jnp.zeros((obs_size,)))
        algo = ALGOS[i % len(ALGOS)]
        meta = {
            "env": env.name,
            "algo": algo,
            "seed": i,
            "name": f"{algo}_s{i}",
            "kind": "tanh_gaussian",
            "hidden": list(hidden),
            "activation": "relu",
            "obs_size": obs_size,
            "action_size": env.action_size,
            "normalize": False,
        }
        out.append(Policy(meta, params))
    return out


def bench_raw(env, batch: int, steps: int, key: jax.Array) -> dict:
    """Plain brax stepping with random actions: the baseline."""
    brax_env = env.brax_env
    a = env.action_size

    @jax.jit
    def run(state, key):
        def body(s, k):
            act = jax.random.uniform(k, (batch, a), minval=-1.0, maxval=1.0)
            s = jax.vmap(brax_env.step)(s, act)
            return s, s.reward

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    state = jax.jit(jax.vmap(brax_env.reset))(jax.random.split(key, batch))
    t = time.perf_counter()
    jax.block_until_ready(run(state, key))
    first = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(run(state, jax.random.fold_in(key, 1)))
    wall = time.perf_counter() - t
    return {
        "batch": batch,
        "first_call_s": first,
        "wall_s": wall,
        "steps_per_s": batch * steps / wall,
    }


def bench_relay(env, policies: list[Policy], batch: int, steps: int, key: jax.Array) -> dict:
    stack = checkpoint.stack_policies(policies)
    p = len(policies)
    n = max(1, batch // p)
    reset = jax.jit(jax.vmap(lambda k: snapshot(env.reset(k), 0)))
    states = jax.tree.map(np.asarray, reset(jax.random.split(key, n)))
    cps = tuple(c for c in (50, 100, 200, 500) if c <= steps) or (steps,)
    kw = dict(env=env, checkpoints=cps, chunk=n)
    t = time.perf_counter()
    relay.relay_evaluate(stack, states, steps, **kw)
    first = time.perf_counter() - t
    t = time.perf_counter()
    res = relay.relay_evaluate(stack, states, steps, **kw)
    wall = time.perf_counter() - t
    return {
        "batch": p * n,
        "agents": p,
        "states": n,
        "first_call_s": first,
        "wall_s": wall,
        "steps_per_s": p * n * steps / wall,
        "failure_rate": float(res.terminated.mean()),
    }


def parse_option(text: str) -> tuple[str, bool | int | str]:
    """'KEY=VALUE' -> (KEY, VALUE as bool for true/false, int where it parses, else str)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    if value.lower() in ("true", "false"):
        return key, value.lower() == "true"
    try:
        return key, int(value)
    except ValueError:
        return key, value


def use_generate_options(options: dict) -> dict:
    """Recompile `relay.generate.generate_kernel` with `options` over its own compiler options, for
    this process (`relay.sample_states` looks the kernel up at call time). Returns the options
    the generation program now compiles with."""
    merged = {**generate.GENERATE_COMPILER_OPTIONS, **options}
    generate.generate_kernel = jax.jit(
        generate.generate_kernel.__wrapped__,
        static_argnames=generate.GENERATE_STATICS,
        compiler_options=merged,
    )
    return merged


def bench_matrix(
    env,
    n_agents: int,
    hidden,
    protocol: relay.Protocol,
    max_batch: int,
    warm: bool,
    key,
    overlap: bool = True,
) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench_relay_"))
    try:
        files = []
        for p in random_policies(env, n_agents, hidden, key):
            files.append(checkpoint.save_policy(tmp / "agents" / p.name, p))
        kw = dict(
            protocol=protocol,
            keep_bad_strangers=True,
            max_batch=max_batch,
            progress=True,
            write=False,
            log=lambda m: None,
            overlap_compile=overlap,
        )
        t = time.perf_counter()
        res = relay_matrix.relay_matrix(files, tmp / "out_cold", **kw)
        cold = time.perf_counter() - t
        out = {
            "agents": n_agents,
            "states_per_stranger": protocol.episodes_kept * protocol.states_per_episode,
            "eval_env_steps": int(res.timings["env_steps"]),
            "cold_wall_s": cold,
            "cold_states_s": res.timings["states_s"],
            # of which: the strangers' episodes, and their reference replay (which compiles
            # the relay program the evaluation then reuses)
            "cold_generate_s": res.timings.get("generate_s", 0.0),
            "cold_replay_s": res.timings.get("replay_s", 0.0),
            # waiting, after the generation, for the relay program compiled alongside it
            "cold_compile_wait_s": res.timings.get("compile_wait_s", 0.0),
            # the generation's timeline, seconds from its start: its program lowered (Python,
            # on the caller's thread), compiled (XLA, on a thread), first called (after the d0
            # starts too); and the relay program compiled (on a thread, from the lowering on)
            **{
                f"cold_{k}": res.timings[k]
                for k in (
                    "generate_lowered_s",
                    "generate_compiled_s",
                    "generate_started_s",
                    "relay_compiled_s",
                )
                if k in res.timings
            },
            "overlap_compile": overlap,
            "cold_eval_s": res.timings["eval_s"],
            "cold_eval_steps_per_s": res.timings["env_steps"] / res.timings["eval_s"],
        }
        if warm:
            t = time.perf_counter()
            res = relay_matrix.relay_matrix(files, tmp / "out_warm", **kw)
            out.update(
                warm_wall_s=time.perf_counter() - t,
                warm_states_s=res.timings["states_s"],
                warm_eval_s=res.timings["eval_s"],
                warm_eval_steps_per_s=res.timings["env_steps"] / res.timings["eval_s"],
            )
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="humanoid")
    ap.add_argument(
        "--batches", type=int, nargs="*", default=None, help="default 1024 4096 8192; none: skip"
    )
    ap.add_argument("--agents", type=int, default=8, help="P test agents in the throughput runs")
    ap.add_argument("--steps", type=int, default=500, help="L (and the raw scan length)")
    ap.add_argument("--matrix", type=int, default=10, help="agents in the matrix run (0: skip)")
    ap.add_argument("--paper", action="store_true", help="also the 40 x 40 matrix")
    ap.add_argument("--no-warm", action="store_true", help="skip the warm matrix reruns")
    ap.add_argument("--max-batch", type=int, default=8192)
    ap.add_argument(
        "--no-overlap",
        action="store_true",
        help="matrix runs compile the relay program on first use, not during the generation",
    )
    ap.add_argument(
        "--generate-option",
        type=parse_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an XLA compiler option for the generation program only (repeatable)",
    )
    ap.add_argument("--quick", action="store_true", help="CPU smoke test: tiny sizes, Hopper")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    return ap


def sizes_of(args: argparse.Namespace) -> tuple[tuple[int, ...], relay.Protocol]:
    """The policies' hidden sizes and the matrix protocol; --quick shrinks `args` in place."""
    if args.quick:
        args.env = "hopper" if args.env == "humanoid" else args.env
        args.agents, args.steps, args.max_batch = 4, 20, 64
        args.batches = [16, 32] if args.batches is None else args.batches
        args.matrix = min(args.matrix, 3)
        hidden = (32, 32)
        protocol = relay.Protocol(
            episodes=4, horizon=60, states_per_episode=2, length=20, lengths=(10, 20)
        )
    else:
        args.batches = [1024, 4096, 8192] if args.batches is None else args.batches
        hidden = (256, 256)
        protocol = relay.Protocol()
    # random agents cannot generate controllable states; the throughput does not care
    protocol = relay.Protocol(**{**protocol.to_dict(), "require_survival": False})
    return hidden, relay.Protocol(**{**protocol.to_dict(), "keep_all_states": True})


def throughput(env, pols, batches, steps: int, key) -> list[dict]:
    """Raw stepping against relay evaluation at each batch, printed as they come."""
    rows = []
    for b in batches:
        raw = bench_raw(env, b, steps, key)
        rel = bench_relay(env, pols, b, steps, key)
        rows.append({"raw": raw, "relay": rel, "ratio": rel["steps_per_s"] / raw["steps_per_s"]})
        print(
            f"B={b:6d}  raw {raw['steps_per_s'] / 1e6:7.3f} M steps/s   relay "
            f"({rel['agents']} agents x {rel['states']} states) "
            f"{rel['steps_per_s'] / 1e6:7.3f} M steps/s   ratio {rows[-1]['ratio']:.2f}   "
            f"(compile+run: raw {raw['first_call_s']:.1f} s, relay {rel['first_call_s']:.1f} s)",
            flush=True,
        )
    return rows


def print_matrix(n: int, m: dict) -> None:
    warm = (
        f"; warm rerun {m['warm_wall_s']:.1f} s ({m['warm_eval_steps_per_s'] / 1e6:.3f} M/s)"
        if "warm_wall_s" in m
        else ""
    )
    print(
        f"matrix {n}x{n}, {m['states_per_stranger']} states/stranger, "
        f"{m['eval_env_steps'] / 1e6:.1f}M eval env steps: cold wall {m['cold_wall_s']:.1f} s "
        f"(states {m['cold_states_s']:.1f} s: generate {m['cold_generate_s']:.1f} s, "
        f"compile wait {m['cold_compile_wait_s']:.1f} s, "
        f"replay {m['cold_replay_s']:.1f} s; eval {m['cold_eval_s']:.1f} s, "
        f"{m['cold_eval_steps_per_s'] / 1e6:.3f} M steps/s){warm}",
        flush=True,
    )
    if "cold_generate_compiled_s" in m:
        print(
            f"  generation timeline: lowered {m['cold_generate_lowered_s']:.1f} s, "
            f"compiled {m['cold_generate_compiled_s']:.1f} s, "
            f"started {m['cold_generate_started_s']:.1f} s; relay program compiled "
            f"{m.get('cold_relay_compiled_s', float('nan')):.1f} s",
            flush=True,
        )


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    hidden, protocol = sizes_of(args)
    env = make_env(args.env)
    dev = jax.devices()[0]
    info = {
        "env": args.env,
        "device": f"{dev.platform}:{dev.device_kind}",
        "jax": jax.__version__,
        "date": time.strftime("%Y-%m-%d"),
        "quick": args.quick,
        "max_batch": args.max_batch,
        "physics": env.physics,
    }
    if args.generate_option:
        info["generate_compiler_options"] = use_generate_options(dict(args.generate_option))
    print(f"# bench_relay: {args.env} on {info['device']} (jax {jax.__version__})", flush=True)
    if args.generate_option:
        print(f"# generation compiled with {info['generate_compiler_options']}", flush=True)
    key = jax.random.PRNGKey(0)
    pols = random_policies(env, args.agents, hidden, key)
    info["throughput"] = throughput(env, pols, args.batches, args.steps, key)
    matrices = []
    for n in ([args.matrix] if args.matrix else []) + ([40] if args.paper else []):
        m = bench_matrix(
            env,
            n,
            hidden,
            protocol,
            args.max_batch,
            not args.no_warm,
            jax.random.PRNGKey(n),
            overlap=not args.no_overlap,
        )
        matrices.append(m)
        print_matrix(n, m)
    info["matrices"] = matrices
    if args.out:
        Path(args.out).write_text(json.dumps(info, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
