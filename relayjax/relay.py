"""Relay evaluation (paper sec. 2): a stranger agent's controllable states, its own reference
replay of them, and test agents that take over from them.

The protocol (`Protocol`; defaults are the paper's numbers, every one is a parameter)
------------------------------------------------------------------------------------
1. The stranger plays M = 200 episodes of T = 1000 steps from d0 with its deterministic policy
   (all M at once, one vmapped scan; several strangers of one architecture at once too).
2. The top eta = 0.5 of the episodes by return are kept.
3. From each kept episode K = 5 states s_t with 1 <= t <= T - L (L = 500) are sampled. The
   paper's definition of a controllable state also asks that the stranger played on for L steps
   after it, so a sampled state counts only if the stranger did not terminate in steps
   t .. t+L-1 of that episode. To get K such states without keeping all T snapshots on the
   device, `oversample * K` candidate times are drawn per episode before the rollout (a random
   order, without replacement), only those are snapshotted, and the first K valid candidates in
   draw order are kept: a uniform sample of the valid times. (GPU memory: the candidate buffer is
   [S, M, oversample*K] snapshots, ~7 MB for one Humanoid stranger, plus the [T, S, M] rewards.)
4. Reference replay: the stranger restarts from each of its states and plays L steps. Its
   failure rate is the "reference" column of the paper's Table 1. Replays need not be bit-exact
   on a GPU (another batch shape fuses differently; see relayjax.envs), which is why it is
   measured rather than assumed. A stranger whose reference failure rate is above
   `max_reference_failure` (20%), or that has no controllable state, is flagged: a poor source.
5. Test agents restart from the stranger's states and play L steps. By default they get only the
   states the stranger passed in its reference replay (`keep_all_states=False`), at most
   `max_states` of them.

Failure = the simulator's own termination (unhealthy, or non-finite physics) within L steps after
take-over. Physics keeps running after a termination, so the same L-step run also answers every
shorter L' <= L (`Protocol.lengths`, default 50/100/200/500) and the appendix variant "failure =
L-step return below a threshold" (`Protocol.thresholds`, default 500/1000/1500), where the return
is summed playing on through terminations.

State files (`save_states` / `load_states`, read by the naive method too)
--------------------------------------------------------------------------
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

How it runs
-----------
Relay runs go through one jitted kernel: P stacked policies x B states as ONE flat batch of
P * B envs (the physics program is that of plain vectorised stepping at that batch; only the
policy MLPs are vmapped over the P params), restored from snapshots, stepped L steps by
`rollout.unroll`. Host loops feed it fixed [P, chunk] shapes (padding the last chunk), so a run
of any size compiles once per (architecture, P, chunk, L), and dispatch the next chunk before
reading the previous one back. A row's floats can depend on its position in the batch (seen on
the CPU at float-rounding level: SIMD lanes vs remainder), so callers that need bit-identical
reruns (relay_matrix's resume) keep the row layout canonical. A program's XLA compile can run on a
background thread while other work runs (`precompile_relay`): relay_matrix compiles the relay
program while the device plays the strangers' episodes. Generation itself is two programs: the
episodes' d0 starts (brax resets, each a forward pass) as snapshots, and the episodes played from
those restored starts; the second, larger one compiles on a thread while the first compiles and
runs, and neither carries a second copy of the physics. Tracing is Python and holds the GIL, so
programs traced on several threads take turns: the generation program, on a cold matrix's
critical path, is traced and lowered first, and the other two are traced during its compile.

On several devices (`jax.devices()`, every host's after `jax.distributed.initialize()`), each
relay chunk's state axis and each generation call's episode axis are split over them
(`relayjax.sharding`): the chunk is padded to a multiple of the device count and the kernel is
one jitted `shard_map` in which every device runs the same program on its share of the rows,
with no communication. Each device then runs the program at a smaller batch, which XLA may
compile differently (see above): on the CPU, short runs give the same terminations and steps of
failure as one device, returns up to rounding (tests/test_sharding.py), but over hundreds of steps
a chaotic env amplifies the rounding: the zoo's Walker2d matrix (L = 500) on 2 CPU devices
differs from 1 device's in the failure rate of 5 of its 12 pairs, by 1-2 of 50 states, and in
every pair's mean return, by up to 6%. A matrix is reproducible at a fixed device count; with
one device the kernels run exactly as before.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import atomic, checkpoint, rollout, sharding, statecheck
from relayjax.checkpoint import Policy, PolicyStack
from relayjax.envs import Env, Snapshot, make_env, snapshot

STATES_FORMAT = "relayjax.states/1"
SNAP_PREFIX = "snap_"
# bump when the meaning of cached state files or pair results changes
# 2: strangers' PRNG keys come from their params (checkpoint.params_sha256), not the file's hash
CACHE_VERSION = 2


@dataclasses.dataclass(frozen=True)
class Protocol:
    """The numbers of relay evaluation. Defaults: the paper (sec. 2.3 and the appendix tables)."""

    episodes: int = 200  # M: stranger episodes per stranger
    horizon: int = 1000  # T: steps per stranger episode
    eta: float = 0.5  # fraction of episodes kept, by return
    states_per_episode: int = 5  # K
    length: int = 500  # L: steps a test agent must play after take-over
    lengths: tuple[int, ...] = (50, 100, 200, 500)  # shorter L' answered from the same run
    thresholds: tuple[float, ...] = (500.0, 1000.0, 1500.0)  # failure = L-step return < thr
    max_reference_failure: float = 0.2  # strangers above this own failure rate are flagged
    keep_all_states: bool = False  # test agents also get states the stranger failed itself
    max_states: int | None = None  # at most this many states per stranger for test agents
    oversample: int = 4  # candidate times drawn per kept state (see the module docstring)
    require_survival: bool = True  # False: any t <= T-L, even after the stranger terminated
    seed: int = 0

    def __post_init__(self) -> None:
        def bad(name: str, value: Any, allowed: str) -> ValueError:
            return ValueError(f"Protocol.{name} = {value!r}; allowed: {allowed}")

        if self.episodes < 1:
            raise bad("episodes", self.episodes, "an int >= 1")
        if not 0.0 < self.eta <= 1.0:
            raise bad("eta", self.eta, "0 < eta <= 1")
        if not 1 <= self.length < self.horizon:
            raise bad("length", self.length, f"1 <= L < horizon ({self.horizon})")
        if not 1 <= self.states_per_episode <= self.horizon - self.length:
            raise bad(
                "states_per_episode",
                self.states_per_episode,
                f"1 <= K <= horizon - length ({self.horizon - self.length})",
            )
        bad_lengths = [x for x in self.lengths if not 1 <= x <= self.length]
        if bad_lengths:
            raise bad("lengths", self.lengths, f"each in 1 .. length ({self.length})")
        if not all(math.isfinite(t) for t in self.thresholds):
            raise bad("thresholds", self.thresholds, "finite numbers")
        if self.oversample < 1:
            raise bad("oversample", self.oversample, "an int >= 1")
        if self.max_states is not None and self.max_states < 1:
            raise bad("max_states", self.max_states, "None or an int >= 1")
        # normalise sequences to tuples so that the protocol stays hashable
        object.__setattr__(self, "lengths", tuple(int(x) for x in self.lengths))
        object.__setattr__(self, "thresholds", tuple(float(x) for x in self.thresholds))

    @property
    def checkpoints(self) -> tuple[int, ...]:
        """Steps at which returns are recorded: every L' in `lengths`, and L."""
        return tuple(sorted(set(self.lengths) | {self.length}))

    @property
    def episodes_kept(self) -> int:
        return max(1, int(self.eta * self.episodes + 0.5))

    @property
    def candidates(self) -> int:
        """Candidate times snapshotted per episode."""
        return min(self.oversample * self.states_per_episode, self.horizon - self.length)

    def states_digest(self, env_name: str) -> str:
        """Hash of everything a state file depends on (besides the stranger's policy file)."""
        keys = ("episodes", "horizon", "eta", "states_per_episode", "length", "oversample")
        keys += ("require_survival", "seed")
        d = {k: getattr(self, k) for k in keys}
        return _digest({"v": CACHE_VERSION, "env": env_name, "cp": self.checkpoints, **d})

    def pairs_digest(self, env_name: str) -> str:
        """Hash of everything one (stranger, test agent) result depends on, besides the two
        policy files. Thresholds are left out: they are applied to the stored returns."""
        d = {"keep_all_states": self.keep_all_states, "max_states": self.max_states}
        return _digest({"states": self.states_digest(env_name), **d})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes (the identity of a policy in every cache key)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# --------------------------------------------------------------------------------------------
