"""`zoo:` specs -> the zoo's files: what every tool that takes policies or state files reads.

`zoo:ENV` names every agent of an env's zoo, `zoo:ENV/METHOD` those of one method (`sac`, `sta`,
`ppo`, ...) and `zoo:ENV/AGENT` one agent (`zoo:hopper/sac_s1`). This module reads only the
manifests (`<env>/zoo.json`) and imports nothing else of relayjax, so that `checkpoint` and
`relay_matrix` can resolve specs while the zoo's own tools (`relayjax.zoo`) use them in turn.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ZOO_DIR = Path(__file__).resolve().parent
MANIFEST = "zoo.json"
PREFIX = "zoo:"


def envs(zoo_dir: str | os.PathLike = ZOO_DIR) -> list[str]:
    """Envs that have agents in the zoo, sorted."""
    return sorted(p.parent.name for p in Path(zoo_dir).glob(f"*/{MANIFEST}"))


def manifest(env: str, zoo_dir: str | os.PathLike = ZOO_DIR) -> dict[str, Any]:
    """The env's manifest (see relayjax.zoo); ValueError naming the zoo's envs if none."""
    path = Path(zoo_dir) / env / MANIFEST
    if not path.is_file():
        have = ", ".join(envs(zoo_dir)) or "nothing"
        raise ValueError(f"no zoo for env {env!r}; the zoo has: {have}")
    return json.loads(path.read_text())


def _agents(env: str, which: str | None, zoo_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """The manifest entries of the env's agents: all, or those of one method, or one agent."""
    entries = manifest(env, zoo_dir)["agents"]
    if which is None:
        return entries
    chosen = [a for a in entries if a["method"] == which]
    chosen = chosen or [a for a in entries if Path(a["file"]).stem == which]
    if not chosen:
        methods = ", ".join(sorted({a["method"] for a in entries}))
        names = ", ".join(Path(a["file"]).stem for a in entries)
        raise ValueError(f"zoo:{env} has no {which!r} agents; methods: {methods}; agents: {names}")
    return chosen


def policy_files(
    env: str, which: str | None = None, zoo_dir: str | os.PathLike = ZOO_DIR
) -> list[Path]:
    """The env's policy files in the manifest's order: all, or those of one method (`which` =
    "sac", "sta", ...), or one agent (`which` = its file's stem, e.g. "sac_s1")."""
    return [Path(zoo_dir) / env / a["file"] for a in _agents(env, which, zoo_dir)]


def protocol_fields(env: str, zoo_dir: str | os.PathLike = ZOO_DIR) -> dict[str, Any]:
    """The fields of the relay Protocol the env's shipped state files were made with
    (`relay.Protocol(**fields)`); ValueError if the env ships none."""
    states = manifest(env, zoo_dir).get("states")
    if not states:
        raise ValueError(f"zoo:{env} ships no state files (python -m relayjax.zoo states)")
    return dict(states["protocol"])


def state_files(
    env: str, which: str | None = None, zoo_dir: str | os.PathLike = ZOO_DIR
) -> list[Path]:
    """The shipped state files of the agents `policy_files(env, which)` names, in its order
    (made with `protocol_fields(env)`); ValueError if the env ships none."""
    protocol_fields(env, zoo_dir)  # the error if there are none
    of_agent = {e["agent"]: e["file"] for e in manifest(env, zoo_dir)["states"]["files"]}
    chosen = _agents(env, which, zoo_dir)
    lacking = [a["file"] for a in chosen if a["file"] not in of_agent]
    if lacking:
        raise ValueError(
            f"zoo:{env}: no state files for {', '.join(lacking)} (python -m relayjax.zoo states)"
        )
    return [Path(zoo_dir) / env / of_agent[a["file"]] for a in chosen]


def is_spec(path: str | os.PathLike) -> bool:
    return str(path).startswith(PREFIX)


def resolve(spec: str) -> list[Path]:
    """`zoo:ENV`, `zoo:ENV/METHOD` or `zoo:ENV/AGENT` (e.g. zoo:hopper/sac_s1) -> policy files."""
    if not is_spec(spec):
        raise ValueError(
            f"{spec!r} is not a zoo spec; allowed: zoo:ENV, zoo:ENV/METHOD, zoo:ENV/AGENT"
        )
    env, _, which = spec[len(PREFIX) :].partition("/")
    return policy_files(env, which or None)


def expand_state_files(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """State file arguments -> files: `zoo:ENV[/METHOD|/AGENT]` names the zoo's shipped state
    files of those agents (e.g. `train --init-states zoo:hopper/sac`), anything else is a path."""
    out: list[Path] = []
    for p in paths:
        if is_spec(p):
            env, _, which = str(p)[len(PREFIX) :].partition("/")
            out += state_files(env, which or None)
        else:
            out.append(Path(p))
    return out
