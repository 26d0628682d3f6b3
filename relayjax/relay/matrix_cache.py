"""A relay matrix's caches in its output directory: the strangers' state files (states/) and
the per-pair per-state results (pairs/), their names, and what is done with a damaged one; and
the state files that ship beside a policy (the zoo's)."""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from relayjax import atomic
from relayjax.envs import Env
from relayjax.relay.matrix_agents import Agent
from relayjax.relay.protocol import Protocol
from relayjax.relay.results import RelayResult
from relayjax.relay.states import StateSet, load_states, save_states

PAIRS_FORMAT = "relayjax.pair/1"


def states_file_name(policy_name: str, policy_sha256: str, states_digest: str) -> str:
    """The cache's name of a stranger's state file (the zoo ships its files by it too)."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in policy_name)
    return f"{safe}.{policy_sha256[:16]}.{states_digest}.npz"


def states_path(out: Path, agent: Agent, env: Env, protocol: Protocol) -> Path:
    name = states_file_name(agent.policy.name, agent.sha256, protocol.states_digest(env.name))
    return out / "states" / name


def pair_path(out: Path, stranger: Agent, test: Agent, env: Env, protocol: Protocol) -> Path:
    digest = protocol.pairs_digest(env.name, env.physics)
    return out / "pairs" / f"{stranger.key}-{test.key}-{digest}.npz"


def save_pair(
    path: Path, stranger: Agent, test: Agent, idx: np.ndarray, res: RelayResult, proto: Protocol
) -> None:
    meta = {
        "format": PAIRS_FORMAT,
        "stranger": stranger.label,
        "test": test.label,
        "stranger_sha256": stranger.sha256,
        "test_sha256": test.sha256,
        "checkpoints": list(res.checkpoints),
        "protocol": proto.to_dict(),
    }
    arrays = {"state_index": idx.astype(np.int32), **res.to_arrays()}
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.savez(path, arrays)


_PAIR_HINT = "; delete it and rerun to play the pair again"


def load_pair(path: Path) -> tuple[np.ndarray, RelayResult]:
    """A cached pair file: the stranger's state indices the test agent played [S] and its
    relay results on them; ValueError naming the file where it is damaged."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays["meta"]))
        return arrays["state_index"], RelayResult.from_arrays(arrays, meta["checkpoints"])
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        why = " ".join(str(e).split()) or type(e).__name__
        raise ValueError(f"{path}: damaged cached pair ({why}){_PAIR_HINT}") from None


def set_aside(path: Path, why: str, log: Callable[[str], None]) -> Path:
    """Moves a damaged cache file into `<its folder>.damaged/` beside its folder (kept for a
    look, out of the cache's way) and logs one line naming it; returns where it went."""
    dst = path.parent.with_name(path.parent.name + ".damaged") / path.name
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.replace(path, dst)
    log(f"warning: {' '.join(why.split())}; moved to {dst}, computing it again")
    return dst


def cached_pair_ok(path: Path, log: Callable[[str], None]) -> bool:
    """Whether a readable pair result is cached at `path`; a damaged one is set aside."""
    if not path.is_file():
        return False
    try:
        load_pair(path)
    except ValueError as e:
        set_aside(path, str(e).removesuffix(_PAIR_HINT), log)
        return False
    return True


def cached_states(path: Path, env: Env, log: Callable[[str], None]) -> StateSet | None:
    """The cached state file at `path`, None where there is none; a damaged one (unreadable, or
    not of this env) is set aside, to be generated again."""
    if not path.is_file():
        return None
    try:
        return load_states(path, env)
    except ValueError as e:
        set_aside(path, f"damaged cached states: {e}", log)
        return None


def shipped_states_path(agent: Agent, env: Env, protocol: Protocol) -> Path:
    """Where a state file shipped with a policy lies: in `states/` beside the policy file, named
    as in a matrix's cache (the zoo ships its agents' states so; `relayjax.zoo.add_states`)."""
    return states_path(agent.path.parent, agent, env, protocol)


def copy_shipped_states(part: list[Agent], paths: list[Path], env: Env, protocol: Protocol) -> int:
    """Copies into the cache (`paths`) the shipped state files of the part's strangers that have
    one for this protocol and no cached file yet; returns how many."""
    n = 0
    for a, p in zip(part, paths, strict=True):
        src = shipped_states_path(a, env, protocol)
        if p.is_file() or not src.is_file():
            continue
        s = load_states(src, env)
        if s.meta.get("policy_sha256") != a.sha256:
            raise ValueError(f"{src}: a state file of another policy than {a.path}")
        s.meta["policy_file"] = str(a.path)
        save_states(p, s)
        n += 1
    return n