# Results


@dataclasses.dataclass
class RelayResult:
    """Outcomes of L-step runs from given states, numpy arrays. Leading axes `...` are [P]
    (agents) for `relay_evaluate`, none for one agent's row (`result[i]`).

    terminated      [..., N] bool   terminated within L steps (the paper's failure)
    length          [..., N] int32  step (1..L) of the first termination, L where none
    ret             [..., N] f32    L-step return, up to termination
    ret_at          [..., C, N] f32 return over the first c steps (c in `checkpoints`), up to
                                    termination
    ret_through_at  [..., C, N] f32 the same, playing on through terminations (appendix variant)
    """

    terminated: np.ndarray
    length: np.ndarray
    ret: np.ndarray
    ret_at: np.ndarray
    ret_through_at: np.ndarray
    checkpoints: tuple[int, ...]

    @property
    def num_steps(self) -> int:
        return max(self.checkpoints)

    @property
    def failure_step(self) -> np.ndarray:
        """Step (1..L) of the first termination, -1 where the run did not terminate."""
        return np.where(self.terminated, self.length, -1)

    def __getitem__(self, i: Any) -> RelayResult:
        """The rows of agent(s) i (indexing the leading agent axis)."""
        f = lambda x: x[i]  # noqa: E731
        return dataclasses.replace(self, **{k: f(getattr(self, k)) for k in _RESULT_ARRAYS})

    def select(self, idx: Any) -> RelayResult:
        """The results on states `idx` (indexing the last, state axis)."""
        f = lambda x: x[..., idx]  # noqa: E731
        return dataclasses.replace(self, **{k: f(getattr(self, k)) for k in _RESULT_ARRAYS})

    def _cp(self, steps: int | None) -> int:
        steps = self.num_steps if steps is None else int(steps)
        if steps not in self.checkpoints:
            raise ValueError(f"returns recorded at {self.checkpoints} steps, not at {steps}")
        return self.checkpoints.index(steps)

    def failed(self, steps: int | None = None) -> np.ndarray:
        """[..., N] bool: terminated within `steps` (any L' <= L; default L) steps."""
        steps = self.num_steps if steps is None else int(steps)
        if not 1 <= steps <= self.num_steps:
            raise ValueError(f"steps = {steps}; allowed: 1 .. {self.num_steps}")
        return self.terminated & (self.length <= steps)

    def returns(self, steps: int | None = None) -> np.ndarray:
        """[..., N]: return over the first `steps` steps (a checkpoint), up to termination."""
        return self.ret_at[..., self._cp(steps), :]

    def returns_through(self, steps: int | None = None) -> np.ndarray:
        """[..., N]: return over the first `steps` steps, playing on through terminations."""
        return self.ret_through_at[..., self._cp(steps), :]

    def failed_by_return(self, threshold: float, steps: int | None = None) -> np.ndarray:
        """[..., N] bool: appendix variant, the return playing on through terminations over
        `steps` (default L) steps is below `threshold`."""
        return self.returns_through(steps) < threshold

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        return {prefix + k: np.asarray(getattr(self, k)) for k in _RESULT_ARRAYS}

    @classmethod
    def from_arrays(cls, arrays: Any, checkpoints: Sequence[int], prefix: str = "") -> RelayResult:
        return cls(
            **{k: np.asarray(arrays[prefix + k]) for k in _RESULT_ARRAYS},
            checkpoints=tuple(int(c) for c in checkpoints),
        )

    @classmethod
    def concatenate(cls, parts: Sequence[RelayResult], axis: str = "agents") -> RelayResult:
        """Join results along the agent axis (`axis='agents'`) or the state axis ('states')."""
        if axis not in ("agents", "states"):
            raise ValueError(f"axis = {axis!r}; allowed: 'agents', 'states'")
        cps = parts[0].checkpoints
        out = {}
        for k in _RESULT_ARRAYS:
            xs = [getattr(p, k) for p in parts]
            out[k] = np.concatenate(xs, 0 if axis == "agents" else -1)
        return cls(**out, checkpoints=cps)


