"""STA's history (paper appendix A): the states waiting for their score, how each collector
step writes the envs' states into it and scores those whose window is complete (`take_step`),
and the authors' re-scoring of a pool row by the segment started from it (`rescore`).

Shapes: B envs, P history rows (`STASource.history`), S blocks of B rows in use (`Geometry`),
C pool rows. `relayjax.sta` holds the rest of STA (admission, epochs, restarts) and re-exports
`History` and `Geometry`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from relayjax import sta_pool
from relayjax.envs import Snapshot
from relayjax.resets import Transition
from relayjax.sta_pool import Pool


@struct.dataclass
class History:
    """States waiting for their score, P rows; with B envs, block j = rows [j*B, (j+1)*B) holds
    one state of each env (env = row % B), written at collector step t0.

    The last five arrays are per-env slots for re-scoring, indexed by env in their first B rows
    (P >= B always holds, see `STASource.geometry`), so that no array's size depends on B."""

    snap: Snapshot  # [P]
    acc: jax.Array  # [P] float32: sum of rewards since the state (its own reward included)
    alive: jax.Array  # [P] bool: still waiting (its segment has not ended, not yet scored)
    t0: jax.Array  # [P] int32: collector step at which the row was written
    origin: jax.Array  # [P] int32: 1 + the pool row the env's segment started from, 0: none
    stamp: jax.Array  # [P] int32: that row's `Pool.step` then (a row replaced since differs)
    racc: jax.Array  # [P] float32: rewards of the env's segment so far
    next_origin: jax.Array  # [P] int32: `origin` of the env's next segment if it ends now
    next_stamp: jax.Array  # [P] int32


def empty_history(snap: Snapshot) -> History:
    """A history with nothing waiting, its rows the zero snapshots `snap` [P]."""
    p = int(jax.tree.leaves(snap)[0].shape[0])
    zf = lambda: jnp.zeros((p,), jnp.float32)  # noqa: E731
    zi = lambda: jnp.zeros((p,), jnp.int32)  # noqa: E731
    return History(snap, zf(), jnp.zeros((p,), bool), zi(), zi(), zi(), zf(), zi(), zi())


@dataclasses.dataclass(frozen=True)
class Geometry:
    """What depends on the number of envs B, resolved at trace time."""

    num_envs: int  # B
    stride: int  # k: every k-th collector step, each env's state becomes a candidate
    slots: int  # S: blocks of B rows in use (S * B <= history)
    epoch_steps: int  # collector steps per epoch

    @property
    def rows(self) -> int:
        return self.slots * self.num_envs


class Scored(NamedTuple):
    """The states that received their score in one collector step (M of them at most: B for
    'sum', a burst bound for 'avg')."""

    mask: jax.Array  # [M] bool: a scored state
    score: jax.Array  # [M] float32
    snap: Snapshot  # [M]
    dropped: jax.Array  # [] float32: scored states beyond M (not counted, never admitted)


def after(mask: jax.Array, token: jax.Array) -> jax.Array:
    """mask, made data-dependent on `token` (see `STASource.plan_and_update`): |token| < -1
    is never true, also for NaN, but XLA cannot fold it away."""
    return mask & ~(jnp.abs(token) < -1.0)


def _bcast(mask: jax.Array, x: jax.Array) -> jax.Array:
    return mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))


