"""A stranger's controllable states (`StateSet`) and its state file (`save_states` / `load_states`,
read by the naive method too).

The state file
--------------
One `.npz` per stranger, written atomically; n = number of states, M = episodes, L = length,
C = number of checkpoints (`Protocol.checkpoints`, the sorted union of lengths and L):

  snap_qpos, snap_qvel, snap_ctrl, snap_qacc_warmstart, snap_xpos, snap_xquat, snap_obs, snap_t
                         [n, ...]  the states, as `relayjax.envs.Snapshot` fields
  episode          [n] int32    the stranger's episode (0 .. M-1) each state comes from
  time             [n] int32    the state's step in that episode (= snap_t), 1 <= time <= T - L
  rewards_after    [n, L] f32   the stranger's own rewards r_t .. r_{t+L-1} after the state, in
                                its original episode (the STA / naive score is a prefix sum)
  episode_returns  [M] f32      return of every episode (up to termination)
  episode_lengths  [M] int32    steps until termination (T if none)
  kept             [M] bool     the episode is in the top eta by return
  ref_terminated   [n] bool     the stranger's reference replay terminated within L steps
  ref_length       [n] int32    step (1..L) of that termination, L where none
  ref_return       [n] f32      L-step return of the replay, up to termination
  ref_ret_at       [C, n] f32   return over the first c steps (c in checkpoints), up to termination
  ref_ret_through_at [C, n] f32 the same, playing on through terminations
  passed           [n] bool     = ~ref_terminated: the states test agents get by default
  meta             0-d str      json: format, env, agent, algo, seed, policy_file, policy_sha256,
                                protocol (all numbers), n_states, n_candidates_dropped,
                                reference_failure_rate, flagged, flag_reason, checkpoints

`load_states(path, env=None)` returns a `StateSet`; `StateSet.snapshots` is the batched Snapshot.
It checks the file where it is read (opens, fields present, rows agree, snapshots finite, and
with `env` the env's name and shapes), raising a one-line ValueError naming file and field.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np

from relayjax import atomic, statecheck
from relayjax.envs import Env, Snapshot
from relayjax.relay.protocol import Protocol
from relayjax.relay.results import RelayResult
from relayjax.relay.shapes import check_states

STATES_FORMAT = "relayjax.states/1"
SNAP_PREFIX = "snap_"


@dataclasses.dataclass
class StateSet:
    """A stranger's controllable states with everything the state file holds (see the module
    docstring for shapes). `reference` is None until the reference replay has run."""

    snapshots: Snapshot  # numpy leaves, [n, ...]
    episode: np.ndarray
    time: np.ndarray
    rewards_after: np.ndarray
    episode_returns: np.ndarray
    episode_lengths: np.ndarray
    kept: np.ndarray
    meta: dict[str, Any]
    reference: RelayResult | None = None

    def __len__(self) -> int:
        return int(self.time.shape[0])

    @property
    def passed(self) -> np.ndarray:
        """[n] bool: states on which the stranger did not fail in its reference replay."""
        if self.reference is None:
            raise ValueError(f"{self.meta.get('agent')}: no reference replay yet")
        return ~self.reference.terminated

    @property
    def reference_failure_rate(self) -> float:
        """The stranger's own failure rate on its states (nan if it has none)."""
        if self.reference is None:
            raise ValueError(f"{self.meta.get('agent')}: no reference replay yet")
        return float(np.mean(self.reference.terminated)) if len(self) else float("nan")

    @property
    def flagged(self) -> bool:
        return bool(self.meta.get("flagged", False))

    def test_indices(self, protocol: Protocol) -> np.ndarray:
        """Indices of the states test agents get: the passed ones (or all with
        `keep_all_states`), at most `max_states` of them (a random subset, seeded)."""
        idx = np.arange(len(self)) if protocol.keep_all_states else np.flatnonzero(self.passed)
        if protocol.max_states is not None and len(idx) > protocol.max_states:
            rng = np.random.default_rng([protocol.seed, int(self.meta["params_sha256"][:8], 16)])
            idx = np.sort(rng.choice(idx, protocol.max_states, replace=False))
        return idx

    def scores(self, horizon: int) -> np.ndarray:
        """[n]: sum of the stranger's own next `horizon` rewards after each state (STA's score
        with lambda = horizon; 1 <= horizon <= L)."""
        if not 1 <= horizon <= self.rewards_after.shape[1]:
            raise ValueError(f"horizon = {horizon}; allowed: 1 .. {self.rewards_after.shape[1]}")
        return self.rewards_after[:, :horizon].sum(1)


