"""Each test agent's own falls from d0 beside its relay falls (agents.md)."""

from __future__ import annotations

import json
import math
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np

from relayjax.study.config import LABELS
from relayjax.tables import csv_bool, csv_float

# claim 2's steady-agent check: test agents falling in at most this share of ordinary episodes
STEADY_MAX_FAILURE = 0.10


def relay_of(pairs: list[dict[str, Any]], tests: Collection[str]) -> tuple[float, int]:
    """The relay failure of the test agents `tests`: the mean over stranger groups of the mean
    over their pairs (self pairs left out), as Table 4's cells and the claims weigh groups; and
    how many strangers those pairs came from."""
    mine = [p for p in pairs if p["test"] in tests and not csv_bool(p["self"])]
    means = [
        float(np.mean([csv_float(p["failure_rate"]) for p in mine if p["stranger_group"] == sg]))
        for sg in dict.fromkeys(p["stranger_group"] for p in mine)
    ]
    return (float(np.mean(means)) if means else math.nan), len({p["stranger"] for p in mine})


def buffers_lost(runs: dict[str, Path]) -> dict[str, list[int]]:
    """{agent name: env steps at which its training was resumed with empty buffers} for the
    agents of the given run directories whose runs record such a resume (train's summary.json,
    `buffers_lost`); an agent whose training kept its buffers throughout is not listed."""
    lost: dict[str, list[int]] = {}
    for run in runs.values():
        f = Path(run) / "summary.json"
        if not f.is_file():
            continue
        for row in json.loads(f.read_text()):
            if row.get("buffers_lost"):
                lost[Path(row["policy"]).stem] = [int(x) for x in row["buffers_lost"]]
    return lost


def agent_rows(
    pairs: list[dict[str, Any]],
    evaluation: dict[str, Any],
    lost: dict[str, list[int]] | None = None,
) -> list[dict[str, Any]]:
    """One row per test agent of the matrix that the ordinary stage evaluated: its own ordinary
    failure rate and return from d0 (`evaluation`: relayjax.evaluate's summary.json) beside its
    relay failure (`relay_of`), in the matrix's test-group order, and (`lost`, from
    `buffers_lost`) the env steps at which its training went on with empty buffers. An agent
    high on both falls whatever its start; one high on relay alone is the paper's failure to
    generalise."""
    lost = lost or {}
    own = {a["agent"]: a for a in evaluation.get("agents", [])}
    rows = []
    for t in dict.fromkeys(p["test"] for p in pairs):
        if t not in own:
            continue
        relay, n = relay_of(pairs, [t])
        a = own[t]
        rows.append(
            {
                "agent": t,
                "method": next(p["test_group"] for p in pairs if p["test"] == t),
                "ordinary_failure": float(a["failure_rate"]),
                "ordinary_return": float(a["return_mean"]),
                "relay_failure": relay,
                "strangers": n,
                "steady": float(a["failure_rate"]) <= STEADY_MAX_FAILURE,
                "buffers_lost": " ".join(str(x) for x in lost.get(t, [])),
            }
        )
    return rows


def agents_markdown(env: str, rows: list[dict[str, Any]]) -> str:
    lines = [
        f"**{env}: each test agent's own falls (ordinary, from d0) against its relay falls** "
        f"(relay: mean over stranger groups; steady: ordinary failure <= "
        f"{100 * STEADY_MAX_FAILURE:.0f}%)",
        "",
        "| agent | method | ordinary failure (%) | ordinary return | relay failure (%) | "
        "strangers | steady |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        relay = "-" if not math.isfinite(r["relay_failure"]) else f"{100 * r['relay_failure']:.1f}"
        name = r["agent"] + (" †" if r.get("buffers_lost") else "")
        lines.append(
            f"| {name} | {r['method']} | {100 * r['ordinary_failure']:.1f} | "
            f"{r['ordinary_return']:.0f} | {relay} | {r['strangers']} | "
            f"{'yes' if r['steady'] else 'no'} |"
        )
    marked = [r for r in rows if r.get("buffers_lost")]
    if marked:
        lines += [
            "",
            "† training resumed with empty replay buffers (and STA pool) at env steps "
            + "; ".join(f"{r['agent']}: {r['buffers_lost']}" for r in marked)
            + ": not an uninterrupted run's agent.",
        ]
    return "\n".join(lines) + "\n"


def plot_agents(env: str, rows: list[dict[str, Any]], path: Path) -> Path:
    """Relay failure against ordinary failure, one point per test agent, coloured by method."""
    from relayjax.analysis import plots

    methods = list(dict.fromkeys(r["method"] for r in rows))
    return plots.scatter_xy(
        np.array([100 * r["ordinary_failure"] for r in rows]),
        np.array([100 * r["relay_failure"] for r in rows]),
        np.array([methods.index(r["method"]) for r in rows]),
        [LABELS.get(m, m) for m in methods],
        path,
        xlabel="ordinary failure from d0 (%)",
        ylabel="relay failure from strangers' states (%)",
        title=f"{env}: test agents' own falls vs relay falls (y = x dashed)",
    )