_RESULT_ARRAYS = ("terminated", "length", "ret", "ret_at", "ret_through_at")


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
    arrays = {SNAP_PREFIX + k: v for k, v in _snap_numpy(states.snapshots).items()}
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


def _snap_numpy(s: Snapshot) -> dict[str, np.ndarray]:
    return {f.name: np.asarray(getattr(s, f.name)) for f in dataclasses.fields(s)}


# --------------------------------------------------------------------------------------------
# Jitted kernels. Static arguments (env, architecture, sizes) are hashable, so jax's own cache
# keeps one compiled program per shape; the host loops below keep shapes fixed to reuse it.


def _grouped_act(arch: tuple, params: Any, normalizer: Any, groups: int) -> Callable:
    """obs [G * B, O] -> actions [G * B, A], rows g * B .. (g + 1) * B - 1 acting with policy g.

    The physics runs on one flat batch of G * B envs, exactly the program of plain vectorised
    stepping at that batch; only the policy networks are vmapped over the G stacked params."""
    act = checkpoint.act_of_arch(arch)

    def f(obs: jax.Array) -> jax.Array:
        o = obs.reshape((groups, -1) + obs.shape[1:])
        return jax.vmap(act)(params, normalizer, o).reshape((obs.shape[0], -1))

    return f


def _flat(tree: Any, lead: int = 2) -> Any:
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[lead:]), tree)


def _relay_rows(
    params: Any,
    normalizer: Any,
    snaps: Snapshot,
    *,
    env: Env,
    arch: tuple,
    num_steps: int,
    checkpoints: tuple[int, ...],
) -> rollout.Unroll:
    """The relay program on [P, B] states (all of them, or one device's share of them)."""
    p, b = snaps.t.shape
    start = jax.vmap(env.restore)(_flat(snaps))
    act = _grouped_act(arch, params, normalizer, p)
    u = rollout.unroll(env, act, start, num_steps, checkpoints)
    per = lambda x: x.reshape(x.shape[:-1] + (p, b))  # noqa: E731
    return rollout.Unroll(
        ret=per(u.ret),
        length=per(u.length),
        terminated=per(u.terminated),
        ret_at=jnp.moveaxis(per(u.ret_at), 0, 1),
        ret_through_at=jnp.moveaxis(per(u.ret_through_at), 0, 1),
    )


@functools.partial(jax.jit, static_argnames=("env", "arch", "num_steps", "checkpoints", "mesh"))
def _relay_kernel(
    params: Any,
    normalizer: Any,
    snaps: Snapshot,
    *,
    env: Env,
    arch: tuple,
    num_steps: int,
    checkpoints: tuple[int, ...],
    mesh: jax.sharding.Mesh | None = None,
) -> rollout.Unroll:
    """params / normalizer stacked [P]; snaps [P, B] (agent p runs from its own row of states)
    -> Unroll with [P, B] fields ([P, C, B] for ret_at / ret_through_at).

    With a `mesh` (relayjax.sharding.state_mesh) the state axis B (a multiple of the mesh size)
    is split over its devices: each runs the same program on [P, B / D] states, params
    replicated, with no communication; the outputs stay split along B."""
    run = functools.partial(
        _relay_rows, env=env, arch=arch, num_steps=num_steps, checkpoints=checkpoints
    )
    if mesh is None:
        return run(params, normalizer, snaps)
    rows = jax.sharding.PartitionSpec(None, sharding.STATE_AXIS)
    at = jax.sharding.PartitionSpec(None, None, sharding.STATE_AXIS)
    whole = jax.sharding.PartitionSpec()
    out = rollout.Unroll(ret=rows, length=rows, terminated=rows, ret_at=at, ret_through_at=at)
    # check_vma=False: MJX's solver has lax.conds whose branches mix per-device and replicated
    # values; every value here is per device anyway (no collectives), so nothing is lost
    split = jax.shard_map(
        run, mesh=mesh, in_specs=(whole, whole, rows), out_specs=out, check_vma=False
    )
    return split(params, normalizer, snaps)


def _relay_statics(
    env: Env, meta: dict[str, Any], length: int, checkpoints: Sequence[int], mesh: Any
) -> dict[str, Any]:
    """The static arguments of `_relay_kernel` for a stack and an L: one place, so that a
    program compiled ahead (`precompile_relay`) is the one the host loop then calls."""
    cps = tuple(sorted(set(int(c) for c in checkpoints) | {int(length)}))
    return dict(
        env=env, arch=checkpoint.arch_of(meta), num_steps=int(length), checkpoints=cps, mesh=mesh
    )


