"""Figure 1: t-SNE of the strangers' states from a relay_matrix directory, with no rollout."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from relayjax.relay import Protocol
from relayjax.study.config import LABELS


def tsne_from_matrix(
    mdir: Path, out: Path, protocol: Protocol, runs: dict[str, Path], per_group: int = 2
) -> list[Path]:
    """Figure 1 from a relay_matrix directory, with no rollout: the states of the best
    `per_group` strangers of each algorithm (by their episodes' mean return), coloured by agent
    and by the cached relay outcome of the best SAC and the best STA agent (by ordinary return;
    NaN = a state the agent was not tested on: its stranger failed it, or its own states)."""
    from relayjax import checkpoint, relay, relay_matrix
    from relayjax.analysis import tsne

    tests = {
        m: max(checkpoint.find_policies([runs[m]]), key=_eval_return)
        for m in ("sac", "sta")
        if m in runs
    }
    stranger_files = [r for m, r in runs.items() if m not in ("sta", "naive")]
    env, agents = relay_matrix.load_agents(stranger_files, test_only=list(tests.values()))
    by_file = {a.path.resolve(): a for a in agents}
    chosen: list[tuple[Any, Any]] = []
    for g in sorted({a.group for a in agents if a.stranger}):
        sets = []
        for a in (a for a in agents if a.stranger and a.group == g):
            p = relay_matrix.states_path(mdir, a, env, protocol)
            if p.is_file():
                sets.append((a, relay.load_states(p, env)))
        chosen += best_strangers(sets, per_group)
    if not chosen:
        raise ValueError(f"no stranger states in {mdir / 'states'}")
    smap = tsne.state_map([s for _, s in chosen], [a.label for a, _ in chosen])
    out.mkdir(parents=True, exist_ok=True)
    paths = [tsne.plot_by_agent(smap, out / "tsne_agents.png")]
    for m, f in tests.items():
        t = by_file[f.resolve()]
        failed = np.full(smap.xy.shape[0], np.nan)
        for g, (a, _) in enumerate(chosen):
            p = relay_matrix.pair_path(mdir, a, t, env, protocol)
            if a is t or not p.is_file():
                continue
            idx, res = relay_matrix.load_pair(p)
            outcome = dict(zip(idx.tolist(), res.failed().astype(float).tolist(), strict=True))
            mask = smap.group == g
            failed[mask] = [outcome.get(int(r), np.nan) for r in smap.row[mask]]
        name = f"{LABELS[m]} {t.label}"
        paths.append(
            tsne.plot_outcome(smap, failed, out / f"tsne_relay_{m}.png", name, protocol.length)
        )
    return paths


def best_strangers(sets: list[tuple[Any, Any]], n: int) -> list[tuple[Any, Any]]:
    """The `n` best of one algorithm's (agent, state set) pairs for Figure 1: strangers the
    protocol kept before flagged ones (a flagged stranger's states were never relay-tested, so
    it would colour nothing in the outcome figures), then by their episodes' mean return;
    empty sets left out."""

    def key(x: tuple[Any, Any]) -> tuple[bool, float]:
        ret = x[1].meta.get("mean_episode_return")
        return x[1].flagged, -(float(ret) if ret is not None else -math.inf)

    return [x for x in sorted(sets, key=key) if len(x[1])][:n]


def _eval_return(policy_file: Path) -> float:
    from relayjax import checkpoint

    v = checkpoint.load_policy(policy_file).meta.get("eval_return")
    return float(v) if v is not None and math.isfinite(float(v)) else -math.inf
