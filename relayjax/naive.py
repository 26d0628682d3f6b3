"""The naive method (paper sec. 3.1): restart from controllable states of pretrained agents.

The pool is filled once, before training, from the state files that relay evaluation writes
(`relayjax.relay.save_states` / `load_states`), one file per pretrained agent, N_a = the number of
files. Of each agent, the states of its top eta_naive = 0.75 trajectories by return are kept
(appendix A: "we want to include harder states"). When an env's segment ends it restarts, with
probability p0, from one uniformly random pool state and plays L_r = 100 steps, the cut being a
truncation; otherwise from d0 for a full episode. Nothing here knows the learner.

Which episodes a state file can give
------------------------------------
A relay state file holds the returns of all M episodes its stranger played, but states only of
the top eta_file of them (the relay protocol's eta, 0.5 by default). "Top eta_naive of the
agent's trajectories" is taken over all M episodes, so with eta_naive = 0.75 > eta_file = 0.5 a
quarter of the wanted episodes have no states in the file: the pool then holds every state of the
file and `NaiveSource.warnings` says so. To match the paper, write the naive method's state files
with a relay protocol eta >= eta_naive (e.g. 1.0).

`NaiveSource` is static config (hashable by a digest of the pool's contents, so jit caches stay
right); its state, `NaiveState`, holds the pool on the device, so it is checkpointed and vmapped
over seeds like any other training state.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from relayjax.envs import Env, Snapshot
from relayjax.resets import EnvState, ResetPlan, Transition

ValueFn = Callable[[jax.Array], jax.Array]


@struct.dataclass
class NaiveState:
    pool: Snapshot  # [N] the pretrained agents' states
    starts: jax.Array  # [] float32: segment starts observed
    pool_starts: jax.Array  # [] float32: of which from the pool


def top_episode_states(states: Any, eta: float) -> tuple[np.ndarray, str | None]:
    """Indices of the states of `states` (a relay StateSet) that belong to the top `eta` of its
    stranger's episodes by return, and a warning if some of those episodes have no states.

    Episodes are ranked over all M of the file (`episode_returns`), with relay's rounding:
    max(1, round(eta * M)) episodes, ties broken by episode index."""
    if not 0.0 < eta <= 1.0:
        raise ValueError(f"eta_naive must be in (0, 1], got {eta}")
    returns = np.asarray(states.episode_returns)
    m = returns.shape[0]
    n_top = max(1, int(eta * m + 0.5))
    order = np.argsort(-returns, kind="stable")
    top = np.zeros(m, bool)
    top[order[:n_top]] = True
    episode = np.asarray(states.episode)
    with_states = np.zeros(m, bool)
    with_states[episode] = True
    missing = int(np.sum(top & ~with_states))
    warning = None
    if missing:
        name = states.meta.get("agent", "?")
        warning = (
            f"{name}: the top {eta} of its {m} episodes are {n_top} episodes, {missing} of which "
            f"have no states in the file (it keeps states of {int(with_states.sum())} episodes); "
            f"write state files with a relay eta >= {eta} to match the paper"
        )
    return np.flatnonzero(top[episode]), warning


def _layout(env: Env) -> dict[str, tuple[tuple[int, ...], str]]:
    spec = env.snapshot_spec()
    return {
        f.name: (tuple(getattr(spec, f.name).shape), str(getattr(spec, f.name).dtype))
        for f in dataclasses.fields(Snapshot)
    }


def _check_states(env: Env, layout: dict[str, Any], states: Any, name: str) -> None:
    file_env = states.meta.get("env")
    if file_env is not None and file_env != env.name:
        raise ValueError(f"{name}: states of env {file_env!r}, but training runs {env.name!r}")
    for field, (shape, _) in layout.items():
        got = tuple(np.asarray(getattr(states.snapshots, field)).shape[1:])
        if got != shape:
            raise ValueError(
                f"{name}: snapshot {field} has shape {got} per state, {env.name} needs {shape}"
            )


@dataclasses.dataclass(frozen=True)
class NaiveSource:
    """Restarts from a fixed pool of pretrained agents' states (see the module docstring)."""

    method: ClassVar[str | None] = "naive"

    pool: Snapshot = dataclasses.field(compare=False, repr=False)  # numpy leaves [N]
    digest: str  # sha256 of the pool's contents and the numbers below: the source's identity
    num_agents: int  # N_a
    p0: float = 0.9
    segment_steps: int = 100  # L_r
    names: tuple[str, ...] = ()  # the agents (for logs)
    warnings: tuple[str, ...] = dataclasses.field(default=(), compare=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.p0 <= 1.0:
            raise ValueError(f"p0 must be in [0, 1], got {self.p0}")
        if self.segment_steps < 1:
            raise ValueError(f"L_r must be >= 1, got {self.segment_steps}")
        if len(self) < 1:
            raise ValueError("the naive method's pool is empty")

    def __len__(self) -> int:
        return int(np.asarray(self.pool.t).shape[0])

    @classmethod
    def from_state_sets(
        cls,
        env: Env,
        state_sets: Sequence[Any],
        eta: float = 0.75,
        p0: float = 0.9,
        segment_steps: int = 100,
    ) -> NaiveSource:
        """The pool from relay StateSets (one per pretrained agent)."""
        if not state_sets:
            raise ValueError("the naive method needs at least one state file")
        layout = _layout(env)  # one trace of env.reset, not one per file
        parts, names, warns = [], [], []
        for i, s in enumerate(state_sets):
            name = str(s.meta.get("agent", f"agent{i}"))
            _check_states(env, layout, s, name)
            idx, warn = top_episode_states(s, eta)
            if warn:
                warns.append(warn)
            if s.meta.get("flagged"):
                warns.append(f"{name}: flagged as a poor source ({s.meta.get('flag_reason')})")
            parts.append(jax.tree.map(lambda x, idx=idx: np.asarray(x)[idx], s.snapshots))
            names.append(name)
        pool = Snapshot(
            **{
                f: np.concatenate([np.asarray(getattr(p, f)) for p in parts]).astype(layout[f][1])
                for f in layout
            }
        )
        h = hashlib.sha256(repr((env.name, eta, p0, segment_steps, names)).encode())
        for leaf in jax.tree.leaves(pool):
            h.update(np.ascontiguousarray(leaf).tobytes())
        return cls(
            pool=pool,
            digest=h.hexdigest(),
            num_agents=len(state_sets),
            p0=p0,
            segment_steps=segment_steps,
            names=tuple(names),
            warnings=tuple(warns),
        )

    @classmethod
    def from_files(
        cls,
        env: Env,
        paths: Sequence[str | os.PathLike],
        eta: float = 0.75,
        p0: float = 0.9,
        segment_steps: int = 100,
    ) -> NaiveSource:
        """The pool from relay state files (`relayjax.relay.load_states`), one per agent."""
        from relayjax.relay import load_states

        return cls.from_state_sets(
            env, [load_states(p, env) for p in paths], eta, p0, segment_steps
        )

    def describe(self) -> str:
        kb = sum(np.asarray(x).nbytes for x in jax.tree.leaves(self.pool)) / 1024
        return (
            f"naive method: {len(self)} states ({kb:.0f} KiB) of N_a = {self.num_agents} agents, "
            f"p0 {self.p0}, L_r {self.segment_steps}"
        )

    # ---------------------------------------------------------------- the protocol

    def init(self, key: jax.Array) -> NaiveState:
        del key
        z = lambda: jnp.zeros((), jnp.float32)  # noqa: E731 - distinct buffers, so donatable
        return NaiveState(pool=jax.tree.map(jnp.asarray, self.pool), starts=z(), pool_starts=z())

    def plan(
        self, source_state: NaiveState, env_state: EnvState, key: jax.Array, value_fn: ValueFn
    ) -> ResetPlan:
        """For every env: one uniformly random pool state, used with probability p0."""
        del value_fn  # the naive method does not look at the learner
        b = int(env_state.t.shape[0])
        k_row, k_use = jax.random.split(key)
        n = source_state.pool.t.shape[0]
        rows = jax.random.randint(k_row, (b,), 0, n)
        return ResetPlan(
            use_pool=jax.random.uniform(k_use, (b,)) < self.p0,
            snapshot=source_state.pool.take(rows),
            limit=jnp.full((b,), self.segment_steps, jnp.int32),
        )

    def observe(self, source_state: NaiveState, prev: Snapshot, trans: Transition) -> NaiveState:
        # a segment's start is seen at its first step (ep_length == 1)
        start = trans.ep_length == 1
        f = lambda x: jnp.sum(x.astype(jnp.float32))  # noqa: E731
        return source_state.replace(
            starts=source_state.starts + f(start),
            pool_starts=source_state.pool_starts + f(start & trans.from_pool),
        )

    def metrics(self, source_state: NaiveState) -> dict[str, jax.Array]:
        st = source_state
        frac = jnp.where(st.starts > 0, st.pool_starts / jnp.maximum(st.starts, 1.0), jnp.nan)
        return {
            "naive_pool_size": jnp.asarray(len(self), jnp.float32),
            "naive_agents": jnp.asarray(self.num_agents, jnp.float32),
            "naive_pool_start_frac": frac,  # since the start of training
        }
