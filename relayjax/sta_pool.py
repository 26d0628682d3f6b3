"""The STA pool's storage: a fixed-capacity table of snapshots with their scores, and how
admitted states take its rows (`relayjax.sta` decides which states are admitted and reads the
pool for restarts).

Rows fill in order. Once the pool is full, 'fifo' overwrites the oldest rows; 'reservoir'
writes over dead rows first (score * gamma < omega_max: omega_max never falls, so such a row
can never be a candidate again) and otherwise keeps the n-th state admitted in the run with
probability C / n at a uniform row (reservoir sampling: every state admitted so far is equally
likely to be in the pool, old ones too). Every write is one scatter with distinct rows, so the
result does not depend on the order a device applies a scatter's updates in.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from relayjax.envs import Snapshot

EVICTIONS = ("reservoir", "fifo")


@struct.dataclass
class Pool:
    """The state pool S_STA, capacity C. Row i is in use iff i < size."""

    snap: Snapshot  # [C] (snap.obs [C, obs_size] is what a value function sees)
    score: jax.Array  # [C] float32
    epoch: jax.Array  # [C] int32: epoch in which the row was admitted
    step: jax.Array  # [C] int32: the seed's env steps (all its envs) when the row was admitted
    size: jax.Array  # [] int32
    ptr: jax.Array  # [] int32: next row to write ('fifo')
    seen: jax.Array  # [] float32: states admitted so far, kept or not ('reservoir')


class Eviction(NamedTuple):
    """How a full pool makes room: the rule ('reservoir' or 'fifo') and, for 'reservoir',
    what makes a row dead (score * gamma < omega_max)."""

    rule: str
    gamma: float
    omega_max: jax.Array


def empty(snap: Snapshot) -> Pool:
    """A pool with no row in use; `snap` holds zeros of the pool's shape [C, ...]."""
    c = int(snap.obs.shape[0])
    zi = lambda *shape: jnp.zeros(shape, jnp.int32)  # noqa: E731
    return Pool(snap, jnp.zeros((c,), jnp.float32), zi(c), zi(c), zi(), zi(), jnp.zeros(()))


def insert(
    pool: Pool,
    snap: Snapshot,
    score: jax.Array,
    admit: jax.Array,
    epoch: jax.Array,
    step: jax.Array,
    eviction: Eviction,
    key: jax.Array,
) -> Pool:
    """Write the admitted states (`admit` [M] of snap / score [M]) into the pool (see the
    module docstring); `epoch` and `step` (env steps) stamp the new rows."""
    cap = int(pool.score.shape[0])
    rank = jnp.cumsum(admit.astype(jnp.int32)) - 1
    n_adm = jnp.sum(admit.astype(jnp.int32))
    if eviction.rule == "fifo":
        keep = admit & (rank < cap)  # more admissions than rows in one step: keep the first C
        n_new = jnp.sum(keep.astype(jnp.int32))
        pos = jnp.where(keep, (pool.ptr + rank) % cap, cap)  # cap = out of bounds: dropped
        ptr = (pool.ptr + n_new) % cap
    else:
        pos = reservoir_rows(pool, admit, rank, eviction, key)
        ptr = pool.ptr
    put = lambda buf, x: buf.at[pos].set(x.astype(buf.dtype), mode="drop")  # noqa: E731
    return Pool(
        snap=jax.tree.map(put, pool.snap, snap),
        score=put(pool.score, score),
        epoch=put(pool.epoch, jnp.broadcast_to(epoch, score.shape)),
        step=put(pool.step, jnp.broadcast_to(step, score.shape)),
        size=jnp.minimum(pool.size + n_adm, cap),
        ptr=ptr,
        seen=pool.seen + n_adm.astype(jnp.float32),
    )


def reservoir_rows(
    pool: Pool, admit: jax.Array, rank: jax.Array, eviction: Eviction, key: jax.Array
) -> jax.Array:
    """Target row of each admitted state [M] under 'reservoir' (C = not written); `rank` is
    each state's place among this step's admitted ones."""
    cap = int(pool.score.shape[0])
    free = cap - pool.size
    in_use = jnp.arange(cap) < pool.size
    dead = in_use & (pool.score * eviction.gamma < eviction.omega_max)
    dcum = jnp.cumsum(dead.astype(jnp.int32))
    r_dead = rank - free  # rank among the states that find no free row
    to_dead = admit & (r_dead >= 0) & (r_dead < dcum[-1])
    dead_row = jnp.searchsorted(dcum, r_dead + 1, side="left").astype(jnp.int32)
    n = pool.seen + rank.astype(jnp.float32) + 1.0  # this state is the n-th admitted
    u = jax.random.uniform(key, admit.shape)
    j = jnp.floor(u * n).astype(jnp.int32)  # uniform in [0, n): kept iff j < C
    to_res = admit & (r_dead >= dcum[-1]) & (j < cap)
    pos = jnp.where(admit & (rank < free), pool.size + rank, cap)
    pos = jnp.where(to_dead, jnp.clip(dead_row, 0, cap - 1), pos)
    pos = jnp.where(to_res, jnp.clip(j, 0, cap - 1), pos)
    return unique_rows(pos, cap)  # two states aiming at one row: the later one wins


def unique_rows(pos: jax.Array, cap: int) -> jax.Array:
    """Target rows [M] (cap = none) with every duplicate but the last one set to cap, so that
    a scatter writes each row once (duplicate indices make a scatter's result unspecified)."""
    order = jnp.arange(pos.shape[0], dtype=jnp.int32)
    last = jnp.full((cap + 1,), -1, jnp.int32).at[pos].max(order)
    return jnp.where(last[pos] == order, pos, cap)


def age_metrics(pool: Pool) -> dict[str, jax.Array]:
    """When the pool's rows were admitted, in the seed's env steps: the oldest row and the
    median row (NaN while the pool is empty). A window of recent states has both near the
    current step; a whole-run pool spreads them over training."""
    cap = int(pool.score.shape[0])
    in_use = jnp.arange(cap) < pool.size
    srt = jnp.sort(jnp.where(in_use, pool.step.astype(jnp.float32), jnp.inf))
    median = srt[jnp.maximum(pool.size - 1, 0) // 2]
    empty_pool = pool.size == 0
    return {
        "sta_pool_oldest_step": jnp.where(empty_pool, jnp.nan, srt[0]),
        "sta_pool_median_step": jnp.where(empty_pool, jnp.nan, median),
    }
