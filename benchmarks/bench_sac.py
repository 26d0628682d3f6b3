"""Our SAC against brax's own `brax.training.agents.sac.train`, at matched settings, on a GPU.

    python benchmarks/bench_sac.py --out results/sac.json                       # everything
    python benchmarks/bench_sac.py --envs hopper --parts brax,ours --out results/sac.json
    python benchmarks/bench_sac.py --envs hopper --parts pop,profile --out results/sac.json
    python benchmarks/bench_sac.py --quick --out /tmp/sac_quick.json            # CPU smoke test
    python benchmarks/bench_sac.py --envs hopper,humanoid --parts kernels --out results/k.json

Each call adds its results to the JSON file at --out (so the parts can run as separate commands
under a per-command time limit) and prints a compact table. Parts that ran in separate calls
(each with its own --out) are put together with `--merge A.json B.json --parts '' --out C.json`.

Parts (per env):
  brax     brax's SAC on the MJX env: 128 envs, batch 512, 64 gradient updates per vectorised step
           (the brax notebook's Hopper setting), (256, 256) ReLU policy and twin Q, normalised
           observations, deterministic evaluation. Needs a shim for jax.device_put_replicated
           (gone in jax >= 0.10), defined here only.
  ours     relayjax SAC through relayjax.train's jitted population programs, same settings (lr,
           discount, reward scale, tau = 1 - polyak, replay 2^20, min replay 8192 filled by the
           policy itself, learned temperature with brax's target entropy -A/2).
  pop      our steps/s per seed with --pop-seeds seeds in one program vs one seed, and the
           population again with 1 update per vectorised step, which splits the population's
           extra time between the physics of more envs and the seeds' updates.
  profile  where our time goes: a chunk with 64 updates per vectorised step vs one with 1
           (env step + collection + 1 update), giving the cost of one gradient update.
  kernels  the plain against the fused update (relayjax.agents.fused), 1 and --pop-seeds seeds:
           HLO kernels launched per gradient update of one compiled update call
           (benchmarks/update_kernels.py states the counting rule) and ms per update over
           --kernel-calls chained calls, for the --kernel-variants of SAC (and TD3's plain and
           fused ones with --kernel-algos sac,td3). Needs no physics: seconds per variant.
  brax_profile  the same split for brax: a short `sac.train` run with 1 update per vectorised
           step (--profile-steps env steps); with the brax part's steps/s it gives brax's cost
           of one update, to set against ours.

brax and ours run --run-seeds times (seeds 0, 1, ...); their env steps/s are printed as
mean ± std over those runs.

Timing: steady-state env steps/s after compilation (block_until_ready around whole chunks /
epochs); compile time separately; "train wall" excludes evaluation for both. The return
comparison takes each run's last evaluation at or before the wall time both runs reached.
Differences that remain: brax's tanh-Gaussian uses softplus(std) + 0.001, ours a clipped log-std
(Spinning Up); brax updates the temperature before the critic, ours after the policy step.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from brax_sac import run_brax  # noqa: E402
from common import device_info, print_table, time_population  # noqa: E402
from update_kernels import profile_update  # noqa: E402

from relayjax import train as rtrain  # noqa: E402
from relayjax.agents import get_agent  # noqa: E402
from relayjax.agents.base import replace_config  # noqa: E402
from relayjax.envs import make_env  # noqa: E402

# The brax notebook's SAC Hopper setting; used for both implementations and both envs.
MATCHED = {
    "num_envs": 128,
    "batch_size": 512,
    "updates_per_step": 64,
    "learning_rate": 6e-4,
    "discounting": 0.997,
    "reward_scaling": 30.0,
    "tau": 0.005,
    "max_replay_size": 1 << 20,
    "min_replay_size": 8192,
    "hidden": (256, 256),
}
QUICK = {
    **MATCHED,
    "num_envs": 8,
    "batch_size": 32,
    "updates_per_step": 2,
    "max_replay_size": 4096,
    "min_replay_size": 64,
    "hidden": (32, 32),
}


# the update variants of the 'kernels' part: config fields over our_overrides' settings
PLAIN = {"ensemble_critic": False, "fused_optimizer": False, "fused_actor_pass": False}
FUSED = {"ensemble_critic": True, "fused_optimizer": True, "fused_actor_pass": True}
VARIANTS: dict[str, dict[str, Any]] = {
    "plain": PLAIN,
    "fused": FUSED,
    "ensemble": {**PLAIN, "ensemble_critic": True},
    "optimizer": {**PLAIN, "fused_optimizer": True},
    "actor_pass": {**PLAIN, "fused_actor_pass": True},
    "fused_unroll4": {**FUSED, "update_unroll": 4},
    "plain_highest": {**PLAIN, "matmul_precision": "highest"},
    "fused_highest": {**FUSED, "matmul_precision": "highest"},
    "fused_tf32": {**FUSED, "matmul_precision": "tensorfloat32"},
    "fused_bf16": {**FUSED, "matmul_precision": "bfloat16"},
}
TD3_VARIANTS = ("plain", "fused", "ensemble", "optimizer", "fused_unroll4")


# --------------------------------------------------------------------------------------------
# ours


def our_overrides(s: dict[str, Any], chunk_iters: int) -> dict[str, Any]:
    return {
        "num_envs": s["num_envs"],
        "batch_size": s["batch_size"],
        "updates_per_step": s["updates_per_step"],
        "actor_lr": s["learning_rate"],
        "critic_lr": s["learning_rate"],
        "gamma": s["discounting"],
        "reward_scale": s["reward_scaling"],
        "polyak": 1.0 - s["tau"],
        "buffer_size": s["max_replay_size"],
        "learning_starts": s["min_replay_size"],
        "random_steps": 0,  # brax fills its min replay with the policy's own actions
        "hidden": tuple(s["hidden"]),
        "normalize_obs": True,
        "learn_alpha": True,
        "alpha": 1.0,
        "alpha_lr": 3e-4,
        "target_entropy_per_dim": -0.5,
        "chunk_iters": chunk_iters,
        "update_unroll": int(s.get("unroll", 1)),
        **(FUSED if s.get("fused", True) else PLAIN),
    }


def _population(env_name, s, steps, seeds, chunk_iters, eval_episodes, seed=0):
    spec = rtrain.make_spec(
        env_name,
        "sac",
        seeds,
        steps,
        "default",
        our_overrides(s, chunk_iters),
        evals=1,
        eval_episodes=eval_episodes,
        seed=seed,
    )
    return rtrain.build_population(spec)


def run_ours(
    env_name: str,
    s: dict[str, Any],
    steps: int,
    evals: int,
    chunk_iters: int,
    eval_eps: int,
    seed: int = 0,
) -> dict:
    pop = _population(env_name, s, steps, 1, chunk_iters, eval_eps, seed)
    state = jax.block_until_ready(pop.init(pop.keys))
    per_chunk = s["num_envs"] * chunk_iters
    eval_every = steps / evals
    curve, chunk_times = [], []
    wall, done, k = 0.0, 0, 0
    while done < steps:
        t = time.perf_counter()
        state, metrics = pop.chunk(state)
        jax.block_until_ready(metrics)
        dt = time.perf_counter() - t
        chunk_times.append(dt)
        wall += dt
        done += per_chunk
        if done >= (len(curve) + 1) * eval_every or done >= steps:
            keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(pop.eval_keys, k)
            ev = jax.device_get(pop.evaluate(state, keys))
            k += 1
            curve.append({"step": done, "wall_s": wall, "return": float(ev["eval_return"][0])})
            print(f"  ours {env_name}: {curve[-1]}", flush=True)
    steady = chunk_times[1:] or chunk_times
    return {
        "impl": "ours",
        "steps_per_s": per_chunk / float(np.median(steady)),
        "compile_s": chunk_times[0] - float(np.median(steady)),
        "final_return": curve[-1]["return"],
        "train_wall_s": wall,
        "curve": curve,
    }


def steady_sps(env_name, s, seeds, chunk_iters, repeats) -> dict[str, float]:
    """Env steps/s per seed of `seeds` agents in one program, after compile and past
    learning_starts."""
    pop = _population(env_name, s, 10**9, seeds, chunk_iters, 1)
    t = time_population(pop, repeats)
    return {
        "seeds": seeds,
        "sps_per_seed": t["steps_per_s_per_seed"],
        "chunk_s": t["chunk_s"],
        "compile_s": t["compile_s"],
    }


def split_update_cost(
    full_s: float, lean_s: float, chunk_iters: int, updates: int
) -> dict[str, float]:
    """Per vectorised step: the time with `updates` updates and with 1, split into the cost of
    one update and the rest (env step, collection, replay insert, one update)."""
    it_full, it_lean = full_s / chunk_iters, lean_s / chunk_iters
    return {
        "iteration_s": it_full,
        "env_and_one_update_s": it_lean,
        "per_update_s": (it_full - it_lean) / max(updates - 1, 1),
        "update_share": 1.0 - it_lean / it_full,
    }


def run_kernels(
    env_name: str,
    s: dict[str, Any],
    algos: list[str],
    variants: list[str],
    seeds: list[int],
    calls: int,
    repeats: int,
) -> dict[str, Any]:
    """{algo: {variant: {seeds: profile_update(...)}}} at the matched settings."""
    env = make_env(env_name)
    out: dict[str, Any] = {}
    for algo in algos:
        agent = get_agent(algo)
        names = [v for v in variants if algo == "sac" or v in TD3_VARIANTS]
        fields = {f.name for f in dataclasses.fields(agent.config_cls)}
        matched = {k: x for k, x in our_overrides(s, 1).items() if k in fields}
        for v in names:
            cfg = replace_config(agent.default_config(env_name), {**matched, **VARIANTS[v]})
            cfg = agent.check(cfg)
            for n in seeds:
                r = profile_update(agent, cfg, env.obs_size, env.action_size, n, calls, repeats)
                out.setdefault(algo, {}).setdefault(v, {})[str(n)] = r
                print(
                    f"  {env_name} {algo} {v} seeds {n}: {r['kernels_per_update']:.1f} kernels, "
                    f"{r['update_ms']:.3f} ms per update (compile {r['compile_s']:.1f} s)",
                    flush=True,
                )
    return out


def kernel_rows(env_name: str, k: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    for algo, per_variant in k.items():
        for v, per_seeds in per_variant.items():
            base = per_variant.get("plain", {})
            for n, r in per_seeds.items():
                row = {"env": env_name, "algo": algo, "update": v, "seeds": int(n)}
                row.update(kernels=r["kernels_per_update"], launches=r["launches_per_update"])
                row.update({"ms/update": r["update_ms"], "compile s": r["compile_s"]})
                if n in base:
                    row["speedup vs plain"] = base[n]["update_ms"] / r["update_ms"]
                rows.append(row)
    return rows


def with_seeds(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The first run's record, with steps/s the mean over all runs (each run's kept)."""
    sps = [x["steps_per_s"] for x in runs]
    return {**runs[0], "steps_per_s": float(np.mean(sps)), "steps_per_s_runs": sps}


