"""Ordinary evaluation of exported policies: `python -m relayjax.evaluate PATHS... [--out DIR]`.

Each policy plays E episodes (default 100) of up to T steps (the env's limit, 1000) from d0 with
its deterministic action, and every policy plays the *same* E starts (common random numbers: a
difference between two agents is not a difference between their starts). Reported per agent:
mean and std of the return over the episodes, the failure (termination) rate with its 95%
Wilson interval, the mean length; and per method (the `--group-by` of relay_matrix): the mean
and std over agents, and the failure rate of all their episodes pooled, with its interval.

Why a tool of its own: the evaluations logged during training play 4 (CPU presets) to 16
episodes per seed, which cannot tell a 1% failure rate from 5% (the paper's ordinary rows in
Table 4 range from 0.16% to 5.75%); 100 episodes per agent put the interval of a 2% rate at
about 0.6-7%. This is the "ordinary" row of Table 4 measured properly.

Policies of one architecture run in one compiled program (`rollout.play_policies`: the S x E
episodes step as one env batch and stepping stops once all have ended), in chunks of at most
`--max-batch` envs; the last chunk is padded with copies so that every call has one shape.
It runs on one device. With `--reuse`, policies whose files `--out` has already played under
the same settings keep those episodes, so an evaluation can grow as runs finish or be split
between machines (each row names the device kind that played it).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import checkpoint, compile_cache, external, outputs, rollout, tables
from relayjax.checkpoint import Policy
from relayjax.envs import Env
from relayjax.relay_matrix import group_sort_key, load_agents, parse_group_by

Z95 = 1.959964  # the two-sided 95% normal quantile


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate k / n (n >= 1): unlike k/n +- z*se it stays
    inside [0, 1] and is not empty at k = 0, where most of our failure counts sit."""
    if n < 1:
        raise ValueError(f"n = {n}; the interval needs n >= 1")
    p = k / n
    d = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, mid - half), min(1.0, mid + half)


@dataclasses.dataclass
class AgentEval:
    """One policy's E episodes."""

    label: str
    group: str
    path: str
    sha256: str  # the policy file's (an external agent's: relayjax.external.load_spec)
    meta: dict[str, Any]
    returns: np.ndarray  # [E] float32
    lengths: np.ndarray  # [E] int32
    terminated: np.ndarray  # [E] bool
    device: str = ""  # the device kind that played the episodes

    def row(self) -> dict[str, Any]:
        n, k = len(self.returns), int(self.terminated.sum())
        lo, hi = wilson_interval(k, n)
        return {
            "agent": self.label,
            "method": self.group,
            "episodes": n,
            "return_mean": float(self.returns.mean()),
            "return_std": float(self.returns.std()),
            "failure_rate": k / n,
            "failure_lo95": lo,
            "failure_hi95": hi,
            "length_mean": float(self.lengths.mean()),
            # what the training run logged at its end, over its own few episodes
            "train_eval_return": float(self.meta.get("eval_return", math.nan)),
            "train_eval_failure_rate": float(self.meta.get("eval_failure_rate", math.nan)),
            "train_eval_episodes": int(self.meta.get("eval_episodes", 0) or 0),
            "path": self.path,
            "sha256": self.sha256,
            **external.provenance(self.meta, self.path, self.sha256),
            "device": self.device,
        }


@functools.partial(jax.jit, static_argnames=("env", "arch", "episodes", "steps"))
def _kernel(
    params: Any,
    normalizer: Any,
    keys: jax.Array,
    *,
    env: Env,
    arch: tuple,
    episodes: int,
    steps: int,
) -> rollout.Episodes:
    act = checkpoint.act_of_arch(arch)
    return rollout.play_policies(
        env, lambda obs: jax.vmap(act)(params, normalizer, obs), keys, episodes, steps
    )


