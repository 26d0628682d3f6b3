"""A device-resident ring-buffer replay of fixed capacity, as pure functions over a pytree.

The buffer holds any pytree of rows (the off-policy agents store `Batch`: obs, action, reward,
true next_obs and the *termination* flag, never `done`, so that a truncation bootstraps). All
arrays live on the device with a leading `capacity` axis; `add` overwrites the oldest rows and
`sample` draws rows uniformly with replacement. Inside a jitted update whose state argument is
donated, XLA writes the new rows in place: no copy of the buffer, no host round trip.

Sizes: a Humanoid transition (obs 244 + next_obs 244 + action 17 + reward + flag, float32) is about
2 KB, so the default 1M rows take ~2 GB per seed. `nbytes` says how much a buffer takes, which the
trainer uses to decide whether a checkpoint includes it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Batch(NamedTuple):
    """What the off-policy learners store and sample. Leading axes are batch axes."""

    obs: jax.Array  # [..., obs_size] float32
    action: jax.Array  # [..., action_size] float32, in [-1, 1]
    reward: jax.Array  # [...] float32
    next_obs: jax.Array  # [..., obs_size] the true next observation (before any reset)
    terminated: jax.Array  # [...] bool: the simulator's own termination; truncation is False


class ReplayState(NamedTuple):
    """A ring buffer. `data` leaves are [capacity, ...]; rows [0, size) are valid."""

    data: Any
    pos: jax.Array  # int32 []: the row the next add writes first
    size: jax.Array  # int32 []: number of valid rows (<= capacity)

    @property
    def capacity(self) -> int:
        return int(jax.tree.leaves(self.data)[0].shape[0])


def init(example: Any, capacity: int) -> ReplayState:
    """An empty buffer for rows shaped like `example` (a pytree of arrays or ShapeDtypeStructs
    describing ONE row, without a leading axis)."""
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + tuple(x.shape), x.dtype), example)
    return ReplayState(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def add(state: ReplayState, rows: Any) -> ReplayState:
    """Append `rows` (leaves [n, ...], n <= capacity), overwriting the oldest rows when full."""
    cap = state.capacity
    n = int(jax.tree.leaves(rows)[0].shape[0])
    if n > cap:
        raise ValueError(f"cannot add {n} rows to a replay of capacity {cap}")
    idx = (state.pos + jnp.arange(n, dtype=jnp.int32)) % cap
    # unique_indices lets XLA emit a plain in-place scatter (no conflict handling)
    data = jax.tree.map(
        lambda buf, x: buf.at[idx].set(x.astype(buf.dtype), unique_indices=True), state.data, rows
    )
    return ReplayState(data, (state.pos + n) % cap, jnp.minimum(state.size + n, cap))


def sample(state: ReplayState, key: jax.Array, shape: int | tuple[int, ...]) -> Any:
    """Rows drawn uniformly with replacement from the valid ones; leaves [*shape, ...].

    On an empty buffer this returns copies of row 0 (zeros): callers gate their updates on
    `state.size`, as the off-policy trainers do.
    """
    idx = _sample_rows(key, shape, state.size)
    return jax.tree.map(lambda buf: buf[idx], state.data)


def _sample_rows(key: jax.Array, shape: int | tuple[int, ...], size: jax.Array) -> jax.Array:
    """Row indices uniform in [0, size) (row 0 on an empty buffer), int32 [*shape]."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    return jax.random.randint(key, shape, 0, jnp.maximum(size, 1))


class Staged(NamedTuple):
    """Rows added during one jitted chunk, held apart from the buffer until `commit`.

    Why: a chunk that writes the buffer and samples it in the same scan iteration makes XLA
    copy the whole buffer every iteration when one row is added at a time (the paper preset:
    one env, one update per step). XLA turns that one-row scatter into a dynamic-update-slice,
    fuses it into the sampling gather, and can then no longer write in place; a 1M-row buffer
    made an iteration about 3x slower than a 10k-row one. With the new rows staged, the buffer
    is only read inside the scan and written once, in place, after it. The samples are the
    rows that `add` then `sample` would give, bit for bit.
    """

    rows: Any  # leaves [R, ...]: the chunk's rows, in the order added
    count: jax.Array  # int32 []: rows staged so far (<= R)