def mean_std(values: list[float]) -> str:
    sd = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    return f"{np.mean(values):,.0f} ± {sd:,.0f} ({len(values)})"


def return_at_wall(curve: list[dict[str, float]], wall: float) -> float | None:
    before = [r["return"] for r in curve if r["wall_s"] <= wall + 1e-9]
    return before[-1] if before else None


# --------------------------------------------------------------------------------------------


PARTS = ("brax", "ours", "pop", "profile", "brax_profile", "kernels")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", default="hopper,humanoid", help="comma-separated env names")
    p.add_argument("--parts", default="brax,ours,pop,profile", help=", ".join(PARTS))
    p.add_argument("--steps", type=float, default=1e6, help="env steps per training run")
    p.add_argument("--evals", type=int, default=10, help="evaluations per training run")
    p.add_argument("--eval-episodes", type=int, default=16)
    p.add_argument("--chunk-iters", type=int, default=100, help="vectorised steps per chunk")
    p.add_argument("--pop-seeds", type=int, default=8)
    p.add_argument("--repeats", type=int, default=5, help="timed chunks for pop / profile")
    p.add_argument(
        "--unroll",
        default="1",
        help="comma-separated unroll factors of our update loop to try in 'ours' (the first is "
        "the one compared with brax and used by pop / profile), e.g. 1,4",
    )
    p.add_argument(
        "--profile-steps", type=float, default=2e5, help="env steps of the brax_profile run"
    )
    p.add_argument("--out", default=None, help="JSON file to add results to")
    p.add_argument(
        "--merge", nargs="*", default=[], help="JSON files of earlier calls whose runs to add"
    )
    p.add_argument("--quick", action="store_true", help="tiny sizes, for a CPU smoke test")
    p.add_argument(
        "--ours-update",
        choices=("fused", "plain"),
        default="fused",
        help="our update in ours / pop",
    )
    p.add_argument("--run-seeds", type=int, default=1, help="brax / ours runs per env (seeds)")
    p.add_argument(
        "--kernel-variants",
        default="plain,fused,ensemble,optimizer,actor_pass,fused_tf32",
        help=f"update variants of the kernels part, from {', '.join(VARIANTS)}",
    )
    p.add_argument("--kernel-algos", default="sac", help="sac and/or td3, comma-separated")
    p.add_argument(
        "--kernel-calls", type=int, default=20, help="chained update calls per timed loop"
    )
    return p


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