def evaluate_policies(
    env: Env,
    policies: Sequence[Policy],
    episodes: int = 100,
    steps: int | None = None,
    seed: int = 0,
    max_batch: int = 8192,
    progress: bool = False,
) -> list[rollout.Episodes]:
    """Each policy's `episodes` episodes of up to `steps` (default the env's limit) from the
    same d0 starts (drawn from `seed`). Returns one `Episodes` of numpy arrays [E] per policy, in
    the order given. Policies of different architectures are fine (one program each)."""
    steps = int(steps or env.episode_length)
    if episodes < 1 or steps < 1:
        raise ValueError(f"episodes = {episodes}, steps = {steps}; both must be >= 1")
    if episodes > max_batch:
        raise ValueError(f"{episodes} episodes do not fit --max-batch {max_batch} envs per call")
    by_arch: dict[tuple, list[int]] = {}
    for i, p in enumerate(policies):
        by_arch.setdefault(p.arch(), []).append(i)
    out: list[rollout.Episodes | None] = [None] * len(policies)
    key = jax.random.PRNGKey(seed)
    from tqdm.auto import tqdm

    bar = tqdm(total=len(policies), unit="policy", desc="evaluate", disable=not progress)
    for arch, idx in by_arch.items():
        stack = checkpoint.stack_policies([policies[i] for i in idx])
        chunk = max(1, min(len(idx), max_batch // episodes))
        keys = jnp.tile(key[None], (chunk, 1))  # the same starts for every policy
        for lo in range(0, len(idx), chunk):
            part = list(range(lo, min(lo + chunk, len(idx))))
            take = np.array(part + [part[-1]] * (chunk - len(part)))
            params, norm = jax.tree.map(lambda x, t=take: x[t], (stack.params, stack.normalizer))
            ep = _kernel(params, norm, keys, env=env, arch=arch, episodes=episodes, steps=steps)
            ret, length, term = (np.asarray(x) for x in (ep.ret, ep.length, ep.terminated))
            for j, p in enumerate(part):
                out[idx[p]] = rollout.Episodes(ret[j], length[j], term[j], np.asarray(ep.played))
            bar.update(len(part))
    bar.close()
    return out  # type: ignore[return-value]


def by_method(results: Sequence[AgentEval]) -> list[dict[str, Any]]:
    """Per method: agents, mean +- std over agents of their mean return and failure rate, and
    the failure rate of all their episodes pooled, with its 95% Wilson interval."""
    rows = []
    for g in sorted({r.group for r in results}, key=group_sort_key):
        rs = [r for r in results if r.group == g]
        rets = np.array([r.returns.mean() for r in rs])
        fails = np.array([r.terminated.mean() for r in rs])
        k, n = sum(int(r.terminated.sum()) for r in rs), sum(len(r.terminated) for r in rs)
        lo, hi = wilson_interval(k, n)
        rows.append(
            {
                "method": g,
                "agents": len(rs),
                "episodes": n,
                "return_mean": float(rets.mean()),
                "return_std": float(rets.std()),
                "failure_rate_mean": float(fails.mean()),
                "failure_rate_std": float(fails.std()),
                "failure_pooled": k / n,
                "failure_pooled_lo95": lo,
                "failure_pooled_hi95": hi,
            }
        )
    return rows


def markdown(
    rows: Sequence[dict[str, Any]],
    methods: Sequence[dict[str, Any]],
    env_name: str,
    steps: int,
) -> str:
    """evaluation.md: the per-agent table (`rows`: `AgentEval.row()` of each agent), then the
    per-method one (`methods`: `by_method`'s rows)."""
    e = rows[0]["episodes"] if rows else 0
    lines = [
        f"**{env_name}: ordinary evaluation, {e} episodes of up to {steps} steps from d0 per "
        "agent (the same starts for all)**",
        "",
        "| agent | method | return | failure % (95% CI) | mean length | training's last eval |",
        "|---|---|---|---|---|---|",
    ]
    for d in rows:
        te = d["train_eval_return"]
        train = "-" if not math.isfinite(te) else f"{te:.0f} ({d['train_eval_episodes']} ep.)"
        lines.append(
            f"| {d['agent']} | {d['method']} | {d['return_mean']:.0f} ± {d['return_std']:.0f} | "
            f"{100 * d['failure_rate']:.1f} ({100 * d['failure_lo95']:.1f}-"
            f"{100 * d['failure_hi95']:.1f}) | {d['length_mean']:.0f} | {train} |"
        )
    lines += [
        "",
        "| method | agents | return (over agents) | failure % (over agents) | "
        "failure % (episodes pooled, 95% CI) |",
        "|---|---|---|---|---|",
    ]
    for m in methods:
        lines.append(
            f"| {m['method']} | {m['agents']} | {m['return_mean']:.0f} ± {m['return_std']:.0f} | "
            f"{100 * m['failure_rate_mean']:.1f} ± {100 * m['failure_rate_std']:.1f} | "
            f"{100 * m['failure_pooled']:.1f} ({100 * m['failure_pooled_lo95']:.1f}-"
            f"{100 * m['failure_pooled_hi95']:.1f}) |"
        )
    return "\n".join(lines) + "\n"


class Evaluation(NamedTuple):
    """What `evaluate` measured: the env, each agent's episodes, the step limit they ran under
    and evaluation.md's text."""

    env: Env
    results: list[AgentEval]
    steps: int
    report: str
    reused: int = 0  # agents whose episodes came from `out` (evaluate's `reuse`)


def _reusable(
    out: Path, env: str, episodes: int, steps: int, seed: int
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, str]]:
    """(returns, lengths, terminated, device) of each policy (by the sha256 of its file) that
    `out` holds episodes of, played under these settings; empty when it holds none. Every
    policy plays the same starts whatever the others are, so these are the episodes it would
    play again."""
    s, e = out / "summary.json", out / "episodes.npz"
    if not (s.is_file() and e.is_file()):
        return {}
    summary = json.loads(s.read_text())
    got = tuple(summary.get(k) for k in ("env", "episodes", "steps", "seed"))
    if got != (env, episodes, steps, seed):
        return {}
    with np.load(e) as ep:  # each key read once: an NpzFile reads its zip member per access
        returns, lengths, terminated = ep["returns"], ep["lengths"], ep["terminated"]
    return {
        row["sha256"]: (returns[i], lengths[i], terminated[i], str(row.get("device", "")))
        for i, row in enumerate(summary["agents"])
    }


def evaluate(
    paths: Sequence[str | os.PathLike],
    episodes: int = 100,
    steps: int | None = None,
    seed: int = 0,
    group_by: Sequence[str] = ("method",),
    max_batch: int = 8192,
    out: str | os.PathLike | None = None,
    progress: bool = True,
    reuse: bool = False,
    env_name: str | None = None,
) -> Evaluation:
    """Load the policies that `paths` name (files, run directories, zoo specs; one env),
    evaluate them and, given `out`, write evaluation.csv (per agent), evaluation_by_method.csv,
    evaluation.md, episodes.npz (every episode's return, length, termination) and summary.json.

    `reuse`: the policies whose files `out` has episodes of, under the same env, episodes,
    steps and seed, keep those episodes (and the device that played them, a row's `device`);
    only the others play. An evaluation can so grow by runs as they finish, or be split
    between machines. `env_name`: the env of external agents (relayjax.external specs) when
    no policy file names it."""
    env, agents = load_agents(paths, group_by=group_by, env_name=env_name)
    steps = int(steps or env.episode_length)
    old = _reusable(Path(out), env.name, episodes, steps, seed) if reuse and out else {}
    todo = [a for a in agents if a.sha256 not in old]
    played = (
        evaluate_policies(env, [a.policy for a in todo], episodes, steps, seed, max_batch, progress)
        if todo
        else []
    )
    device = jax.devices()[0].device_kind
    episodes_of = old | {a.sha256: (*e[:3], device) for a, e in zip(todo, played, strict=True)}
    results = [
        AgentEval(a.label, a.group, str(a.path), a.sha256, a.policy.meta, *episodes_of[a.sha256])
        for a in agents
    ]
    rows, methods = [r.row() for r in results], by_method(results)
    report = markdown(rows, methods, env.name, steps)
    if out is not None:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        tables.write_csv(d / "evaluation.csv", rows)
        tables.write_csv(d / "evaluation_by_method.csv", methods)
        (d / "evaluation.md").write_text(report)
        np.savez(
            d / "episodes.npz",
            agents=np.array([r.label for r in results]),
            returns=np.stack([r.returns for r in results]),
            lengths=np.stack([r.lengths for r in results]),
            terminated=np.stack([r.terminated for r in results]),
        )
        summary = {
            "env": env.name,
            "episodes": episodes,
            "steps": steps,
            "seed": seed,
            "group_by": list(group_by),
            "agents": rows,
            "methods": methods,
        }
        (d / "summary.json").write_text(json.dumps(summary, indent=1))
    return Evaluation(env, results, steps, report, len(agents) - len(todo))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m relayjax.evaluate",
        description="Ordinary evaluation (from d0) of exported policies: return and failure "
        "rate per agent and per method, every agent on the same starts.",
    )
    ap.add_argument(
        "agents",
        nargs="+",
        help="run directories, .policy files, zoo:ENV[/METHOD] or external agents (brax-ppo:PATH, "
        "brax-sac:PATH, MODULE:FUNCTION; relayjax.external)",
    )
    ap.add_argument("--env", help="the env of external agents when no policy file names it")
    ap.add_argument("--episodes", type=int, default=100, help="episodes per agent (100)")
    ap.add_argument("--steps", type=int, default=None, help="episode limit (the env's: 1000)")
    ap.add_argument("--seed", type=int, default=0, help="draws the d0 starts (0)")
    ap.add_argument(
        "--group-by", default="method", help="meta keys naming a method, comma-separated (method)"
    )
    ap.add_argument("--max-batch", type=int, default=8192, help="envs per device call (8192)")
    ap.add_argument("--out", default=None, help="write evaluation.csv / .md, episodes.npz here")
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="keep the episodes --out already holds of these policy files (same env, episodes, "
        "steps, seed) and play only the others",
    )
    ap.add_argument("--no-progress", action="store_true")
    compile_cache.add_argument(ap)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    compile_cache.enable(args.compile_cache)
    try:
        if args.max_batch < 1:
            raise ValueError(f"--max-batch {args.max_batch}; allowed: an int >= 1")
        if args.out:
            outputs.check_writable(args.out)
        ev = evaluate(
            args.agents,
            episodes=args.episodes,
            steps=args.steps,
            seed=args.seed,
            group_by=parse_group_by(args.group_by),
            max_batch=args.max_batch,
            out=args.out,
            progress=not args.no_progress,
            reuse=args.reuse,
            env_name=args.env,
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except OSError as e:  # not writable, a full disk: one line naming the path
        print(f"error: {outputs.os_error_line(e)}", file=sys.stderr)
        return 2
    if ev.reused:
        print(f"reused the episodes of {ev.reused} of {len(ev.results)} agents from {args.out}")
    print(ev.report)
    if args.out:
        print(f"wrote {args.out}/evaluation.csv, evaluation_by_method.csv, evaluation.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