def precompile_relay(
    env: Env,
    stack: PolicyStack,
    rows: int,
    length: int,
    checkpoints: Sequence[int] = (),
    devices: Sequence[Any] | None = None,
) -> Future:
    """Compile, on a background thread, the relay program that
    `iter_relay_chunks(env, stack, ..., length, checkpoints, chunk=rows)` will run, so that its
    XLA compile (tens of seconds for Humanoid) overlaps other work, such as the strangers'
    episodes running on the device. The compiled program lands in jax's in-memory cache and the
    first chunk then starts at once. Returns a Future: `.result()` waits, re-raises any error
    and gives the `time.perf_counter()` at which the compile finished; wait for it before the
    first chunk, or that call compiles the same program a second time.

    On several `devices` (default: `jax.devices()`) it is the sharded program, at the layout
    iter_relay_chunks gives its inputs: params replicated, states split along their rows.
    """
    mesh = sharding.state_mesh(devices)
    lead = (len(stack), sharding.padded_size(int(rows), sharding.num_devices(mesh)))
    statics = _relay_statics(env, stack.meta, length, checkpoints, mesh)
    params, normalizer = stack.params, stack.normalizer
    split = None
    if mesh is not None:
        whole, split = _relay_placements(mesh)
        params, normalizer = _abstract((params, normalizer), (), 0, whole)
    snaps = _abstract(env.snapshot_spec(), lead, 0, split)
    return _compile_in_background(
        "relay-precompile", _relay_kernel, params, normalizer, snaps, **statics
    )


def _abstract(tree: Any, lead: tuple[int, ...], drop: int = 0, placed: Any = None) -> Any:
    """The leaves' shapes and dtypes with their first `drop` axes replaced by `lead` (and, with
    `placed`, that sharding: an input's layout as a call on a mesh will see it)."""
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(lead + x.shape[drop:], x.dtype, sharding=placed), tree
    )


def _replicated(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    """Whole on every device of the mesh (the relay programs' params and generation inputs)."""
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def _relay_placements(mesh: jax.sharding.Mesh) -> tuple[Any, Any]:
    """The relay program's input layout on a mesh, for the host loop and the compile ahead
    alike: (params / normalizer replicated, states [P, B, ...] split along B)."""
    return _replicated(mesh), sharding.leading_axis_sharding(mesh, ndim_before=1)


def _compile_in_background(
    name: str, jitted: Any, *args: Any, lower_here: bool = False, **statics: Any
) -> Future:
    """XLA-compile `jitted` at these (abstract or concrete) arguments on a daemon thread; the
    program lands in jax's in-memory cache, so a later call with the same signature runs at once.
    The XLA compile releases the GIL, so it overlaps the caller's own compiles and device work;
    the trace and lowering before it are Python and hold the GIL, so programs traced on several
    threads at once take turns. `lower_here` traces and lowers on the calling thread before the
    thread starts: a program on the critical path then reaches its XLA compile first. The
    Future's result is the `time.perf_counter()` at which the compile finished."""
    fut: Future = Future()
    lowered = None
    if lower_here:
        try:
            lowered = jitted.lower(*args, **statics)
        except BaseException as e:  # reported through the Future, as from the thread
            fut.set_exception(e)
            return fut

    def work() -> None:
        try:
            (lowered if lowered is not None else jitted.lower(*args, **statics)).compile()
            fut.set_result(time.perf_counter())
        except BaseException as e:  # handed to the waiting caller
            fut.set_exception(e)

    threading.Thread(target=work, name=name, daemon=True).start()
    return fut


def episode_keys(key: jax.Array, episodes: int) -> tuple[jax.Array, jax.Array]:
    """A stranger's key -> (d0 reset keys [M], candidate-time keys [M]) of its M episodes."""
    k_reset, k_times = jax.random.split(key)
    return jax.random.split(k_reset, episodes), jax.random.split(k_times, episodes)


@functools.partial(jax.jit, static_argnames=("env", "episodes"))
def _d0_kernel(keys: jax.Array, *, env: Env, episodes: int) -> tuple[Snapshot, jax.Array]:
    """S strangers' keys [S] -> the d0 starts of their M episodes as snapshots [S, M] (t = 0)
    and the episodes' candidate-time keys [S, M].

    A program of its own, not the first lines of the generation program: brax's reset runs a
    full MJX forward pass, which would otherwise be compiled into the generation program beside
    the step's own. Restoring a snapshot is exact (relayjax.envs), so the episodes are the same;
    this smaller program compiles alongside the generation program (`sample_states`)."""
    reset_keys, time_keys = jax.vmap(lambda k: episode_keys(k, episodes))(keys)  # [S, M, 2]
    snaps = jax.vmap(lambda k: snapshot(env.reset(k), 0))(_flat(reset_keys))
    per = lambda x: x.reshape(reset_keys.shape[:2] + x.shape[1:])  # noqa: E731
    return jax.tree.map(per, snaps), time_keys


def _generate_rows(
    params: Any,
    normalizer: Any,
    starts: Snapshot,
    time_keys: jax.Array,
    *,
    env: Env,
    arch: tuple,
    horizon: int,
    candidates: int,
    length: int,
) -> dict[str, Any]:
    """The generation program on S strangers x m episodes (d0 snapshots and keys [S, m]: all M
    episodes, or one device's share of them), as one flat batch of S * m envs."""
    spec = env.snapshot_spec()
    s, m, c = time_keys.shape[0], time_keys.shape[1], candidates
    n = s * m
    start = jax.vmap(env.restore)(_flat(starts))
    n_times = horizon - length

    def draw(k):
        return jax.random.choice(k, n_times, (c,), replace=False).astype(jnp.int32) + 1

    times = jax.vmap(draw)(_flat(time_keys))  # [S * m, C]
    buf0 = jax.tree.map(lambda x: jnp.zeros((n, c) + x.shape, x.dtype), spec)
    rows = jnp.arange(n)

    def tap(buf, i, state, nxt, term):
        # candidate times of one episode are distinct, so at most one slot is hit per row:
        # a gather/scatter of S * m rows instead of a select over the whole [S * m, C] buffer
        hit = times == i
        slot = jnp.argmax(hit, 1)
        any_hit = jnp.any(hit, 1)
        snap = snapshot(state, jnp.full((n,), i, jnp.int32))

        def put(b, x):
            old = b[rows, slot]
            mask = any_hit.reshape((n,) + (1,) * (x.ndim - 1))
            return b.at[rows, slot].set(jnp.where(mask, x, old))

        return jax.tree.map(put, buf, snap), nxt.reward

    act = _grouped_act(arch, params, normalizer, s)
    u, buf, rewards = rollout.unroll_tapped(env, act, start, horizon, (), tap, buf0)
    per = lambda x: x.reshape((s, m) + x.shape[1:])  # noqa: E731
    return {
        "returns": per(u.ret),
        "lengths": per(u.length),
        "terminated": per(u.terminated),
        "times": per(times),
        "snaps": jax.tree.map(per, buf),
        "rewards": jnp.moveaxis(rewards.reshape((horizon, s, m)), 1, 0),
    }


# The generation program runs once per batch of strangers (seconds of device time), and on a
# GPU its compile is on the critical path of a cold matrix: with XLA's GEMM autotuning off
# everywhere, the cold 10 x 10 Humanoid's generation took ~4 s less (H100, 2026-12-17) while
# the relay evaluation ran 4% slower. So only the generation goes without it; the relay
# program, which runs for most of a matrix's time, keeps it. (Ignored on the CPU.)
_GENERATE_COMPILER_OPTIONS = {"xla_gpu_autotune_level": 0}
_GENERATE_STATICS = ("env", "arch", "horizon", "candidates", "length", "mesh")


@functools.partial(
    jax.jit, static_argnames=_GENERATE_STATICS, compiler_options=_GENERATE_COMPILER_OPTIONS
)
def _generate_kernel(
    params: Any,
    normalizer: Any,
    starts: Snapshot,
    time_keys: jax.Array,
    *,
    env: Env,
    arch: tuple,
    horizon: int,
    candidates: int,
    length: int,
    mesh: jax.sharding.Mesh | None = None,
) -> dict[str, Any]:
    """S strangers (params [S]) each play M episodes of `horizon` steps from their d0 starts
    (`_d0_kernel`: snapshots and candidate-time keys [S, M]), as one flat batch of S * M envs.
    Returns per stranger: returns / lengths / terminated [S, M], candidate times [S, M, C]
    (drawn in random order from 1 .. horizon - length), their snapshots [S, M, C, ...] and the
    per-step rewards [S, T, M].

    With a `mesh` (relayjax.sharding.state_mesh) the episode axis is split over its devices
    (padded with copies of episode 0 to a multiple of the device count, dropped afterwards);
    every episode keeps its own start and keys, so the episodes are the same as on one device."""
    run = functools.partial(
        _generate_rows, env=env, arch=arch, horizon=horizon, candidates=candidates, length=length
    )
    if mesh is None:
        return run(params, normalizer, starts, time_keys)
    episodes = time_keys.shape[1]
    padded = sharding.padded_size(episodes, sharding.num_devices(mesh))
    if padded > episodes:
        pad = jnp.concatenate([jnp.arange(episodes), jnp.zeros(padded - episodes, jnp.int32)])
        starts, time_keys = jax.tree.map(lambda x: x[:, pad], (starts, time_keys))
    eps = jax.sharding.PartitionSpec(None, sharding.STATE_AXIS)  # [S, M, ...] along M
    whole = jax.sharding.PartitionSpec()
    out_specs = dict.fromkeys(("returns", "lengths", "terminated", "times", "snaps"), eps)
    out_specs["rewards"] = jax.sharding.PartitionSpec(None, None, sharding.STATE_AXIS)  # [S, T, M]
    split = jax.shard_map(  # check_vma=False: see _relay_kernel
        run, mesh=mesh, in_specs=(whole, whole, eps, eps), out_specs=out_specs, check_vma=False
    )
    res = split(params, normalizer, starts, time_keys)
    if padded > episodes:
        cut = lambda x: x[:, :episodes]  # noqa: E731
        res = {k: jax.tree.map(cut, v) for k, v in res.items() if k != "rewards"} | {
            "rewards": res["rewards"][:, :, :episodes]
        }
    return res


# --------------------------------------------------------------------------------------------
# Host loops


@functools.lru_cache(maxsize=16)
def env_obs_size(env: Env) -> int:
    """`env.obs_size` without its cost: brax's `observation_size` runs a reset op by op (each op
    compiled on its own: a minute or more on a busy CPU); an abstract trace gives the same number
    in about a second. Memoised per env (Env hashes by name and options): a pure function."""
    return int(jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1])