@dataclasses.dataclass(frozen=True)
class Plan:
    """What one call runs, from its arguments (--quick shrinks every size)."""

    settings: dict[str, Any]  # MATCHED or QUICK, with the unroll and update choice
    envs: list[str]
    parts: list[str]
    unrolls: list[int]
    variants: list[str]
    kernel_algos: list[str]
    steps: int
    evals: int
    chunk_iters: int
    eval_episodes: int
    pop_seeds: int
    repeats: int


def plan_of(args: argparse.Namespace) -> Plan:
    """The call's plan; SystemExit naming the bad value for a bad argument."""
    variants = _names(args.kernel_variants)
    bad_v = sorted(set(variants) - set(VARIANTS))
    if bad_v:
        raise SystemExit(
            f"error: unknown --kernel-variants {bad_v}; choose from {', '.join(VARIANTS)}"
        )
    kernel_algos = _names(args.kernel_algos)
    if set(kernel_algos) - {"sac", "td3"} or args.run_seeds < 1:
        raise SystemExit(
            f"error: --kernel-algos {args.kernel_algos!r} must name sac and/or td3, and "
            f"--run-seeds ({args.run_seeds}) must be >= 1"
        )
    parts = _names(args.parts)
    bad = sorted(set(parts) - set(PARTS))
    if bad:
        raise SystemExit(f"error: unknown parts {bad}; choose from {', '.join(PARTS)}")
    missing = [m for m in args.merge if not Path(m).is_file()]
    if missing:
        raise SystemExit(f"error: --merge files not found: {', '.join(missing)}")
    unrolls = [int(u) for u in _names(args.unroll)]
    s = {**(QUICK if args.quick else MATCHED), "unroll": unrolls[0]}
    s["fused"] = args.ours_update == "fused"
    q = args.quick
    plan = Plan(
        settings=s,
        envs=["hopper"] if q else _names(args.envs),
        parts=parts,
        unrolls=unrolls,
        variants=variants,
        kernel_algos=kernel_algos,
        steps=int(2_000 if q else args.steps),
        evals=2 if q else args.evals,
        chunk_iters=5 if q else args.chunk_iters,
        eval_episodes=2 if q else args.eval_episodes,
        pop_seeds=2 if q else args.pop_seeds,
        repeats=2 if q else args.repeats,
    )
    for e in plan.envs if parts else []:
        make_env(e)  # a bad name fails here, before any work
    return plan


