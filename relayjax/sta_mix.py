"""STA with a fixed share of its restarts taken from given states (`train --sta --init-states
FILE --init-states-frac P`): e.g. a suite that `relayjax.search` found, mixed into STA.

When an env's segment ends it restarts, with probability P, from a uniformly random state of the
files (every state of them, whatever its episode's return) and plays L_r steps, the cut a
truncation, as a naive-method restart does; otherwise as STA plans (its pool with probability p0
once ready, else d0). So P is the share of all restarts that come from the files, whatever STA's
pool holds; STA's own pool restarts are a share (1 - P) * p0 once it is ready.

What STA sees of the file segments: they are pool segments to it (`from_pool`), so their states
from the `skip_first`-th on are scored and may enter STA's pool like those of its own segments,
and `sta_pool_start_frac` counts their starts with its own. They never re-score an STA pool row:
where a file state replaces STA's choice, the row STA planned to re-score is cleared.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
from flax import struct

from relayjax.envs import Snapshot
from relayjax.naive import NaiveSource, NaiveState
from relayjax.resets import EnvState, ResetPlan, Transition
from relayjax.sta import STASource, STAState, ValueFn


@struct.dataclass
class MixState:
    sta: STAState
    files: NaiveState


@dataclasses.dataclass(frozen=True)
class STAMixSource:
    """STA (`sta`) with a share `frac` of restarts from a fixed pool (`files`, whose own p0 is
    not used); see the module docstring. Static and hashable, like its parts."""

    method: ClassVar[str | None] = "sta+states"

    sta: STASource
    files: NaiveSource
    frac: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.frac <= 1.0:
            raise ValueError(f"--init-states-frac must be in [0, 1], got {self.frac}")

    def describe(self) -> str:
        return (
            f"{self.sta.describe()}; a share {self.frac} of restarts from the {len(self.files)} "
            f"states of {', '.join(self.files.names)} (L_r {self.files.segment_steps})"
        )

    def init(self, key: jax.Array) -> MixState:
        return MixState(sta=self.sta.init(key), files=self.files.init(key))

    def plan(
        self, source_state: MixState, env_state: EnvState, key: jax.Array, value_fn: ValueFn
    ) -> ResetPlan:
        return self.plan_and_update(source_state, env_state, key, value_fn)[0]

    def plan_and_update(
        self, source_state: MixState, env_state: EnvState, key: jax.Array, value_fn: ValueFn
    ) -> tuple[ResetPlan, MixState]:
        k_sta, k_row, k_use = jax.random.split(key, 3)
        plan, sta = self.sta.plan_and_update(source_state.sta, env_state, k_sta, value_fn)
        b = int(env_state.t.shape[0])
        pool = source_state.files.pool
        rows = jax.random.randint(k_row, (b,), 0, pool.t.shape[0])
        use_file = jax.random.uniform(k_use, (b,)) < self.frac
        pick = lambda f, s: jnp.where(_bcast(use_file, f), f, s)  # noqa: E731
        mixed = ResetPlan(
            use_pool=use_file | plan.use_pool,
            snapshot=jax.tree.map(pick, pool.take(rows), plan.snapshot),
            limit=jnp.where(use_file, self.files.segment_steps, plan.limit).astype(jnp.int32),
        )
        if self.sta.rescores:  # STA's per-env slots: the pool row each env's next segment is from
            hist = sta.hist
            nxt = hist.next_origin[:b]
            sta = sta.replace(
                hist=hist.replace(
                    next_origin=hist.next_origin.at[:b].set(jnp.where(use_file, 0, nxt))
                )
            )
        return mixed, source_state.replace(sta=sta)

    def observe(self, source_state: MixState, prev: Snapshot, trans: Transition) -> MixState:
        return source_state.replace(sta=self.sta.observe(source_state.sta, prev, trans))

    def metrics(self, source_state: MixState) -> dict[str, jax.Array]:
        return {
            **self.sta.metrics(source_state.sta),
            "mix_file_states": jnp.asarray(len(self.files), jnp.float32),
        }

    def pool_contents(self, source_state: MixState):
        """STA's pool rows in use (see `STASource.pool_contents`)."""
        return self.sta.pool_contents(source_state.sta)


def _bcast(mask: jax.Array, x: jax.Array) -> jax.Array:
    return mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
