"""brax's own SAC (`brax.training.agents.sac.train`) on the MJX env at given settings, timed:
the other side of benchmarks/bench_sac.py's comparison.

Its trainers call jax.device_put_replicated, gone in jax >= 0.10; the shim here puts it back
for this process only (relayjax itself never calls it).
"""

from __future__ import annotations

import functools
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _shim_device_put_replicated() -> None:
    # brax's trainers call jax.device_put_replicated, removed in jax 0.10
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = lambda x, devices: jax.device_put(  # type: ignore[attr-defined]
            jax.tree.map(lambda a: jnp.stack([a] * len(devices)), x)
        )


def run_brax(
    env_name: str, s: dict[str, Any], steps: int, evals: int, eval_envs: int, seed: int = 0
) -> dict:
    from brax import envs as brax_envs
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    _shim_device_put_replicated()
    env = brax_envs.get_environment(env_name, backend="mjx")
    curve: list[dict[str, float]] = []
    t0 = time.perf_counter()

    def progress(step: int, metrics: dict[str, Any]) -> None:
        row = {"step": int(step), "host_s": time.perf_counter() - t0}
        for k in ("training/walltime", "training/sps", "eval/episode_reward"):
            if k in metrics:
                row[k.split("/")[-1]] = float(metrics[k])
        curve.append(row)
        print(f"  brax {env_name}: {row}", flush=True)

    network_factory = functools.partial(
        sac_networks.make_sac_networks, hidden_layer_sizes=tuple(s["hidden"])
    )
    sac.train(
        environment=env,
        num_timesteps=steps,
        episode_length=1000,
        num_envs=s["num_envs"],
        num_eval_envs=eval_envs,
        learning_rate=s["learning_rate"],
        discounting=s["discounting"],
        batch_size=s["batch_size"],
        num_evals=evals + 1,
        normalize_observations=True,
        reward_scaling=s["reward_scaling"],
        tau=s["tau"],
        min_replay_size=s["min_replay_size"],
        max_replay_size=s["max_replay_size"],
        grad_updates_per_step=s["updates_per_step"],
        deterministic_eval=True,
        network_factory=network_factory,
        max_devices_per_host=1,
        progress_fn=progress,
        seed=seed,
    )
    trained = [r for r in curve if "walltime" in r]
    # the first epoch's time includes compiling it; later epochs are steady state
    steady = [r["sps"] for r in trained[1:]] or [r["sps"] for r in trained]
    return {
        "impl": "brax",
        "steps_per_s": float(np.median(steady)),
        "final_return": curve[-1].get("episode_reward"),
        "train_wall_s": trained[-1]["walltime"] if trained else None,
        "curve": [
            {"step": r["step"], "wall_s": r.get("walltime", 0.0), "return": r["episode_reward"]}
            for r in curve
            if "episode_reward" in r
        ],
    }
