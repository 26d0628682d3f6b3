"""The agents of a relay matrix: policy files, zoo specs and external agents, each with its
group (its row and column in the tables) and whether it is a stranger."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from relayjax import checkpoint, external
from relayjax.checkpoint import Policy
from relayjax.envs import Env, make_env
from relayjax.relay.protocol import file_sha256
from relayjax.relay.shapes import env_obs_size

# `method` (written by relayjax.train) is the algorithm, or "sta" / "naive" for SAC trained with
# those reset sources: the columns of the paper's tables 1 and 4
DEFAULT_GROUP_BY = ("method",)
_ALGO_ORDER = (
    "sac",
    "naive",
    "sta",
    "td3",
    "ppo",
    "sappo",
    "sa_ppo",
    "sa-ppo",
    "atla",
    "atla_ppo",
    "atla-ppo",
)


@dataclasses.dataclass
class Agent:
    """One policy file taking part in the matrix."""

    path: Path
    sha256: str
    policy: Policy
    label: str  # unique display name
    group: str  # its row / column in the matrix
    stranger: bool  # False for test-only agents

    @property
    def key(self) -> str:
        return self.sha256[:16]

    def provenance(self) -> dict[str, Any]:
        """What summary.json's "agents" records of the agent: label, group, whether a stranger,
        file (or spec), sha256 (its identity in the caches), and `external.provenance`'s kind
        and source file with that file's own sha256."""
        return {
            "label": self.label,
            "group": self.group,
            "stranger": self.stranger,
            "file": str(self.path),
            "sha256": self.sha256,
            **external.provenance(self.policy.meta, self.path, self.sha256),
        }


def group_sort_key(group: str) -> tuple:
    """Tables list methods in the paper's order (SAC, naive, STA, TD3, PPO, ...), others after."""
    base = group.split("+")[0].lower()
    return (_ALGO_ORDER.index(base) if base in _ALGO_ORDER else len(_ALGO_ORDER), group)


def parse_group_by(text: str) -> tuple[str, ...]:
    """`--group-by method,seed` -> ("method", "seed"): the meta keys that name an agent's group."""
    return tuple(k.strip() for k in text.split(",") if k.strip())


def load_agents(
    paths: Sequence[str | os.PathLike],
    test_only: Sequence[str | os.PathLike] = (),
    group_by: Sequence[str] = DEFAULT_GROUP_BY,
    env_name: str | None = None,
) -> tuple[Env, list[Agent]]:
    """Policy files (or directories searched recursively), zoo specs and external agent specs
    (`relayjax.external`: brax-ppo:PATH, MODULE:FUNCTION, ...) -> the env and the agents.
    External agents play in the env of the others, or `env_name`'s.

    Raises ValueError / FileNotFoundError with a one-line message for unknown files, files that
    are not policies, policies of several envs, and policies whose sizes do not fit the env.
    """
    if not paths:
        raise ValueError("no agents given: pass run directories or .policy files")
    given = [(p, True) for p in paths] + [(p, False) for p in test_only]
    theirs = [(str(p), st) for p, st in given if external.is_spec(p)]
    entries = []
    for stranger in (True, False):
        ours = [p for p, st in given if st is stranger and not external.is_spec(p)]
        entries += [(f, stranger) for f in checkpoint.find_policies(ours)]
    agents: list[Agent] = []
    seen: dict[str, Agent] = {}

    def add(path: Any, sha: str, is_stranger: bool, load: Callable[[], Policy]) -> None:
        if sha in seen:  # the same file twice (e.g. a directory and a file in it): once
            seen[sha].stranger |= is_stranger
            return
        pol = load()
        parts = [str(pol.meta[k]) for k in group_by if pol.meta.get(k) not in (None, "")]
        if not parts and tuple(group_by) == DEFAULT_GROUP_BY and pol.meta.get("algo"):
            parts = [str(pol.meta["algo"])]  # policies exported before `method` existed
        if not parts:
            raise ValueError(f"{path}: meta has none of the --group-by keys {list(group_by)}")
        a = Agent(Path(path), sha, pol, pol.name, "+".join(parts), is_stranger)
        seen[sha] = a
        agents.append(a)

    for path, is_stranger in entries:
        add(path, file_sha256(path), is_stranger, lambda p=path: checkpoint.load_policy(p))
    envs: dict[str, list[str]] = {}
    for a in agents:
        envs.setdefault(str(a.policy.meta.get("env")), []).append(a.path.name)
    if env_name is not None and theirs:
        envs.setdefault(env_name, []).append("--env")
    if len(envs) > 1:
        desc = "; ".join(
            f"{e} ({len(v)}: {', '.join(v[:3])}{', ...' if len(v) > 3 else ''})"
            for e, v in envs.items()
        )
        raise ValueError(f"policies are for different envs: {desc}; give one env at a time")
    if not envs:
        raise ValueError("only external agents: name their env (--env ENV)")
    env = make_env(next(iter(envs)))
    for spec, is_stranger in theirs:
        pol, sha = external.load_spec(spec, env)
        add(spec, sha, is_stranger, lambda pol=pol: pol)
    for a in agents:
        m = a.policy.meta
        sizes = (("obs_size", env_obs_size(env)), ("action_size", env.action_size))
        for k, want in sizes:
            if m.get(k) != want:
                raise ValueError(
                    f"{a.path}: policy has {k} {m.get(k)!r} but env {env.name} has {want}"
                )
    # unique labels: a name seen twice gets its hash appended
    counts: dict[str, int] = {}
    for a in agents:
        counts[a.label] = counts.get(a.label, 0) + 1
    for a in agents:
        if counts[a.label] > 1:
            a.label = f"{a.label}@{a.sha256[:8]}"
    if not any(a.stranger for a in agents):
        raise ValueError("no stranger agents: every agent was given with --test-only")
    return env, agents
