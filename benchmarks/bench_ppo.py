"""Our PPO against brax's `brax.training.agents.ppo.train`, same env, same hyperparameters.

    python benchmarks/bench_ppo.py --out results/ppo.json            # GPU: Humanoid and Ant
    python benchmarks/bench_ppo.py --envs humanoid --steps 30e6      # one env, shorter
    python benchmarks/bench_ppo.py --quick                           # CPU smoke test (minutes)
    python benchmarks/bench_ppo.py --envs humanoid ant --impls --profile   # where the time goes

For each env, both trainers run in this one process on the same card, one after the other, with
brax's training-notebook settings (our `default` preset for that env: num_envs, unroll_length,
batch_size, num_minibatches, num_updates_per_batch, discount, lr, entropy cost, reward scaling,
(32,)*4 policy and (256,)*5 value nets, swish, observation normalisation, GAE lambda 0.95, clip
0.3). Both evaluate the deterministic policy on `--eval-episodes` episodes from d0 every
`steps / evals` env steps (brax's own evaluator for brax, `rollout.evaluate` for ours), and the
evaluation time counts in both wall clocks.

Reported per (env, trainer):
  sps            training env steps/s, compile and evaluation excluded (for brax: the median of
                 its per-epoch 'training/sps', first epoch dropped as it includes compilation)
  compile_s      ours: ahead-of-time compile of init + chunk + eval; brax: time to its first
                 post-init progress report minus that epoch's steps / sps (an estimate)
  wall_to_target seconds from the start (compile included) to the first evaluation at or above
                 the target return; steps_to_target the env steps at that evaluation
  final_return   the last evaluation

brax 0.14.2's trainers call `jax.device_put_replicated`, removed in jax 0.10; a shim below puts
it back for this script only (one device: the value stacked on a leading axis of size 1).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_info, print_table, time_fn, write_json  # noqa: E402

from relayjax import checkpoint, rollout  # noqa: E402
from relayjax.agents import ppo  # noqa: E402
from relayjax.agents.base import replace_config  # noqa: E402
from relayjax.envs import make_env  # noqa: E402
from relayjax.train import parse_overrides  # noqa: E402

TARGETS = {"humanoid": 6000.0, "ant": 4000.0, "hopper": 2500.0, "walker2d": 3000.0}
STEPS = {"humanoid": 50_000_000, "ant": 50_000_000, "hopper": 20_000_000, "walker2d": 30_000_000}


def _shim_device_put_replicated() -> None:
    """jax.device_put_replicated(x, devices) as brax uses it: a leading axis of len(devices)."""
    if hasattr(jax, "device_put_replicated"):
        return

    def device_put_replicated(x: Any, devices: list) -> Any:
        def rep(a):
            stacked = jnp.stack([jnp.asarray(a)] * len(devices))
            if len(devices) == 1:
                return jax.device_put(stacked, devices[0])
            mesh = jax.sharding.Mesh(np.asarray(devices), ("d",))
            spec = jax.sharding.PartitionSpec("d")
            return jax.device_put(stacked, jax.sharding.NamedSharding(mesh, spec))

        return jax.tree.map(rep, x)

    jax.device_put_replicated = device_put_replicated


def first_hit(curve: list[dict[str, float]], target: float) -> dict[str, float] | None:
    for c in curve:
        if c["return"] >= target:
            return c
    return None


# --------------------------------------------------------------------------------------------
# Ours


def run_ours(
    env_name: str, cfg: ppo.PPOConfig, steps: int, evals: int, episodes: int, seed: int
) -> dict[str, Any]:
    env = make_env(env_name)
    src = rollout.D0Source()
    t0 = time.perf_counter()

    def eval_fn(state, key):
        parts = ppo.export(cfg, env, state)
        act = checkpoint.act_fn(parts.meta)
        pol = lambda o: act(parts.params, parts.normalizer, o)  # noqa: E731
        return rollout.evaluate(env, pol, key, episodes)["eval_return"]

    key = jax.random.PRNGKey(seed)
    init = jax.jit(lambda k: ppo.init(cfg, env, src, k)).lower(key).compile()
    state = init(key)
    chunk = jax.jit(lambda s: ppo.train_chunk(cfg, env, src, s), donate_argnums=0)
    chunk = chunk.lower(state).compile()
    evaluate = jax.jit(eval_fn).lower(state, key).compile()
    compile_s = time.perf_counter() - t0

    every = steps / max(evals, 1)
    curve = []

    def record(n: int, state, k: int) -> None:
        ret = float(evaluate(state, jax.random.fold_in(key, k)))
        curve.append({"steps": n, "wall_s": time.perf_counter() - t0, "return": ret})
        print(f"  ours {env_name}: {n:>11,d} steps {curve[-1]['wall_s']:7.1f} s  return {ret:8.1f}")

    record(0, state, 0)
    train_s, n, k = 0.0, 0, 1
    while n < steps:
        t = time.perf_counter()
        state, m = chunk(state)
        jax.block_until_ready(m)
        train_s += time.perf_counter() - t
        n += cfg.steps_per_chunk
        if n >= k * every or n >= steps:
            record(n, state, k)
            k += 1
    return {"sps": n / train_s, "compile_s": compile_s, "train_s": train_s, "curve": curve}


def profile_ours(env_name: str, cfg: ppo.PPOConfig, seed: int, repeats: int) -> dict[str, Any]:
    """Where a training chunk's time goes: the same env steps as one `train_chunk`, three ways.

    physics  the MJX env step alone (zero actions, no resets, no policy), vmapped over num_envs
    collect  the rollout as training runs it: policy sampling, env step, auto-reset, d0 bank
    train    the whole chunk: collect plus normaliser, GAE and the minibatch epochs
    The differences give the update's share (train - collect) and the rollout's overhead above
    the bare physics (collect - physics). Median of `repeats` timed calls after one warm-up."""
    env = make_env(env_name)
    src = rollout.D0Source()
    nets = ppo.make_nets(cfg, env.action_size)
    key = jax.random.PRNGKey(seed)
    state = jax.jit(lambda k: ppo.init(cfg, env, src, k))(key)
    steps = cfg.chunk_iters * cfg.rollout_length

    def collect_only(s: ppo.PPOState) -> tuple[ppo.PPOState, ppo.StepMetrics]:
        k, k_col = jax.random.split(s.key)
        carry, trans, _ = ppo.play(cfg, env, src, nets, s, k_col)
        return s._replace(rollout=carry, key=k), ppo.StepMetrics(rollout.episode_stats(trans), {})

    def physics(core):
        zeros = jnp.zeros((cfg.num_envs, env.action_size))

        def body(c, _):
            return jax.vmap(env.step)(c, zeros)[0], None

        return jax.lax.scan(body, core, None, length=steps)[0]

    progs = {
        "physics": (jax.jit(physics), state.rollout.env.core),
        "collect": (jax.jit(lambda s: ppo.chunk(cfg, env, src, s, collect_only)), state),
        "train": (jax.jit(lambda s: ppo.train_chunk(cfg, env, src, s)), state),
    }
    out: dict[str, Any] = {"env_steps_per_call": steps * cfg.num_envs, "num_envs": cfg.num_envs}
    for name, (fn, arg) in progs.items():
        compiled = fn.lower(arg).compile()
        t = time_fn(lambda c=compiled, a=arg: c(a), repeats=repeats)
        out[name] = {**t, "steps_per_s": steps * cfg.num_envs / t["median_s"]}
        print(f"  profile {env_name} {name:8s} {out[name]['steps_per_s']:12,.0f} env steps/s")
    tt = out["train"]["median_s"]
    out["share"] = {
        "physics": out["physics"]["median_s"] / tt,
        "rollout_overhead": (out["collect"]["median_s"] - out["physics"]["median_s"]) / tt,
        "update": (tt - out["collect"]["median_s"]) / tt,
    }
    print(f"  profile {env_name} shares of a train chunk: " + ", ".join(
        f"{k} {v:.0%}" for k, v in out["share"].items()))  # fmt: skip
    return out


# --------------------------------------------------------------------------------------------
# brax


def run_brax(
    env_name: str, cfg: ppo.PPOConfig, steps: int, evals: int, episodes: int, seed: int
) -> dict[str, Any]:
    _shim_device_put_replicated()
    from brax import envs as brax_envs
    from brax.training.agents.ppo import networks as brax_ppo_networks
    from brax.training.agents.ppo import train as brax_ppo

    env = brax_envs.get_environment(env_name, backend="mjx")
    curve: list[dict[str, float]] = []
    sps: list[float] = []
    t0 = time.perf_counter()

    def progress(n: int, metrics: dict[str, Any]) -> None:
        wall = time.perf_counter() - t0
        ret = float(metrics["eval/episode_reward"])
        curve.append({"steps": int(n), "wall_s": wall, "return": ret})
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
        print(f"  brax {env_name}: {int(n):>11,d} steps {wall:7.1f} s  return {ret:8.1f}")

    network_factory = lambda *a, **kw: brax_ppo_networks.make_ppo_networks(  # noqa: E731
        *a,
        policy_hidden_layer_sizes=cfg.hidden,
        value_hidden_layer_sizes=cfg.critic_hidden,
        activation=_brax_activation(cfg.activation),
        **kw,
    )
    brax_ppo.train(
        environment=env,
        num_timesteps=steps,
        max_devices_per_host=1,
        num_envs=cfg.num_envs,
        episode_length=env_episode_length(),
        action_repeat=1,
        learning_rate=cfg.learning_rate,
        entropy_cost=cfg.entropy_cost,
        discounting=cfg.discount,
        unroll_length=cfg.unroll_length,
        batch_size=cfg.batch_size,
        num_minibatches=cfg.num_minibatches,
        num_updates_per_batch=cfg.num_updates_per_batch,
        normalize_observations=cfg.normalize,
        reward_scaling=cfg.reward_scaling,
        clipping_epsilon=cfg.clip_eps,
        gae_lambda=cfg.gae_lambda,
        max_grad_norm=cfg.max_grad_norm,
        network_factory=network_factory,
        seed=seed,
        num_evals=evals + 1,
        num_eval_envs=episodes,
        deterministic_eval=True,
        progress_fn=progress,
    )
    steady = sps[1:] if len(sps) > 1 else sps
    out: dict[str, Any] = {"sps": statistics.median(steady) if steady else float("nan")}
    if len(curve) > 1 and sps:
        # first post-init report: its wall minus the epoch's pure training time (an estimate)
        first = curve[1]
        out["compile_s"] = first["wall_s"] - curve[0]["wall_s"] - first["steps"] / out["sps"]
    out["curve"] = curve
    return out


def _brax_activation(name: str):
    import flax.linen as nn

    return {"swish": nn.swish, "relu": nn.relu, "tanh": nn.tanh, "elu": nn.elu}[name]


def env_episode_length() -> int:
    from relayjax.envs import EPISODE_LENGTH

    return EPISODE_LENGTH


# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--envs", nargs="+", default=None, help="default: humanoid ant")
    p.add_argument(
        "--impls",
        nargs="*",
        default=["ours", "brax"],
        choices=["ours", "brax"],
        help="trainers to run (none: only --profile)",
    )
    p.add_argument("--steps", type=float, default=None, help="env steps per run (default per env)")
    p.add_argument("--evals", type=int, default=20, help="evaluations over a run (plus one at 0)")
    p.add_argument("--eval-episodes", type=int, default=128)
    p.add_argument("--target", nargs="*", default=[], metavar="ENV=RETURN")
    p.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config changes for BOTH trainers (e.g. num_envs=4096)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--profile",
        action="store_true",
        help="also time our chunk's parts per env (physics / rollout / update) instead of "
        "guessing what limits the speed",
    )
    p.add_argument("--repeats", type=int, default=3, help="timed calls per --profile program")
    p.add_argument("--quick", action="store_true", help="tiny CPU smoke test")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    return p


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)

    targets = dict(TARGETS)
    for t in args.target:
        k, v = t.split("=")
        targets[k] = float(v)
    envs = args.envs or (["inverted_pendulum"] if args.quick else ["humanoid", "ant"])
    results: dict[str, Any] = {"device": device_info(), "runs": []}
    rows = []
    for env_name in envs:
        preset = "tiny" if args.quick else "default"
        cfg = ppo.default_config(env_name, preset)
        if args.quick:
            cfg = replace_config(cfg, {"num_envs": 16, "batch_size": 16, "num_minibatches": 4})
        overrides = parse_overrides(cfg, args.overrides)
        cfg = ppo.validate(replace_config(cfg, overrides))
        steps = int(args.steps or (20_000 if args.quick else STEPS.get(env_name, 20_000_000)))
        evals = 2 if args.quick else args.evals
        episodes = 4 if args.quick else args.eval_episodes
        target = targets.get(env_name, 50.0 if args.quick else float("inf"))
        per_impl = {}
        for impl in args.impls:
            print(f"{impl} on {env_name}: {steps:,d} steps, target {target}", flush=True)
            fn = run_ours if impl == "ours" else run_brax
            r = fn(env_name, cfg, steps, evals, episodes, args.seed)
            hit = first_hit(r["curve"], target)
            r.update(
                env=env_name,
                impl=impl,
                target=target,
                steps_to_target=hit["steps"] if hit else None,
                wall_to_target_s=hit["wall_s"] if hit else None,
                final_return=r["curve"][-1]["return"],
                best_return=max(c["return"] for c in r["curve"]),
                total_wall_s=r["curve"][-1]["wall_s"],
            )
            per_impl[impl] = r
            results["runs"].append(r)
            rows.append({k: v for k, v in r.items() if k != "curve"})
        if "ours" in per_impl and "brax" in per_impl:
            o, b = per_impl["ours"], per_impl["brax"]
            ratio = {"env": env_name, "impl": "ours/brax", "sps": o["sps"] / b["sps"]}
            if o["wall_to_target_s"] and b["wall_to_target_s"]:
                ratio["wall_to_target_s"] = o["wall_to_target_s"] / b["wall_to_target_s"]
            rows.append(ratio)
            results.setdefault("ratios", []).append(ratio)
        if args.profile:
            results.setdefault("profile", {})[env_name] = profile_ours(
                env_name, cfg, args.seed, 1 if args.quick else args.repeats
            )
        results.setdefault("configs", {})[env_name] = {
            f: getattr(cfg, f) for f in cfg.__dataclass_fields__
        }
    cols = [
        "env",
        "impl",
        "sps",
        "compile_s",
        "steps_to_target",
        "wall_to_target_s",
        "final_return",
        "best_return",
        "total_wall_s",
    ]
    print()
    print(f"device: {results['device'].get('device')}  ({results['device'].get('date')})")
    print_table(rows, cols)
    write_json(args.out, results)


if __name__ == "__main__":
    main()
