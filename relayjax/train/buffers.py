"""What checkpoints keep of a population state: the buffers (replay, STA's pool and history)
or not (--checkpoint-replay), never the zero-size leaves orbax refuses; and how a restored
payload becomes a state again."""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from relayjax import replay, resets, sta

BUFFERS_DIR = "buffers"  # beside checkpoints/: --checkpoint-replay local's buffers (this machine)
LEAN_ENVS = "lean_envs"  # a checkpoint info's key: True where its envs were saved lean
REPLAY_AUTO_LIMIT = 4 << 30  # bytes of replay (all seeds) that 'auto' still puts in checkpoints


def replay_in_checkpoints(mode: str, nbytes: int) -> bool:
    """Whether checkpoints hold the buffers under --checkpoint-replay `mode`, for buffers of
    `nbytes` (all seeds): always, or auto while they stay within REPLAY_AUTO_LIMIT."""
    return mode == "always" or (mode == "auto" and nbytes <= REPLAY_AUTO_LIMIT)


def is_buffer(x: Any) -> bool:
    """Replay buffers and STA's state pool and history: the large parts of a training state,
    which training refills by itself, so checkpoints may leave them out (--checkpoint-replay).
    An STA pool restored empty (size 0) and a history with nothing waiting are valid states;
    the naive method's pool is not one of these (its rows come from files, and zeros are not
    states), and it is small."""
    return replay.is_replay(x) or isinstance(x, (sta.Pool, sta.History))


def buffer_nodes(state: Any) -> list[Any]:
    """The buffers (`is_buffer`) inside a (population) state, in tree order; works on arrays
    and on ShapeDtypeStructs."""
    return [n for n in jax.tree.leaves(state, is_leaf=is_buffer) if is_buffer(n)]


def replay_bytes(state: Any) -> int:
    """Bytes of all buffers (`is_buffer`: replay, STA's pool and history) inside a (population)
    state; works on arrays and on ShapeDtypeStructs."""
    return sum(replay.nbytes(n) for n in buffer_nodes(state))


def _is_empty(x: Any) -> bool:
    return hasattr(x, "shape") and math.prod(x.shape) == 0


def checkpoint_payload(state: Any, with_replay: bool, lean_envs: bool = False) -> Any:
    """What goes into a checkpoint: `state` without zero-size leaves (orbax refuses them; MJX
    states have some), unless `with_replay` without its buffers (`is_buffer`: replay, STA's
    pool and history; None instead) and with `lean_envs` its envs lean (`resets.lean`: what
    a step recomputes left out; JAX physics only). A checkpoint's info says which
    (`LEAN_ENVS`): `payload_template` restores either kind."""

    def keep(n: Any) -> bool:
        return is_buffer(n) or isinstance(n, resets.EnvState)

    def drop(n: Any) -> Any:
        if (is_buffer(n) and not with_replay) or _is_empty(n):
            return None
        if isinstance(n, resets.EnvState) and lean_envs:
            n = resets.lean(n)
        return _without_empty(n) if keep(n) else n

    return jax.tree.map(drop, state, is_leaf=keep)


def payload_template(abstract: Any, with_replay: bool, info: dict[str, Any]) -> Any:
    """The restore template of a checkpoint saved with `info` (lean envs or whole)."""
    return checkpoint_payload(abstract, with_replay, bool(info.get(LEAN_ENVS)))


def _without_empty(buffer: Any) -> Any:
    """A node with its zero-size leaves None (orbax refuses them)."""
    return jax.tree.map(lambda x: None if _is_empty(x) else x, buffer)


def _fill(a: Any, r: Any, sharding: Any) -> Any:
    """Restored node `r` of abstract node `a`, zeros where the payload left it out (None: a
    dropped buffer, a zero-size leaf, what a lean env recomputes)."""

    def zeros(x: Any) -> Any:
        z = jax.tree.map(lambda y: jnp.zeros(y.shape, y.dtype), x)
        return jax.device_put(z, sharding)

    if is_buffer(a):
        return zeros(a) if r is None else jax.tree.map(lambda x, y: _fill(x, y, sharding), a, r)
    return zeros(a) if r is None or _is_empty(a) else r


def from_payload(abstract: Any, restored: Any, sharding: Any) -> Any:
    """Undo `checkpoint_payload`: zero-size leaves and dropped buffers come back as zeros
    shaped as in `abstract` (a replay buffer or STA pool of size 0, a history with nothing
    waiting)."""
    return jax.tree.map(lambda a, r: _fill(a, r, sharding), abstract, restored, is_leaf=is_buffer)


def buffers_payload(state: Any) -> list[Any]:
    """The buffers (`is_buffer`) of `state` alone, in tree order, zero-size leaves left out:
    what --checkpoint-replay local saves beside a lean checkpoint."""
    return [_without_empty(n) for n in buffer_nodes(state)]


def with_buffers(state: Any, abstract: Any, restored: list[Any], sharding: Any) -> Any:
    """`state` with its buffers replaced by `restored` (a `buffers_payload`, as restored)."""
    leaves, treedef = jax.tree.flatten(state, is_leaf=is_buffer)
    it = iter(zip(buffer_nodes(abstract), restored, strict=True))
    out = [_fill(*next(it), sharding) if is_buffer(n) else n for n in leaves]
    return jax.tree.unflatten(treedef, out)


def with_sharding(abstract: Any, sharding: Any) -> Any:
    """ShapeDtypeStructs of `abstract` placed with `sharding` (a restore's target)."""
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), abstract
    )
