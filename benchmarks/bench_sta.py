"""What STA costs: SAC against SAC + STA at the same settings, in env steps per second.

    python benchmarks/bench_sta.py --out results/sta.json               # GPU: Humanoid, default
    python benchmarks/bench_sta.py --seeds 8 --out results/sta_s8.json  # a population of 8
    python benchmarks/bench_sta.py --quick                              # CPU smoke test (Hopper)

Two measurements, each for the plain agent (d0 resets) and the agent with `--sta`:
  train    the agent's jitted `train_chunk` (collect + replay + updates), vmapped over --seeds as
           train.py runs it: the number that matters (goal: STA costs at most 5%).
  collect  the shared collector alone (`rollout.collect`, the agent's own policy and value
           function, no updates): the raw cost of STA's plan / observe on top of env stepping,
           which the updates hide in the first measurement.
Both variants are warmed up until the replay has started updates and the STA pool is ready (at
least --sta-min-pool candidates), so the timed chunks run every branch STA has. Extra flags of
`relayjax.sources` (e.g. --sta-capacity, --sta-candidates) apply to the STA variant.

The agent comes from `relayjax.agents.get_agent(--algo)` through the Agent protocol only.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import compile_all, device_info, print_table, time_fn, write_json  # noqa: E402

from relayjax import checkpoint, rollout, sources  # noqa: E402
from relayjax.agents import get_agent  # noqa: E402
from relayjax.agents.base import replace_config  # noqa: E402
from relayjax.envs import make_env  # noqa: E402


def parse() -> tuple[argparse.Namespace, list[str]]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="humanoid")
    p.add_argument("--algo", default="sac")
    p.add_argument("--preset", default="default")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--num-envs", type=int, default=None, help="override the preset's num_envs")
    p.add_argument("--updates-per-step", type=int, default=None)
    p.add_argument("--chunk-iters", type=int, default=None)
    p.add_argument("--collect-steps", type=int, default=200, help="steps per timed collect")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--max-warmup", type=int, default=40, help="most warm-up chunks per variant")
    p.add_argument("--quick", action="store_true", help="CPU smoke test: hopper, tiny preset")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args, extra = p.parse_known_args()
    if args.quick:
        args.env, args.preset, args.repeats, args.collect_steps = "hopper", "tiny", 1, 20
        extra = ["--sta-min-pool", "10", "--sta-epoch-env-steps", "40", "--sta-lambda", "5"]
        extra += ["--pool-steps", "10", "--sta-history", "64", "--sta-capacity", "512", *extra]
    return args, extra


def make_variants(args, extra):
    env = make_env(args.env)
    agent = get_agent(args.algo)
    cfg = agent.default_config(args.env, args.preset)
    over = {
        k: v
        for k, v in (
            ("num_envs", args.num_envs),
            ("updates_per_step", args.updates_per_step),
            ("chunk_iters", args.chunk_iters),
        )
        if v is not None
    }
    cfg = replace_config(cfg, over)
    parser = argparse.ArgumentParser()
    sources.add_source_args(parser)
    sta_args = parser.parse_args(["--sta", *extra])
    return (
        env,
        agent,
        cfg,
        {
            "d0": sources.build_source(env, sources.SourceSpec()),
            "sta": sources.build_source(env, sources.SourceSpec.from_args(sta_args)),
        },
    )


def warm_up(name, chunk, state, source, max_chunks, iters):
    """Run chunks until updates run in every iteration and the STA pool is ready."""
    need_pool = getattr(source, "min_pool", 0)
    for i in range(max_chunks):
        state, m = chunk(state)
        m = jax.device_get(m)
        updating = float(np.min(m.get("update_iters", [math.inf]))) >= iters
        eligible = float(np.min(m.get("source_sta_eligible", [math.inf])))
        if updating and eligible >= need_pool:
            print(f"  {name}: warm after {i + 1} chunks", file=sys.stderr)
            return state, True
    print(f"  {name}: not warm after {max_chunks} chunks (timing anyway)", file=sys.stderr)
    return state, False


def collect_rows(agent, cfg, env, variants, states, warm, args) -> list[dict]:
    """Collection alone per variant (the agent's deterministic policy and its value function,
    no updates): median seconds of `args.collect_steps` vectorised steps, as rows."""
    n = args.seeds
    rows = []

    def collect_fn(name):
        src = variants[name]

        def one(state, key):
            value = agent.value_fn(cfg, state)
            parts = agent.export(cfg, env, state)
            act = checkpoint.act_fn(parts.meta)

            def policy(obs, k):
                return act(parts.params, parts.normalizer, obs)

            rs, trans = rollout.collect(
                env, src, policy, value, state.rollout, key, args.collect_steps
            )
            return rs, jnp.sum(trans.done)

        return jax.jit(jax.vmap(one))

    for name in variants:
        fn = collect_fn(name)
        ck = jax.random.split(jax.random.PRNGKey(1), n)
        t = time.perf_counter()
        fn = fn.lower(states[name], ck).compile()
        c_s = time.perf_counter() - t
        tm = time_fn(lambda fn=fn, st=states[name], ck=ck: fn(st, ck), repeats=args.repeats)
        rows.append(
            {
                "what": "collect",
                "variant": name,
                "chunk_s": tm["median_s"],
                "steps_per_s": n * cfg.num_envs * args.collect_steps / tm["median_s"],
                "compile_s": c_s,
                "warm": warm[name],
            }
        )

    return rows


def main() -> None:
    args, extra = parse()
    env, agent, cfg, variants = make_variants(args, extra)
    n = args.seeds
    keys = jnp.stack([jax.random.PRNGKey(s) for s in range(n)])
    steps_per_chunk = n * cfg.num_envs * cfg.chunk_iters
    print(f"{args.algo} on {args.env}: {n} seed(s) x {cfg.num_envs} envs, "
          f"{cfg.updates_per_step} updates/step, batch {cfg.batch_size}, "
          f"{cfg.chunk_iters} steps/chunk", file=sys.stderr)  # fmt: skip
    print(variants["sta"].describe(cfg.num_envs), file=sys.stderr)

    init, chunk, states = {}, {}, {}
    for name, src in variants.items():
        init[name] = jax.jit(jax.vmap(partial(agent.init, cfg, env, src)))
        chunk[name] = jax.jit(jax.vmap(partial(agent.train_chunk, cfg, env, src)), donate_argnums=0)
        states[name] = init[name](keys)
    t = time.perf_counter()
    compiled = compile_all({k: (chunk[k], (states[k],)) for k in variants})
    print(f"compiled train chunks in {time.perf_counter() - t:.0f} s", file=sys.stderr)

    rows, results = [], {"device": device_info(), "config": vars(args), "extra": extra}
    warm = {}
    for name in variants:
        fn = compiled[name][0]
        states[name], warm[name] = warm_up(
            name, fn, states[name], variants[name], args.max_warmup, cfg.chunk_iters
        )
    # timing: train chunks, the variants interleaved so that clock drift hits both alike (the
    # state is donated, so it is threaded through)
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name in variants:
            t = time.perf_counter()
            states[name], m = compiled[name][0](states[name])
            jax.block_until_ready(m)
            times[name].append(time.perf_counter() - t)
    for name in variants:
        med = statistics.median(times[name])
        rows.append(
            {
                "what": "train",
                "variant": name,
                "chunk_s": med,
                "steps_per_s": steps_per_chunk / med,
                "compile_s": compiled[name][1],
                "warm": warm[name],
            }
        )

    rows += collect_rows(agent, cfg, env, variants, states, warm, args)

    for what in ("train", "collect"):
        base = next(r for r in rows if r["what"] == what and r["variant"] == "d0")
        for r in rows:
            if r["what"] == what:
                r["cost_pct"] = 100.0 * (1.0 - r["steps_per_s"] / base["steps_per_s"])
    results["rows"] = rows
    results["sta"] = variants["sta"].describe(cfg.num_envs)
    results["agent_config"] = {k: str(v) for k, v in dataclasses.asdict(cfg).items()}
    print_table(
        rows, ["what", "variant", "steps_per_s", "cost_pct", "chunk_s", "compile_s", "warm"]
    )
    write_json(args.out, results)


if __name__ == "__main__":
    main()
