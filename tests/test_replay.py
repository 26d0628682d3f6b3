"""The device ring buffer: wrap-around, sampling only valid rows, donation, sizes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import replay
from relayjax.replay import Batch


def _rows(start: int, n: int) -> Batch:
    # row k carries the value k everywhere, so every field identifies where a row came from
    v = jnp.arange(start, start + n, dtype=jnp.float32)
    return Batch(
        obs=jnp.stack([v, -v], -1),
        action=v[:, None],
        reward=v,
        next_obs=jnp.stack([v + 0.5, -v], -1),
        terminated=(jnp.arange(start, start + n) % 3) == 0,
    )


def _example() -> Batch:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), _rows(0, 1))


def test_add_wraps_around_and_keeps_newest():
    buf = replay.init(_example(), capacity=5)
    assert buf.capacity == 5 and int(buf.size) == 0
    buf = replay.add(buf, _rows(0, 3))
    assert (int(buf.pos), int(buf.size)) == (3, 3)
    buf = replay.add(buf, _rows(3, 4))  # rows 3..6: 5, 6 overwrite slots 0, 1
    assert (int(buf.pos), int(buf.size)) == (2, 5)
    np.testing.assert_array_equal(buf.data.reward, [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(buf.data.next_obs[:, 0], [5.5, 6.5, 2.5, 3.5, 4.5])
    np.testing.assert_array_equal(buf.data.terminated, [False, True, False, True, False])
    assert buf.data.terminated.dtype == jnp.bool_


def test_sample_draws_only_valid_rows_and_keeps_rows_together():
    buf = replay.add(replay.init(_example(), capacity=100), _rows(10, 7))
    out = replay.sample(buf, jax.random.PRNGKey(0), (4, 50))
    assert out.obs.shape == (4, 50, 2) and out.reward.shape == (4, 50)
    r = np.asarray(out.reward)
    assert set(np.unique(r)) <= set(range(10, 17))
    assert len(np.unique(r)) == 7  # 200 draws of 7 rows: all show up
    # fields of one sample come from the same row
    np.testing.assert_array_equal(out.obs[..., 0], out.reward)
    np.testing.assert_array_equal(out.next_obs[..., 0], out.reward + 0.5)
    np.testing.assert_array_equal(out.terminated, (r % 3) == 0)


def test_add_rejects_more_rows_than_capacity():
    with pytest.raises(ValueError, match="capacity 2"):
        replay.add(replay.init(_example(), capacity=2), _rows(0, 3))
    with pytest.raises(ValueError, match="capacity"):
        replay.init(_example(), capacity=0)


def test_jitted_donated_add_matches_eager():
    add = jax.jit(replay.add, donate_argnums=0)
    a = replay.init(_example(), capacity=8)
    b = replay.init(_example(), capacity=8)
    for start in range(0, 30, 3):
        a = add(a, _rows(start, 3))
        b = replay.add(b, _rows(start, 3))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert int(a.size) == 8 and int(a.pos) == 30 % 8


def test_nbytes_and_is_replay():
    buf = replay.init(_example(), capacity=10)
    # obs 2 + action 1 + reward 1 + next_obs 2 float32, terminated bool, + pos and size int32
    assert replay.nbytes(buf) == 10 * (6 * 4 + 1) + 8
    assert replay.nbytes(jax.eval_shape(lambda: buf)) == replay.nbytes(buf)
    found = jax.tree.leaves({"a": 1, "b": buf}, is_leaf=replay.is_replay)
    assert sum(replay.is_replay(x) for x in found) == 1


@pytest.mark.parametrize("n, chunks, cap", [(1, 9, 7), (3, 5, 7), (2, 4, 4)])
def test_staged_rows_sample_as_if_added(n, chunks, cap):
    """A chunk that stages its rows samples exactly what add-then-sample gives, through the
    ring's wrap-around, and its commit leaves the buffer that the adds would have."""
    per_chunk = 2  # iterations per chunk, n rows each
    direct = replay.init(_example(), capacity=cap)
    staged_buf = replay.init(_example(), capacity=cap)
    key = jax.random.PRNGKey(3)
    start = 0
    for _ in range(chunks):
        stg = replay.stage(staged_buf, per_chunk * n)
        for _ in range(per_chunk):
            key, k = jax.random.split(key)
            rows = _rows(start, n)
            start += n
            direct = replay.add(direct, rows)
            stg = replay.stage_add(stg, rows)
            want = replay.sample(direct, k, (3, 11))
            got = replay.staged_sample(staged_buf, stg, k, (3, 11))
            assert int(replay.staged_size(staged_buf, stg)) == int(direct.size)
            for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
                np.testing.assert_array_equal(x, y)
        staged_buf = replay.commit(staged_buf, stg)
        for x, y in zip(jax.tree.leaves(staged_buf), jax.tree.leaves(direct), strict=True):
            np.testing.assert_array_equal(x, y)
    assert start > cap  # the ring wrapped


def test_stage_rejects_a_chunk_larger_than_the_buffer():
    with pytest.raises(ValueError, match="capacity 4"):
        replay.stage(replay.init(_example(), capacity=4), 5)
