"""Raw vectorised env throughput: our env layer (auto-resets from d0 and from a snapshot pool)
against plain brax stepping, and restore throughput.

    python benchmarks/bench_envs.py --out results/envs.json            # GPU: all envs, 1k/4k/8k
    python benchmarks/bench_envs.py --quick                            # CPU smoke test

Variants, each a `--steps`-long lax.scan of uniform random actions over N envs:
  brax       jax.vmap(brax_env.step): the physics alone, no resets, no checks
  ours_d0    relayjax.resets.step: non-finite guard, per-env limits, auto-reset from the d0 bank
  ours_pool  the same with a ResetPlan that restarts 90% of ended envs from a 4096-row pool
Random actions make envs fall within tens of steps, so resets happen far more often than in
training: this is the worst case for the reset machinery.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import compile_all, device_info, print_table, time_fn, write_json  # noqa: E402

from relayjax import resets  # noqa: E402
from relayjax.envs import PAPER_ENVS, make_env  # noqa: E402


def scan_brax(env, n: int, steps: int):
    def run(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (n, env.action_size), minval=-1, maxval=1)
            return jax.vmap(env.brax_env.step)(s, a), None

        s, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return s

    return jax.jit(run, donate_argnums=0)


def scan_ours(env, n: int, steps: int, pool_rows: int | None):
    def run(state, pool, key):
        def body(s, k):
            ka, kr, kp, ku = jax.random.split(k, 4)
            a = jax.random.uniform(ka, (n, env.action_size), minval=-1, maxval=1)
            plan = None
            if pool_rows:
                rows = jax.random.randint(kp, (n,), 0, pool_rows)
                plan = resets.ResetPlan(
                    use_pool=jax.random.bernoulli(ku, 0.9, (n,)),
                    snapshot=pool.take(rows),
                    limit=jnp.full((n,), 100, jnp.int32),
                )
            s, tr = resets.step(env, s, a, kr, plan)
            return s, jnp.sum(tr.done)

        s, dones = jax.lax.scan(body, state, jax.random.split(key, steps))
        return s, jnp.sum(dones)

    return jax.jit(run, donate_argnums=0)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--envs", nargs="+", default=list(PAPER_ENVS))
    p.add_argument("--sizes", nargs="+", type=int, default=[1024, 4096, 8192])
    p.add_argument("--steps", type=int, default=100, help="scan length per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--variants", nargs="+", default=["brax", "ours_d0", "ours_pool"])
    p.add_argument("--no-restore", dest="restore", action="store_false", help="skip restore timing")
    p.add_argument("--out", default=None, help="write JSON results here")
    p.add_argument("--quick", action="store_true", help="tiny CPU smoke test")
    args = p.parse_args(argv)
    if args.quick:
        args.envs, args.sizes, args.steps, args.repeats = ["hopper"], [8], 10, 1

    info = device_info()
    print(info, flush=True)
    key = jax.random.PRNGKey(0)
    pool_size = 4096 if not args.quick else 16
    rows = []
    # One (env, size) at a time, compiled in parallel within it and printed as soon as it is
    # measured, so that a run cut short by its time limit still leaves its finished rows.
    for name in args.envs:
        env = make_env(name)
        # jitted: an eager vmap of the MJX reset dispatches (and compiles) op by op on a GPU
        pool = jax.jit(lambda k, env=env: resets.d0_bank(env, k, pool_size))(key)
        for n in args.sizes:
            st = jax.jit(lambda k, env=env, n=n: resets.init(env, k, n))(key)
            progs = {
                "brax": (scan_brax(env, n, args.steps), (st.core, key)),
                "ours_d0": (scan_ours(env, n, args.steps, None), (st, pool, key)),
                "ours_pool": (scan_ours(env, n, args.steps, pool_size), (st, pool, key)),
            }
            progs = {k: v for k, v in progs.items() if k in args.variants}
            compiled = compile_all(progs, workers=1)
            row = {"env": name, "envs": n}
            for var, (fn, csec) in compiled.items():
                holder = {"s": jax.tree.map(jnp.copy, st.core if var == "brax" else st)}

                def call(fn=fn, holder=holder, var=var, pool=pool):
                    if var == "brax":
                        holder["s"] = fn(holder["s"], key)
                        return holder["s"].obs
                    holder["s"], d = fn(holder["s"], pool, key)
                    return d

                t = time_fn(call, repeats=args.repeats)
                row[f"{var}_sps"] = n * args.steps / t["median_s"]
                row[f"{var}_compile_s"] = csec
            for var in ("ours_d0", "ours_pool"):
                if f"{var}_sps" in row and "brax_sps" in row:
                    row[f"overhead_{var[5:]}"] = 1 - row[f"{var}_sps"] / row["brax_sps"]
            rows.append(row)
            print_table([row], list(row))
            write_json(args.out, {"info": info, "args": vars(args), "rows": rows})
        if args.restore:
            n_snaps = max(args.sizes)
            snaps = jax.jit(lambda k, env=env, n=n_snaps: resets.d0_bank(env, k, n))(key)
            fn = jax.jit(jax.vmap(env.restore))
            t = time_fn(lambda fn=fn, snaps=snaps: fn(snaps).obs, repeats=args.repeats)
            rows.append({"env": name, "restore_per_s": len(snaps) / t["median_s"]})
            print_table([rows[-1]], list(rows[-1]))

    cols = ["env", "envs", "brax_sps", "ours_d0_sps", "ours_pool_sps", "overhead_d0"]
    cols += ["overhead_pool", "restore_per_s"]
    print_table(rows, cols)
    write_json(args.out, {"info": info, "args": vars(args), "rows": rows})


if __name__ == "__main__":
    main()