def save_states(path: str | os.PathLike, states: StateSet) -> Path:
    """Write a state file (format in the module docstring) atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {SNAP_PREFIX + k: v for k, v in snap_numpy(states.snapshots).items()}
    arrays.update(
        episode=states.episode,
        time=states.time,
        rewards_after=states.rewards_after,
        episode_returns=states.episode_returns,
        episode_lengths=states.episode_lengths,
        kept=states.kept,
    )
    meta = dict(states.meta)
    if states.reference is not None:
        arrays.update(states.reference.to_arrays("ref_"))
        arrays["ref_return"] = arrays.pop("ref_ret")
        arrays["passed"] = states.passed
        meta["checkpoints"] = list(states.reference.checkpoints)
    arrays["meta"] = np.array(json.dumps({"format": STATES_FORMAT, **meta}, sort_keys=True))
    atomic.savez(path, arrays)
    return path


# the fields of a state file, by what their rows count (see the module docstring)
_PER_STATE = ("episode", "time", "rewards_after")
_PER_EPISODE = ("episode_returns", "episode_lengths", "kept")
_REFERENCE = ("ref_terminated", "ref_length", "ref_return", "passed")
_REFERENCE_AT = ("ref_ret_at", "ref_ret_through_at")


def load_states(path: str | os.PathLike, env: Env | None = None) -> StateSet:
    """Read a state file written by `save_states` (e.g. for the naive method's pool), checked
    where it is read: it opens, its fields are present, their rows agree, the snapshots are
    finite, and (with `env`) of that env's shapes. Errors are one-line ValueErrors naming the
    file and the field (FileNotFoundError where there is none)."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise FileNotFoundError(f"no state file at {path}")
    arrays = statecheck.read_npz(path, "relayjax state file")
    meta = statecheck.read_meta(arrays, where, f"JSON with format {STATES_FORMAT!r}")
    if meta.get("format") != STATES_FORMAT:
        raise ValueError(f"{where}: format {meta.get('format')!r}, expected {STATES_FORMAT!r}")
    snap_fields = [SNAP_PREFIX + f.name for f in dataclasses.fields(Snapshot)]
    statecheck.require(arrays, snap_fields + list(_PER_STATE + _PER_EPISODE), where)
    statecheck.same_rows(arrays, snap_fields + list(_PER_STATE + _REFERENCE), where)
    statecheck.same_rows(arrays, _PER_EPISODE, where)
    for name in snap_fields:
        statecheck.check_field(arrays[name], name, where)
    reference = None
    if "ref_terminated" in arrays:
        statecheck.require(arrays, _REFERENCE + _REFERENCE_AT, where)
        if not isinstance(meta.get("checkpoints"), list) or not meta["checkpoints"]:
            raise ValueError(f"{where}: meta has no 'checkpoints' list for its reference replay")
        want = (len(meta["checkpoints"]), len(arrays["ref_terminated"]))  # [C, n]
        for k in _REFERENCE_AT:
            if arrays[k].shape != want:
                raise ValueError(f"{where}: field {k!r} has shape {arrays[k].shape}; need {want}")
        arrays["ref_ret"] = arrays.pop("ref_return")
        reference = RelayResult.from_arrays(arrays, meta["checkpoints"], "ref_")
    snaps = jax.tree.map(np.asarray, Snapshot.from_numpy(arrays, SNAP_PREFIX))
    if env is not None:
        if meta.get("env") not in (None, env.name):
            raise ValueError(f"{where}: states of env {meta.get('env')!r}, not {env.name!r}")
        check_states(env, snaps, where)
        made_on = meta.get("physics", "jax")  # files from before the physics option: jax
        if made_on != env.physics:
            warnings.warn(
                f"{where}: states generated on {made_on} physics, read for an env on "
                f"{env.physics}: their stored reference replay is {made_on}'s (regenerate them "
                f"on {env.physics} for a reference of its own)",
                stacklevel=2,
            )
    return StateSet(
        snapshots=snaps,
        episode=arrays["episode"],
        time=arrays["time"],
        rewards_after=arrays["rewards_after"],
        episode_returns=arrays["episode_returns"],
        episode_lengths=arrays["episode_lengths"],
        kept=arrays["kept"],
        meta=meta,
        reference=reference,
    )


def snap_numpy(s: Snapshot) -> dict[str, np.ndarray]:
    return {f.name: np.asarray(getattr(s, f.name)) for f in dataclasses.fields(s)}