def take_step(
    hist: History,
    prev: Snapshot,
    trans: Transition,
    c: jax.Array,
    g: Geometry,
    score: str,
    horizon: int,
    skip_first: int,
) -> tuple[History, Scored]:
    """One collector step `c` of the history: prev = snapshots [B] of the states the actions
    were taken in, trans = the step's transitions [B]. Returns the history with the new states
    written, this step's reward added to every waiting window, the scored ones retired (its
    re-scoring slots unchanged: `rescore`), and the states scored."""
    b = int(trans.reward.shape[0])
    k, s, used = g.stride, g.slots, g.rows
    done = trans.done
    reward = trans.reward.astype(jnp.float32)

    # 1. every k-th step each env's state enters block j of the history; the first state of
    # a pool segment is a copy of a pool row, so it waits for nothing, and no segment's first
    # `skip_first` states are candidates (prev is the segment's state ep_length - 1)
    write = (c % k) == 0
    j = (c // k) % s
    fresh = ~(trans.from_pool & (trans.ep_length == 1)) & (trans.ep_length > skip_first)

    def put(buf: jax.Array, x: jax.Array) -> jax.Array:
        x = x.astype(buf.dtype)
        if k > 1:
            old = jax.lax.dynamic_slice_in_dim(buf, j * b, b)
            x = jnp.where(_bcast(write, x), x, old)
        return jax.lax.dynamic_update_slice_in_dim(buf, x, j * b, 0)

    snap = jax.tree.map(put, hist.snap, prev)

    # the small per-row arrays: as [S, B] (env = column), updated elementwise, written once
    def blocks(x: jax.Array) -> jax.Array:
        return x[:used].reshape(s, b)

    def unblock(full: jax.Array, x: jax.Array) -> jax.Array:
        return jax.lax.dynamic_update_slice_in_dim(full, x.reshape(used), 0, 0)

    new_row = write & (jnp.arange(s) == j)[:, None]  # [S, 1]
    acc_b = jnp.where(new_row, 0.0, blocks(hist.acc))
    alive_b = jnp.where(new_row, fresh[None, :], blocks(hist.alive))
    t0_b = jnp.where(new_row, c, blocks(hist.t0))
    # 2. this step's reward belongs to the window of every waiting state of the env
    acc_b = acc_b + reward[None, :]

    # 3. states whose score is now known
    if score == "sum":
        c_r = c - (horizon - 1)  # step at which the now complete window started
        ready = (c_r >= 0) & ((c_r % k) == 0)
        j_r = (c_r // k) % s
        cand_mask = ready & alive_b[j_r]
        cand_score = acc_b[j_r]
        cand_snap = jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, j_r * b, b), snap)
        alive_b = alive_b & ~(ready & (jnp.arange(s) == j_r))[:, None]
        alive_b = alive_b & ~done[None, :]  # the rest of an ended segment's states: unscored
        dropped = jnp.zeros((), jnp.float32)
    else:
        n = (c - t0_b + 1).astype(jnp.float32)  # rewards summed by each row
        ready = alive_b & (done[None, :] | (n >= horizon))  # [S, B]
        alive_b = alive_b & ~ready
        flat = ready.reshape(-1)
        m = min(used, max(4 * b, 256))  # most states admitted in one step
        (sel,) = jnp.nonzero(flat, size=m, fill_value=0)
        n_ready = jnp.sum(flat.astype(jnp.int32))
        cand_mask = jnp.arange(m) < n_ready
        dropped = jnp.maximum(n_ready - m, 0).astype(jnp.float32)
        cand_score = (acc_b / jnp.maximum(n, 1.0)).reshape(-1)[sel]
        cand_snap = jax.tree.map(lambda x: x[sel], snap)

    hist = hist.replace(
        snap=snap,
        acc=unblock(hist.acc, acc_b),
        alive=unblock(hist.alive, alive_b),
        t0=unblock(hist.t0, t0_b),
    )
    return hist, Scored(cand_mask, cand_score, cand_snap, dropped)


def rescore(
    hist: History, pool: Pool, trans: Transition, gate: jax.Array, lam: int
) -> tuple[History, Pool, jax.Array, jax.Array]:
    """The authors' re-scoring: once a segment started from pool row i has lasted
    lambda - 1 steps, score_i = max(score_i, its first lambda - 1 rewards) (gsac2.py's
    `update_check_points` sums the segment's first lambda rewards of which the first, the
    restored state's own, is recorded as 0). Returns the history with its per-env slots
    moved on, the pool, the rows raised and a token of what was read (for `after`)."""
    reward = trans.reward.astype(jnp.float32)
    b, cap = int(reward.shape[0]), int(pool.score.shape[0])
    first = lambda x: x[:b]  # noqa: E731
    origin, stamp = first(hist.origin), first(hist.stamp)
    racc = first(hist.racc) + reward
    row = jnp.maximum(origin - 1, 0)
    row_step, row_score = pool.step[row], pool.score[row]
    read = jnp.sum(row_step.astype(jnp.float32)) + jnp.sum(
        jnp.where(jnp.isfinite(row_score), row_score, 0.0)
    )
    hit = (origin > 0) & (trans.ep_length == lam - 1) & (row_step == stamp)
    hit = after(hit & gate, read)  # the scatter after its own gathers (see plan)
    raised = hit & (racc > row_score)
    pos = sta_pool.unique_rows(jnp.where(raised, row, cap), cap)
    new = jnp.maximum(racc, row_score)
    pool = pool.replace(score=pool.score.at[pos].set(new, mode="drop"))
    done = trans.done
    put = lambda buf, x: jax.lax.dynamic_update_slice_in_dim(buf, x, 0, 0)  # noqa: E731
    hist = hist.replace(
        origin=put(hist.origin, jnp.where(done, first(hist.next_origin), origin)),
        stamp=put(hist.stamp, jnp.where(done, first(hist.next_stamp), stamp)),
        racc=put(hist.racc, jnp.where(done, 0.0, racc)),
    )
    return hist, pool, jnp.sum(raised.astype(jnp.float32)), read