def _check_fits(env: Env, meta: dict[str, Any], name: str) -> None:
    for key, want in (("env", env.name), ("obs_size", env_obs_size(env))):
        if meta.get(key) != want:
            raise ValueError(f"policy {name}: {key} = {meta.get(key)!r}, but env has {want!r}")
    if meta.get("action_size") != env.action_size:
        got = meta.get("action_size")
        raise ValueError(f"policy {name}: action_size = {got!r}, env has {env.action_size}")


def snapshot_shapes(env: Env) -> dict[str, tuple[int, ...]]:
    """Each Snapshot field's shape per state for the env. From the model's sizes (the layout of
    relayjax.envs.Snapshot), not from env.snapshot_spec(), which traces a reset: seconds per
    call on a CPU."""
    sys_ = env.brax_env.sys
    nb = int(sys_.nbody) - 1
    return {
        "qpos": (int(sys_.nq),),
        "qvel": (int(sys_.nv),),
        "ctrl": (int(sys_.nu),),
        "qacc_warmstart": (int(sys_.nv),),
        "xpos": (nb, 3),
        "xquat": (nb, 4),
        "obs": (env_obs_size(env),),
        "t": (),
    }


def check_states(env: Env, snaps: Snapshot, where: str = "states") -> None:
    """Snapshots [n] of the env's shapes; `where` (a file) is named in the error."""
    for name, shape in snapshot_shapes(env).items():
        got = tuple(np.shape(getattr(snaps, name))[1:])
        if got != shape:
            raise ValueError(
                f"{where}: field {name} has shape {got} per state; env {env.name} has {shape}"
            )


def _pad_rows(arrays: dict[str, np.ndarray], idx: np.ndarray, size: int) -> dict[str, np.ndarray]:
    # pad a chunk by repeating its first row: keeps one compiled shape; padded rows are dropped
    if len(idx) < size:
        idx = np.concatenate([idx, np.full(size - len(idx), idx[0] if len(idx) else 0)])
    return {k: v[idx] for k, v in arrays.items()}