def load_results(args: argparse.Namespace, plan: Plan) -> dict[str, Any]:
    """--out's earlier results with the --merge files' runs added, and this device and these
    settings where parts run here; SystemExit where they come from different cards."""
    results: dict[str, Any] = {}
    if args.out and Path(args.out).exists():
        results = json.loads(Path(args.out).read_text())
    results.setdefault("runs", {})
    others = [json.loads(Path(m).read_text()) for m in args.merge]
    here = device_info() if plan.parts else None
    cards = {r["device"].get("device") for r in [results, *others] if r.get("device")}
    cards |= {here.get("device")} if here else set()
    if len(cards) > 1:
        raise SystemExit(
            f"error: results from different cards ({', '.join(sorted(map(str, cards)))}) do not "
            "compare; write them to separate files"
        )
    for other in others:
        for env_name, parts_of in other.get("runs", {}).items():
            results["runs"].setdefault(env_name, {}).update(parts_of)
        for key in ("device", "settings"):
            results.setdefault(key, other.get(key))
    if here:  # the parts run here, with these settings
        s = plan.settings
        results["device"] = here
        results["settings"] = {k: list(v) if isinstance(v, tuple) else v for k, v in s.items()}
    return results


def run_parts(env_name: str, plan: Plan, args: argparse.Namespace, r: dict, save, timed_sps):
    """Every part of the plan for one env, into its results `r`, saved after each part."""
    s, steps, parts = plan.settings, plan.steps, plan.parts
    ups = s["updates_per_step"]
    if "brax" in parts:
        runs = []
        for seed in range(args.run_seeds):
            print(f"[{env_name}] brax SAC, {steps} steps, seed {seed}", flush=True)
            eval_envs = 128 if not args.quick else 4
            runs.append(run_brax(env_name, s, steps, plan.evals, eval_envs, seed))
        r["brax"] = with_seeds(runs)
        save()
    if "ours" in parts:
        for i, u in enumerate(plan.unrolls):
            runs = []
            for seed in range(args.run_seeds):
                print(f"[{env_name}] relayjax SAC, {steps} steps, unroll {u}, seed {seed}")
                su = {**s, "unroll": u}
                runs.append(
                    run_ours(
                        env_name, su, steps, plan.evals, plan.chunk_iters, plan.eval_episodes, seed
                    )
                )
            key = "ours" if i == 0 else f"ours_unroll{u}"
            r[key] = {**with_seeds(runs), "unroll": u}
            save()
    if "pop" in parts:
        print(f"[{env_name}] population: {plan.pop_seeds} seeds vs 1", flush=True)
        one = timed_sps(env_name, ups, 1)
        many = timed_sps(env_name, ups, plan.pop_seeds)
        many_lean = timed_sps(env_name, 1, plan.pop_seeds)
        r["pop"] = {
            "one": one,
            "many": many,
            "many_lean": many_lean,
            "per_seed_ratio": many["sps_per_seed"] / one["sps_per_seed"],
            "many_split": split_update_cost(
                many["chunk_s"], many_lean["chunk_s"], plan.chunk_iters, ups
            ),
        }
        save()
    if "profile" in parts:
        print(f"[{env_name}] profile: {ups} updates per vectorised step vs 1", flush=True)
        full, lean = timed_sps(env_name, ups, 1), timed_sps(env_name, 1, 1)
        r["profile"] = split_update_cost(full["chunk_s"], lean["chunk_s"], plan.chunk_iters, ups)
        save()
    if "kernels" in parts:
        print(f"[{env_name}] kernels of one update: {', '.join(plan.variants)}", flush=True)
        seeds = sorted({1, plan.pop_seeds})
        calls = 2 if args.quick else args.kernel_calls
        reps = 3 if not args.quick else 2
        r["kernels"] = run_kernels(
            env_name, s, plan.kernel_algos, plan.variants, seeds, calls, reps
        )
        save()
    if "brax_profile" in parts:
        print(f"[{env_name}] brax SAC with 1 update per vectorised step", flush=True)
        psteps = int(2_000 if args.quick else args.profile_steps)
        lean_run = run_brax(env_name, {**s, "updates_per_step": 1}, psteps, 2, 4)
        r["brax_lean"] = {"steps": psteps, "steps_per_s": lean_run["steps_per_s"]}
        save()


