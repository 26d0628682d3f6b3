"""Stranger suites: the zoo's shipped controllable states of an env as a named, versioned
benchmark of relay generalisation, and the leaderboard-style table of agents against it.

    python -m relayjax.relay_matrix --test-only AGENT... --protocol zoo:hopper

plays every AGENT (a .policy file, brax-ppo:PATH, MODULE:FUNCTION...; see relayjax.external)
from every state of the suite `zoo:hopper` (each zoo agent of the env is a stranger, its states
those shipped in `relayjax/zoo/hopper/states/`: no stranger episodes are played) and prints
the leaderboard: per test agent, its failure rate over the suite's strangers (mean +- std over
strangers, each stranger's rate over its states) and per stranger method. The suite's version
is a hash of its state files and protocol: two tables with the same version were measured on
the same states, which is what a paper reports relay generalisation against ("relay failure on
zoo:hopper@<version>, L = 200").
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from relayjax.tables import write_csv
from relayjax.zoo import specs as zoo


def suite_name(env: str) -> str:
    return f"{zoo.PREFIX}{env}"


def version(env: str) -> str:
    """The suite's version: 12 hex digits of the hash of its protocol and state files."""
    states = zoo.manifest(env).get("states")
    if not states:
        raise ValueError(f"zoo:{env} ships no state files; it is not a stranger suite")
    files = sorted(f["sha256"] for f in states["files"])
    blob = json.dumps({"protocol": states["protocol"], "files": files}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def describe(env: str) -> dict[str, Any]:
    """The suite's name, version, protocol, strangers and state counts."""
    states = zoo.manifest(env)["states"]
    return {
        "suite": suite_name(env),
        "version": version(env),
        "protocol": states["protocol"],
        "strangers": [f["agent"] for f in states["files"]],
        "n_states": sum(int(f["n_states"]) for f in states["files"]),
    }


def leaderboard(
    pairs: Sequence[dict[str, Any]], tests: Sequence[str], groups: Sequence[str]
) -> list[dict[str, Any]]:
    """One row per test agent (labels `tests`), best first, from a matrix's pair rows
    (`MatrixResult.pairs`): failure rate mean / std over the included strangers, the states it
    played, mean return, and per stranger group (`groups`, in table order) its mean failure
    rate (`failure_<group>`). Rates are fractions."""
    rows = []
    for t in tests:
        mine = [p for p in pairs if p["test"] == t and not p["self"]]
        mine = [p for p in mine if p["n_states"] and math.isfinite(p["failure_rate"])]
        if not mine:
            continue
        rates = np.array([p["failure_rate"] for p in mine])
        row = {
            "agent": t,
            "method": mine[0]["test_group"],
            "strangers": len(mine),
            "states": int(sum(p["n_states"] for p in mine)),
            "failure_mean": float(rates.mean()),
            "failure_std": float(rates.std()),
            "mean_return": float(np.mean([p["mean_return"] for p in mine])),
        }
        for g in groups:
            r = [p["failure_rate"] for p in mine if p["stranger_group"] == g]
            row[f"failure_{g}"] = float(np.mean(r)) if r else float("nan")
        row["file"] = mine[0]["test_file"]
        rows.append(row)
    return sorted(rows, key=lambda r: r["failure_mean"])


def markdown(rows: Sequence[dict[str, Any]], env: str, length: int) -> str:
    """The leaderboard as a markdown table, headed by the suite's name and version."""
    groups = [k[len("failure_") :] for k in (rows[0] if rows else {}) if k.startswith("failure_")]
    groups = [g for g in groups if g not in ("mean", "std")]
    head = [
        f"**Relay failure on {suite_name(env)}@{version(env)} (L = {length}): failure % of "
        "each agent on the suite's strangers' states, mean ± std over strangers**",
        "",
        "| agent | method | failure % | " + " | ".join(f"vs {g}" for g in groups) + " | return |",
        "|---|---|---|" + "---|" * len(groups) + "---|",
    ]
    for r in rows:
        cells = [f"{100 * r[f'failure_{g}']:.1f}" for g in groups]
        head.append(
            f"| {r['agent']} | {r['method']} | {100 * r['failure_mean']:.1f} ± "
            f"{100 * r['failure_std']:.1f} | " + " | ".join(cells) + f" | {r['mean_return']:.0f} |"
        )
    return "\n".join(head) + "\n"


def write(out: Any, rows: Sequence[dict[str, Any]], env: str, length: int) -> str:
    """leaderboard.md / .csv / suite.json into `out`; returns the markdown."""
    from pathlib import Path

    out = Path(out)
    text = markdown(rows, env, length)
    (out / "leaderboard.md").write_text(text)
    write_csv(out / "leaderboard.csv", list(rows))
    (out / "suite.json").write_text(json.dumps(describe(env), indent=1))
    return text
