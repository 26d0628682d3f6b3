"""What a finished run leaves: one exported policy per seed (policies/*.policy) and
summary.json, and `is_finished` that looks for them."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from relayjax import checkpoint
from relayjax.train.population import Population, unstack
from relayjax.train.spec import RunSpec, jsonable

SUMMARY_FILE = "summary.json"


def is_finished(run_dir: str | os.PathLike) -> bool:
    """Whether `run_dir` holds a finished run: its summary and exported policies are written."""
    d = Path(run_dir)
    return (d / SUMMARY_FILE).is_file() and any((d / "policies").glob("*.policy"))


def export_run(
    run_dir: Path,
    spec: RunSpec,
    pop: Population,
    state: Any,
    steps_now: np.ndarray,
    last_eval: dict[str, list[float]],
    dropped: dict[str, str],
    buffers_lost: Sequence[int] = (),
) -> None:
    """Export each seed's policy of the final `state` (but the `dropped` seeds') and write
    summary.json: a row per seed with its env steps, its last evaluation (`last_eval`, [N]
    per metric) and the env steps where the run went on without its buffers."""
    summary: list[dict[str, Any]] = []
    source_name = type(pop.source).__name__
    run = spec.to_json()  # the policies record the run's settings as run.json holds them
    method = checkpoint.method_name(spec.algo, getattr(pop.source, "method", None))
    for i in range(spec.seeds):
        s = spec.seed + i
        if str(s) in dropped:  # gone non-finite (on_nonfinite drop): no policy to export
            row = {"seed": s, "policy": None, "env_steps": int(steps_now[i])}
            summary.append(row | {"dropped": dropped[str(s)]})
            continue
        parts = pop.agent.export(pop.cfg, pop.env, unstack(state, i))
        meta = dict(parts.meta)
        meta.setdefault("env", spec.env)
        meta.setdefault("algo", spec.algo)
        meta.setdefault("obs_size", pop.env.obs_size)
        meta.setdefault("action_size", pop.env.action_size)
        meta.update(
            seed=s,
            name=f"{method}_s{s}",
            preset=spec.preset,
            train_steps=int(steps_now[i]),
            source=source_name,
            method=method,
            source_args=run["source_args"],
            config=run["config"],
            run_dir=str(run_dir),
            buffers_lost=list(buffers_lost),
        )
        for k, v in last_eval.items():
            meta[k] = v[i]
        meta["eval_episodes"] = spec.eval_episodes if last_eval else 0
        pol = checkpoint.Policy(
            meta=jsonable(meta),
            params=jax.device_get(parts.params),
            normalizer=jax.device_get(parts.normalizer),
            critic=jax.device_get(parts.critic),
        )
        path = checkpoint.save_policy(run_dir / "policies" / meta["name"], pol)
        summary.append(
            {
                "seed": s,
                "policy": str(path),
                "env_steps": int(steps_now[i]),
                "buffers_lost": list(buffers_lost),
                **{k: v[i] for k, v in last_eval.items()},
            }
        )
    (run_dir / SUMMARY_FILE).write_text(json.dumps(jsonable(summary), indent=1))