def _mean_std_of(run: dict[str, Any]) -> str:
    return mean_std(run.get("steps_per_s_runs", [run["steps_per_s"]]))


def summary_rows(env_name: str, r: dict, settings: dict[str, Any]) -> list[dict[str, Any]]:
    """The printed table's rows of one env (and its brax-vs-ours comparison, into `r`).
    `settings`: those the runs were made with."""
    b, o = r.get("brax"), r.get("ours")
    row: dict[str, Any] = {"env": env_name}
    if b:
        row["brax sps"] = b["steps_per_s"]
        row["brax sps mean±std (runs)"] = _mean_std_of(b)
    if o:
        row["ours sps"] = o["steps_per_s"]
        row["ours sps mean±std (runs)"] = _mean_std_of(o)
        row["ours compile s"] = o["compile_s"]
    if b and o:
        row["speedup"] = o["steps_per_s"] / b["steps_per_s"]
        both = min(b["train_wall_s"] or 0.0, o["train_wall_s"])
        row["same wall s"] = both
        row["brax ret@wall"] = return_at_wall(b["curve"], both)
        row["ours ret@wall"] = return_at_wall(o["curve"], both)
        row["brax ret"] = b["final_return"]
        row["ours ret"] = o["final_return"]
        r["comparison"] = {k: v for k, v in row.items() if k != "env"}
    if "pop" in r:
        row["pop/seed ratio"] = r["pop"]["per_seed_ratio"]
    if "profile" in r:
        row["update share"] = r["profile"]["update_share"]
        row["ours ms/update"] = 1e3 * r["profile"]["per_update_s"]
    if "pop" in r and "many_split" in r["pop"]:
        row["pop ms/update"] = 1e3 * r["pop"]["many_split"]["per_update_s"]
        row["pop env ms"] = 1e3 * r["pop"]["many_split"]["env_and_one_update_s"]
    if b and "brax_lean" in r:
        n, u = settings["num_envs"], settings["updates_per_step"]
        it_full, it_lean = n / b["steps_per_s"], n / r["brax_lean"]["steps_per_s"]
        r["brax_split"] = split_update_cost(it_full, it_lean, 1, u)
        row["brax ms/update"] = 1e3 * r["brax_split"]["per_update_s"]
    rows = [row]
    for key in sorted(k for k in r if k.startswith("ours_unroll")):
        v = r[key]
        variant = {"env": f"{env_name} ({key})", "ours sps": v["steps_per_s"]}
        variant.update({"ours compile s": v["compile_s"], "ours ret": v["final_return"]})
        rows.append(variant)
    return rows