def _default_chunk(num_agents: int, num_rows: int, max_batch: int) -> int:
    return max(1, min(max_batch // max(num_agents, 1), max(num_rows, 1)))


def iter_relay_chunks(
    env: Env,
    stack: PolicyStack,
    states: Snapshot | Sequence[Snapshot],
    length: int,
    checkpoints: Sequence[int] = (),
    chunk: int | None = None,
    max_batch: int = 8192,
    starts: Sequence[int] | None = None,
    devices: Sequence[Any] | None = None,
) -> Iterator[tuple[int, int, RelayResult]]:
    """Relay runs in chunks: yields (start, stop, RelayResult [P, stop - start]) in order.

    `states` is one batched Snapshot [N] that every agent of the stack starts from (a grid), or a
    list of P Snapshots, agent p starting from its own states (the reference replay of several
    strangers at once; rows past an agent's own count are padding, sliced off by the caller).
    Every call of the kernel sees [P, chunk] states, so a run of any size is one compiled
    program; the next chunk is dispatched before the previous one is read back so that the
    device never waits on the host. `starts` (default: every chunk) runs only the chunks that
    begin at those rows, in the order given.

    On several `devices` (default: `jax.devices()`) each chunk's state axis is split over them
    (relayjax.sharding): the kernel sees [P, chunk'] states, chunk' = chunk rounded up to a
    multiple of the device count (the extra rows are padding, dropped). On one device the
    kernel runs as it always did.
    """
    _check_fits(env, stack.meta, ", ".join(stack.names))
    p = len(stack)
    per_agent = not isinstance(states, Snapshot)
    if per_agent:
        if len(states) != p:
            raise ValueError(f"{len(states)} state sets for {p} agents; need one per agent")
        for s in states:
            check_states(env, s)
        sizes = [len(s) for s in states]
        n = max(sizes)
        # an agent with no states of its own runs padding rows (another agent's), sliced off
        filler = next((s for s in states if len(s)), states[0])
        arrays = [_snap_numpy(s if len(s) else filler) for s in states]
    else:
        check_states(env, states)
        arrays = [_snap_numpy(states)]
        n = len(states)
    if n == 0:
        return
    chunk = chunk or _default_chunk(p, n, max_batch)
    mesh = sharding.state_mesh(devices)
    statics = _relay_statics(env, stack.meta, length, checkpoints, mesh)
    cps = statics["checkpoints"]
    rows_per_call = sharding.padded_size(chunk, sharding.num_devices(mesh))
    params, normalizer = stack.params, stack.normalizer
    if mesh is not None:
        whole, split = _relay_placements(mesh)
        params, normalizer = jax.device_put((params, normalizer), whole)

    def launch(lo: int) -> rollout.Unroll:
        hi = min(lo + chunk, n)
        if per_agent:
            pairs = zip(arrays, sizes, strict=True)
            rows = [_pad_rows(a, np.arange(lo, min(hi, na)), rows_per_call) for a, na in pairs]
            batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
        else:
            one = _pad_rows(arrays[0], np.arange(lo, hi), rows_per_call)
            batch = {k: np.broadcast_to(v, (p,) + v.shape) for k, v in one.items()}
        if mesh is None:
            snaps = Snapshot(**{k: jnp.asarray(v) for k, v in batch.items()})
        else:  # straight from the host to each device's share of the rows
            snaps = Snapshot(**jax.device_put(batch, split))
        return _relay_kernel(params, normalizer, snaps, **statics)

    starts = list(range(0, n, chunk)) if starts is None else [int(x) for x in starts]
    if not starts:
        return
    pending = launch(starts[0])
    for j, lo in enumerate(starts):
        current = pending
        if j + 1 < len(starts):
            pending = launch(starts[j + 1])
        hi = min(lo + chunk, n)
        u = jax.tree.map(lambda x, w=hi - lo: sharding.to_host(x)[..., :w], current)
        yield lo, hi, RelayResult(u.terminated, u.length, u.ret, u.ret_at, u.ret_through_at, cps)


def relay_evaluate(
    policies: PolicyStack | Sequence[Policy],
    states: Snapshot,
    L: int = 500,
    *,
    env: Env | None = None,
    checkpoints: Sequence[int] = (50, 100, 200, 500),
    max_batch: int = 8192,
    chunk: int | None = None,
    devices: Sequence[Any] | None = None,
) -> RelayResult:
    """Every test policy takes over from every state and plays L steps.

    policies: a PolicyStack, or a list of policies (grouped into stacks by architecture
      automatically; results come back in the list's order).
    states: a batched Snapshot [N] (e.g. `load_states(f).snapshots`).
    Returns a RelayResult with [P, N] fields ([P, C, N] for returns at the checkpoints, the
    checkpoints being those <= L, and L). States are run in chunks of `chunk` (default: as many
    as fit `max_batch` envs with the P agents), so any N fits in memory. On several `devices`
    (default: all of them) each chunk's states are split over the devices.
    """
    cps = tuple(c for c in checkpoints if c <= L)
    if isinstance(policies, PolicyStack):
        stacks, order = [policies], None
    else:
        groups = group_by_arch(list(policies))
        stacks = [checkpoint.stack_policies([policies[i] for i in g]) for g in groups]
        order = np.argsort(np.concatenate([np.asarray(g) for g in groups]), kind="stable")
    if env is None:
        env = make_env(stacks[0].meta["env"])
    parts = []
    for st in stacks:
        chunks = [
            r
            for _, _, r in iter_relay_chunks(
                env, st, states, L, cps, chunk, max_batch, devices=devices
            )
        ]
        if not chunks:
            raise ValueError("no states to evaluate")
        parts.append(RelayResult.concatenate(chunks, axis="states"))
    result = RelayResult.concatenate(parts, axis="agents")
    return result if order is None else result[order]


def group_by_arch(policies: Sequence[Policy]) -> list[list[int]]:
    """Indices of `policies` grouped by architecture (first-appearance order)."""
    groups: dict[tuple, list[int]] = {}
    for i, p in enumerate(policies):
        groups.setdefault(checkpoint.arch_of(p.meta), []).append(i)
    return list(groups.values())


# --------------------------------------------------------------------------------------------
# Controllable states


def stranger_key(protocol: Protocol, params_sha256: str) -> jax.Array:
    """The PRNG key of a stranger's episodes: the protocol's seed folded with the hash of its
    params (`checkpoint.params_sha256`), so that strangers draw independent d0 starts and the
    same network always gets the same states, wherever and however often it was exported."""
    return jax.random.fold_in(jax.random.PRNGKey(protocol.seed), int(params_sha256[:7], 16))


def sample_states(
    env: Env,
    stack: PolicyStack,
    keys: jax.Array,
    protocol: Protocol = Protocol(),
    max_batch: int = 8192,
    devices: Sequence[Any] | None = None,
    on_lowered: Callable[[], Any] | None = None,
    timings: dict[str, float] | None = None,
) -> list[StateSet]:
    """Steps 1-3 of the protocol for every stranger of a stack (keys [S], one per stranger).

    Strangers are run `max(1, max_batch // M)` at a time (padded to that many, so every call is
    one compiled shape). Returns one StateSet per stranger, without a reference replay yet; its
    meta holds the protocol and the episode statistics. On several `devices` (default: all of
    them) each stranger's episodes are split over the devices.

    The generation program is traced and lowered first, on this thread, and XLA-compiled on a
    background thread while the d0 program is traced, compiled and run here. `on_lowered` is
    called once both are lowered: relay_matrix starts the relay program's compile there, so
    that its tracing (Python, holding the GIL) does not delay theirs, which are on a cold
    matrix's critical path. `timings`, if given, gets the seconds from entry until the
    generation program was lowered (`generate_lowered_s`), compiled (`generate_compiled_s`)
    and first called (`generate_started_s`: after the d0 starts and the compile).
    """
    mesh = sharding.state_mesh(devices)
    _check_fits(env, stack.meta, ", ".join(stack.names))
    s_total = len(stack)
    keys = jnp.asarray(keys)
    if keys.shape[0] != s_total:
        raise ValueError(f"{keys.shape[0]} keys for {s_total} strangers; need one per stranger")
    per_call = max(1, min(s_total, max_batch // protocol.episodes))
    m = protocol.episodes
    statics = dict(
        env=env,
        arch=checkpoint.arch_of(stack.meta),
        horizon=protocol.horizon,
        candidates=protocol.candidates,
        length=protocol.length,
        mesh=mesh,
    )
    # lowered here, then compiled on a thread while this one compiles and runs the d0 program;
    # on a mesh every input is replicated (the program splits the episodes itself)
    t0 = time.perf_counter()
    placed = None if mesh is None else _replicated(mesh)
    abstract = (
        _abstract(stack.params, (per_call,), 1, placed),
        _abstract(stack.normalizer, (per_call,), 1, placed),
        _abstract(env.snapshot_spec(), (per_call, m), 0, placed),
        _abstract(keys, (per_call, m), 1, placed),  # the episodes' keys: one stranger key each
    )
    compiling = _compile_in_background(
        "generate-precompile", _generate_kernel, *abstract, lower_here=True, **statics
    )
    lowered_at = time.perf_counter()
    # the d0 program is traced next, still before whatever `on_lowered` starts, then compiled
    # here while the generation program compiles on its thread
    d0_lowered = _d0_kernel.lower(keys[_part_rows(0, per_call, s_total)], env=env, episodes=m)
    if on_lowered is not None:
        on_lowered()
    d0 = d0_lowered.compile()
    out: list[StateSet] = []
    for lo in range(0, s_total, per_call):
        pad = _part_rows(lo, per_call, s_total)
        idx = pad[: min(per_call, s_total - lo)]  # the part's own strangers
        take = lambda t, pad=pad: jax.tree.map(lambda x: x[pad], t)  # noqa: E731
        starts, time_keys = d0(keys[pad])
        inputs = (take(stack.params), take(stack.normalizer), starts, time_keys)
        if mesh is not None:  # replicated on every device (from wherever they were)
            inputs = jax.device_put(inputs, _replicated(mesh))
        compiled_at = compiling.result()  # before the first call, or it compiles again
        if timings is not None and lo == 0:
            timings["generate_lowered_s"] = lowered_at - t0
            timings["generate_compiled_s"] = compiled_at - t0
            timings["generate_started_s"] = time.perf_counter() - t0
        res = _generate_kernel(*inputs, **statics)
        res = jax.tree.map(sharding.to_host, res)
        for j in range(len(idx)):
            one = jax.tree.map(lambda x, j=j: x[j], res)
            out.append(_select_states(one, protocol, stack.names[idx[j]]))
    return out


def _part_rows(lo: int, per_call: int, total: int) -> np.ndarray:
    """The strangers of the call starting at `lo`, padded with its first to `per_call` rows."""
    idx = np.arange(lo, min(lo + per_call, total))
    return np.concatenate([idx, np.full(per_call - len(idx), idx[0])])


def _select_states(res: dict[str, Any], protocol: Protocol, name: str) -> StateSet:
    """Top-eta episodes, then the first K valid candidate times of each (host-side numpy)."""
    returns, lengths, term = res["returns"], res["lengths"], res["terminated"]
    times, rewards = res["times"], res["rewards"]  # [M, C], [T, M]
    big_l, k = protocol.length, protocol.states_per_episode
    order = np.argsort(-returns, kind="stable")
    kept_idx = np.sort(order[: protocol.episodes_kept])
    kept = np.zeros(returns.shape, bool)
    kept[kept_idx] = True
    ep, slot = [], []
    dropped = 0
    for m in kept_idx:
        # valid: the stranger did not terminate on steps t .. t+L-1, i.e. first termination
        # step (1-based) > t + L
        valid = ~term[m] | (lengths[m] > times[m] + big_l)
        if not protocol.require_survival:
            valid = np.ones_like(valid)
        good = np.flatnonzero(valid)[:k]
        dropped += k - len(good)
        ep += [m] * len(good)
        slot += list(good)
    ep_a, slot_a = np.asarray(ep, np.int64), np.asarray(slot, np.int64)
    snaps = jax.tree.map(lambda x: x[ep_a, slot_a], res["snaps"])
    t = times[ep_a, slot_a].astype(np.int32)
    # rewards r_t .. r_{t+L-1} of the same episode: index [t + j, m]
    rows = t[:, None] + np.arange(big_l)[None, :]
    rewards_after = rewards[rows, ep_a[:, None]].astype(np.float32)
    meta = {
        "agent": name,
        "protocol": protocol.to_dict(),
        "n_states": int(len(t)),
        "n_candidates_dropped": int(dropped),
        "episodes_kept": int(len(kept_idx)),
        "mean_episode_return": float(np.mean(returns)),
        "mean_kept_return": float(np.mean(returns[kept_idx])),
        "episode_failure_rate": float(np.mean(term)),
    }
    return StateSet(
        snapshots=snaps,
        episode=ep_a.astype(np.int32),
        time=t,
        rewards_after=rewards_after.reshape(len(t), big_l),
        episode_returns=returns.astype(np.float32),
        episode_lengths=lengths.astype(np.int32),
        kept=kept,
        meta=meta,
    )


def reference_replay(
    env: Env,
    stack: PolicyStack,
    state_sets: Sequence[StateSet],
    protocol: Protocol = Protocol(),
    chunk: int | None = None,
    max_batch: int = 8192,
) -> list[StateSet]:
    """Step 4: each stranger of the stack replays its own states for L steps (all strangers in
    one vmapped program). Returns the state sets with `reference` filled in and `flagged` set in
    their meta (reference failure rate > max_reference_failure, or no states at all)."""
    if len(state_sets) != len(stack):
        raise ValueError(f"{len(state_sets)} state sets for {len(stack)} strangers")
    n = [len(s) for s in state_sets]
    cps = protocol.checkpoints
    parts: list[list[RelayResult]] = [[] for _ in state_sets]
    if max(n) > 0:
        snaps = [s.snapshots for s in state_sets]
        chunk = chunk or _default_chunk(len(stack), max(n), max_batch)
        for lo, _, r in iter_relay_chunks(env, stack, snaps, protocol.length, cps, chunk):
            for p in range(len(stack)):
                keep = max(0, min(n[p] - lo, r.terminated.shape[-1]))
                parts[p].append(r[p].select(slice(0, keep)))
    out = []
    for s, ps in zip(state_sets, parts, strict=True):
        if ps:
            ref = RelayResult.concatenate(ps, axis="states")
        else:
            c = len(cps)
            ref = RelayResult(
                np.zeros(0, bool),
                np.zeros(0, np.int32),
                np.zeros(0, np.float32),
                np.zeros((c, 0), np.float32),
                np.zeros((c, 0), np.float32),
                cps,
            )
        s = dataclasses.replace(s, reference=ref, meta=dict(s.meta))
        rate = s.reference_failure_rate
        if len(s) == 0:
            reason = "no controllable states (no kept episode lasted L steps past a sample time)"
        elif rate > protocol.max_reference_failure:
            reason = (
                f"fails {100 * rate:.1f}% of its own states "
                f"(> {100 * protocol.max_reference_failure:.0f}%)"
            )
        else:
            reason = ""
        s.meta.update(reference_failure_rate=rate, flagged=bool(reason), flag_reason=reason)
        out.append(s)
    return out


def controllable_states(
    policies: Sequence[Policy],
    protocol: Protocol = Protocol(),
    *,
    env: Env | None = None,
    keys: jax.Array | None = None,
    max_batch: int = 8192,
    chunk: int | None = None,
    provenance: Sequence[dict[str, Any]] | None = None,
) -> list[StateSet]:
    """Steps 1-4 for strangers of any architectures: their state sets with reference replays,
    in the input order. `keys` [S] default to `stranger_key` of each policy's params hash;
    `provenance[i]` is merged into the state set's meta (e.g. policy_file, policy_sha256, the
    file's hash; without it policy_sha256 is the params hash)."""
    if not policies:
        raise ValueError("no stranger policies given")
    env = env or make_env(policies[0].meta["env"])
    for p in policies:
        _check_fits(env, p.meta, p.name)
    prov = [dict(pv) for pv in provenance] if provenance is not None else [{} for _ in policies]
    for pol, pv in zip(policies, prov, strict=True):
        pv["params_sha256"] = checkpoint.params_sha256(pol)
        pv.setdefault("policy_sha256", pv["params_sha256"])
    if keys is None:
        keys = jnp.stack([stranger_key(protocol, pv["params_sha256"]) for pv in prov])
    out: list[StateSet | None] = [None] * len(policies)
    for g in group_by_arch(policies):
        stack = checkpoint.stack_policies([policies[i] for i in g])
        sets = sample_states(env, stack, keys[np.asarray(g)], protocol, max_batch)
        sets = reference_replay(env, stack, sets, protocol, chunk, max_batch)
        for i, s in zip(g, sets, strict=True):
            stamp_provenance(s, env, policies[i].meta, **prov[i])
            out[i] = s
    return out  # type: ignore[return-value]


def stamp_provenance(states: StateSet, env: Env, policy_meta: dict[str, Any], **extra: Any) -> None:
    """Records in `states.meta` (in place) where the states came from: the env, the stranger's
    algo and seed (from its policy meta) and `extra` (policy_file, policy_sha256, params_sha256,
    label...), so that a state file names its stranger without the policy beside it."""
    m = policy_meta
    states.meta.update(env=env.name, algo=m.get("algo"), seed=m.get("seed"), **extra)
