"""Robust PPO on Hopper: PPO vs SA-PPO vs ATLA-PPO at the same budget, clean and under attack.

    python benchmarks/bench_robust.py --out results/robust.json      # GPU
    python benchmarks/bench_robust.py --quick                        # CPU smoke test

Each algorithm trains a population of `--seeds` agents (vmapped, as `relayjax.train` does) with
its `default` preset for the env (fields changed by `--set`, the same for every algorithm) and the
same agent budget (`--steps` agent env steps; ATLA's adversary phase collects as many steps
again, reported as total_steps). Every agent is then evaluated with its deterministic policy on
`--eval-episodes` episodes from d0:

  clean     no perturbation
  random    uniform noise in the l_inf ball of radius eps (normalised-observation units)
  sgld      the SGLD maximiser of KL(pi(x) || pi(x')) in the ball, every step ("MAD" attack)
  learned   an adversary trained alone against the frozen agent for `--attack-steps` steps (the
            "optimal attack" of Zhang et al. 2021), same eps
All four play the same d0 starts of each seed (a paired comparison) in one compiled program.

eps defaults to the env's ATLA / SA-PPO eps (Hopper 0.075). Reported: mean and std over seeds of
each return, and training wall time (compile included).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_info, print_table, write_json  # noqa: E402

from relayjax import rollout  # noqa: E402
from relayjax.agents import atla, attacks, get_agent, ppo  # noqa: E402
from relayjax.agents.base import replace_config  # noqa: E402
from relayjax.envs import make_env  # noqa: E402
from relayjax.train import add_overrides_flag, parse_overrides  # noqa: E402

ALGOS = ("ppo", "sappo", "atla")


def agent_learner(algo: str, state: Any) -> ppo.Learner:
    return state.agent if algo == "atla" else state.learner


def train_population(
    algo: str, env, cfg, seeds: int, seed: int
) -> tuple[Any, float, list[dict[str, float]]]:
    agent = get_agent(algo)
    src = rollout.D0Source()
    t0 = time.perf_counter()
    keys = jnp.stack([jax.random.PRNGKey(seed + i) for i in range(seeds)])
    state = jax.jit(jax.vmap(lambda k: agent.init(cfg, env, src, k)))(keys)
    step = jax.jit(jax.vmap(lambda s: agent.train_chunk(cfg, env, src, s)), donate_argnums=0)
    curve = []
    while int(state.env_steps[0]) < cfg.total_steps:
        state, m = step(state)
        m = jax.device_get(m)
        ret = m["return_sum"] / np.maximum(m["episodes"], 1)
        curve.append({"steps": int(state.env_steps[0]), "train_return": ret.tolist()})
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0
    print(f"  {algo}: trained {seeds} seeds x {int(state.env_steps[0]):,d} steps in {wall:.0f} s")
    return state, wall, curve


@functools.cache
def _attacker_programs(acfg: atla.ATLAConfig, env) -> tuple[Any, Any]:
    """The adversary's init and chunk, vmapped over seeds and jitted once per config: the three
    algorithms share one attack config, so one compile serves all of them."""
    src = rollout.D0Source()
    init = jax.vmap(lambda k, a, z: atla.init(acfg, env, src, k, agent=a, normalizer=z))
    step = jax.vmap(lambda s: atla.train_chunk(acfg, env, src, s))
    return jax.jit(init), jax.jit(step, donate_argnums=0)


def train_attacker(env, cfg, learner: ppo.Learner, norm, eps: float, steps: int, seed: int):
    """An adversary per seed, trained alone against the frozen agents (vmapped over seeds)."""
    acfg = atla.attack_config(cfg, eps, total_steps=steps)
    init, step = _attacker_programs(acfg, env)
    n = jax.tree.leaves(learner)[0].shape[0]
    keys = jnp.stack([jax.random.PRNGKey(10_000 + seed + i) for i in range(n)])
    ast = init(keys, learner, norm)
    while int(ast.env_steps[0]) < steps:
        ast, _ = step(ast)
    return acfg, ast


def evaluate_all(env, cfg, learner, norm, acfg, adv_params, eps, episodes, eval_steps, key):
    """{attack: [seeds]} returns under each attack, vmapped over seeds: every attack plays the
    same d0 starts of a seed, all four in one compiled program (`attacks.evaluate_attacks`)."""
    # the policy's distribution only needs PPO's fields: one program for every algorithm
    pcfg = ppo.PPOConfig(
        **{f.name: getattr(cfg, f.name) for f in dataclasses.fields(ppo.PPOConfig)}
    )
    run = _evaluator(dataclasses.replace(pcfg, total_steps=0), acfg, env, eps, episodes, eval_steps)
    n = jax.tree.leaves(learner)[0].shape[0]
    res = jax.device_get(run(learner.params["policy"], norm, adv_params, jax.random.split(key, n)))
    return {
        "clean" if kind == "none" else kind: np.asarray(r["return"]).tolist()
        for kind, r in res.items()
    }


@functools.cache
def _evaluator(cfg: ppo.PPOConfig, acfg, env, eps: float, episodes: int, eval_steps: int):
    nets = ppo.make_nets(cfg, env.action_size)
    adv_nets = ppo.make_nets(acfg, env.obs_size)

    def one(policy, nz, adv, k):
        def dist_fn(x):
            return ppo.policy_dist(cfg, nets, policy, x)

        def adversary(x):
            return x + atla.perturbation(acfg, adv_nets, adv, x, eps, None)[0]

        kinds = {
            kind: attacks.make_attack(kind, eps, dist_fn=dist_fn, adversary=adversary)
            for kind in attacks.ATTACKS
        }
        return attacks.evaluate_attacks(env, dist_fn, nz, kinds, k, episodes, eval_steps)

    return jax.jit(jax.vmap(one))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="hopper")
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    p.add_argument("--steps", type=float, default=None, help="agent env steps (default: preset)")
    p.add_argument("--attack-steps", type=float, default=None, help="default: steps / 4")
    p.add_argument("--eps", type=float, default=None, help="default: the env's ATLA eps")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-episodes", type=int, default=32)
    add_overrides_flag(
        p,
        "change a config field of every algorithm's preset (and so of the learned attacker's), "
        "e.g. --set batch_size=64 (repeatable; --steps sets total_steps)",
    )
    p.add_argument("--quick", action="store_true", help="tiny CPU smoke test")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    return p


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)

    env = make_env(args.env)
    preset = "tiny" if args.quick else "default"
    eps = args.eps if args.eps is not None else atla.ATLA_EPS.get(args.env, 0.1)
    results: dict[str, Any] = {
        "device": device_info(),
        "env": args.env,
        "eps": eps,
        "overrides": list(args.overrides),
        "runs": [],
    }
    rows = []
    for algo in args.algos:
        agent = get_agent(algo)
        cfg = agent.default_config(args.env, preset)
        agent_steps = int(
            args.steps or (4096 if args.quick else ppo.default_config(args.env).total_steps)
        )
        total = agent_steps * (2 if algo == "atla" else 1)
        overrides = {**parse_overrides(cfg, args.overrides), "total_steps": total}
        cfg = agent.check(replace_config(cfg, overrides))
        print(f"{algo} on {args.env}: {agent_steps:,d} agent steps ({total:,d} env steps)")
        state, wall, curve = train_population(algo, env, cfg, args.seeds, args.seed)
        learner = agent_learner(algo, state)
        attack_steps = int(args.attack_steps or max(agent_steps // 4, 2048))
        t = time.perf_counter()
        acfg, ast = train_attacker(
            env, cfg, learner, state.normalizer, eps, attack_steps, args.seed
        )
        attack_wall = time.perf_counter() - t
        ev = evaluate_all(
            env,
            cfg,
            learner,
            state.normalizer,
            acfg,
            ast.adversary.params["policy"],
            eps,
            4 if args.quick else args.eval_episodes,
            100 if args.quick else env.episode_length,
            jax.random.PRNGKey(99),
        )
        run = {
            "algo": algo,
            "agent_steps": agent_steps,
            "total_steps": int(state.env_steps[0]),
            "train_wall_s": wall,
            "attack_steps": attack_steps,
            "attack_wall_s": attack_wall,
            "returns": ev,
            "curve": curve,
            "config": {f: getattr(cfg, f) for f in cfg.__dataclass_fields__},
        }
        results["runs"].append(run)
        row = {"algo": algo, "agent_steps": agent_steps, "train_wall_s": wall}
        for k, v in ev.items():
            row[k] = f"{np.mean(v):.0f} +- {np.std(v):.0f}"
        rows.append(row)
        print(f"  {row}")
        # after each algorithm, so a run stopped at the call's time limit keeps what it finished
        write_json(args.out, results)
    print()
    dev = results["device"]
    print(f"{args.env}, eps {eps} (normalised units), {args.seeds} seeds; {dev.get('device')}")
    print_table(rows, ["algo", "agent_steps", "train_wall_s", "clean", "random", "sgld", "learned"])


if __name__ == "__main__":
    main()