def stage(state: ReplayState, rows_per_chunk: int) -> Staged:
    """An empty staging area for up to `rows_per_chunk` rows (<= the buffer's capacity)."""
    if not 1 <= rows_per_chunk <= state.capacity:
        raise ValueError(
            f"rows_per_chunk must be in [1, capacity {state.capacity}], got {rows_per_chunk}"
        )
    rows = jax.tree.map(lambda b: jnp.zeros((rows_per_chunk,) + b.shape[1:], b.dtype), state.data)
    return Staged(rows, jnp.zeros((), jnp.int32))


def stage_add(staged: Staged, rows: Any) -> Staged:
    """Stage `rows` (leaves [n, ...]) after the ones already staged."""
    rows = jax.tree.map(lambda s, x: x.astype(s.dtype), staged.rows, rows)
    n = int(jax.tree.leaves(rows)[0].shape[0])
    data = jax.tree.map(
        lambda s, x: jax.lax.dynamic_update_slice_in_dim(s, x, staged.count, 0), staged.rows, rows
    )
    return Staged(data, staged.count + n)


def staged_size(state: ReplayState, staged: Staged) -> jax.Array:
    """The size `state` would have with the staged rows added."""
    return jnp.minimum(state.size + staged.count, state.capacity)


def staged_sample(
    state: ReplayState, staged: Staged, key: jax.Array, shape: int | tuple[int, ...]
) -> Any:
    """`sample(add(state, staged rows), key, shape)` without writing `state`: a sampled row is a
    staged one when its ring offset from `state.pos` is below the staged count."""
    cap = state.capacity
    r = int(jax.tree.leaves(staged.rows)[0].shape[0])
    idx = _sample_rows(key, shape, staged_size(state, staged))
    offset = (idx - state.pos) % cap
    fresh = offset < staged.count
    fresh_idx = jnp.minimum(offset, r - 1)

    def pick(buf: jax.Array, new: jax.Array) -> jax.Array:
        mask = fresh.reshape(fresh.shape + (1,) * (buf.ndim - 1))
        return jnp.where(mask, new[fresh_idx], buf[idx])

    return jax.tree.map(pick, state.data, staged.rows)


def stage_or_none(state: ReplayState, rows_per_chunk: int) -> Staged | None:
    """`stage`, or None where the chunk adds more rows than the buffer holds (its rows would
    overwrite each other): `add_and_sample` and `commit` then write the buffer as they go."""
    return stage(state, rows_per_chunk) if rows_per_chunk <= state.capacity else None


def add_and_sample(
    state: ReplayState,
    staged: Staged | None,
    rows: Any,
    key: jax.Array,
    shape: int | tuple[int, ...],
) -> tuple[ReplayState, Staged | None, jax.Array, Any]:
    """Add `rows` and sample `shape` rows from the result, staged (`staged`, the buffer
    untouched until `commit`) or written at once (`staged` None). Returns the buffer, the
    staging area, the size with the rows added, and the sample; the same in either case."""
    if staged is None:
        state = add(state, rows)
        return state, None, state.size, sample(state, key, shape)
    staged = stage_add(staged, rows)
    return state, staged, staged_size(state, staged), staged_sample(state, staged, key, shape)


def commit(state: ReplayState, staged: Staged | None) -> ReplayState:
    """`state` with all R staged rows added (the staging area must be full: a chunk stages
    the same number of rows every iteration, so that its size is static); None: `state`."""
    return state if staged is None else add(state, staged.rows)


def nbytes(state: Any) -> int:
    """Bytes taken by the buffer's rows, or by any pytree's leaves (works on arrays and on
    ShapeDtypeStructs)."""
    return int(sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(state)))


def is_replay(x: Any) -> bool:
    """For `jax.tree.map(..., is_leaf=is_replay)`: finds replay buffers inside a training state."""
    return isinstance(x, ReplayState)