def print_summary(results: dict[str, Any], rows: list[dict[str, Any]], steps: int) -> None:
    cols = ["env", "brax sps", "ours sps", "brax sps mean±std (runs)", "ours sps mean±std (runs)"]
    cols += ["speedup", "ours compile s", "same wall s"]
    cols += ["brax ret@wall", "ours ret@wall", "brax ret", "ours ret", "pop/seed ratio"]
    cols += ["update share", "ours ms/update", "brax ms/update", "pop ms/update", "pop env ms"]
    print(f"device: {results['device'].get('device')}  steps: {steps}")
    print_table(rows, [c for c in cols if any(c in x for x in rows)])
    krows = [
        x
        for env_name, r in results["runs"].items()
        for x in kernel_rows(env_name, r.get("kernels", {}))
    ]
    if krows:
        kcols = ["env", "algo", "update", "seeds", "kernels", "launches", "ms/update"]
        kcols += ["speedup vs plain", "compile s"]
        print("kernels and time per gradient update (one compiled update call, see update_kernels)")
        print_table(krows, [c for c in kcols if any(c in x for x in krows)])


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    plan = plan_of(args)
    results = load_results(args, plan)

    def save() -> None:
        if args.out:
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(json.dumps(results, indent=1, default=float))

    timed: dict[tuple[str, int, int], dict[str, float]] = {}

    def timed_sps(env_name: str, updates: int, seeds: int) -> dict[str, float]:
        # pop and profile share their 1-seed program: time it once per call
        key = (env_name, updates, seeds)
        if key not in timed:
            settings = {**plan.settings, "updates_per_step": updates}
            timed[key] = steady_sps(env_name, settings, seeds, plan.chunk_iters, plan.repeats)
        return timed[key]

    for env_name in plan.envs if plan.parts else []:
        r = results["runs"].setdefault(env_name, {})
        run_parts(env_name, plan, args, r, save, timed_sps)
    # the settings the runs were made with (a merge-only call has not run any itself)
    ran = {**plan.settings, **(results.get("settings") or {})}
    rows = [x for env_name, r in results["runs"].items() for x in summary_rows(env_name, r, ran)]
    save()
    print_summary(results, rows, plan.steps)


if __name__ == "__main__":
    main()
