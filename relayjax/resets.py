"""The vectorised auto-reset: one jitted step for a batch of envs, with per-env restarts.

Where an env's segment ended, it restarts either from the initial distribution d0 or from a row of
a snapshot pool, chosen per env by a boolean mask and rows supplied by the caller (a `ResetPlan`).
Everything is a select over snapshot fields: no host round trip, no extra physics.

Each env carries its own step limit (the episode length for a start from d0, a shorter L_r for a
start from a pool) and its own counters. Reaching the limit is a *truncation*, reported apart from
a *termination* (unhealthy or non-finite physics); the transition keeps the true last observation
of an ended segment so that learners can bootstrap from it.

Starts from d0 come from a bank of precomputed d0 states (`EnvState.d0`), because building a state
from d0 costs a forward pass while a restore from a snapshot costs nothing (see `relayjax.envs`).
`refresh_d0` draws a fresh bank; trainers call it once per jitted chunk, so d0 stays d0 up to the
rare env that resets twice within one chunk to the same bank row.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import State
from flax import struct

from relayjax.envs import Env, Snapshot, restorable, restore_into, snapshot


@struct.dataclass
class EnvState:
    """A batch of B envs. All fields have leading axis B except `d0` (leading axis D)."""

    core: State  # brax state of each env
    t: jax.Array  # int32: time index in the trajectory the state belongs to (snapshot.t)
    seg_t: jax.Array  # int32: steps since the current segment started
    limit: jax.Array  # int32: the current segment's step limit
    ep_return: jax.Array  # float32: return of the current segment so far
    from_pool: jax.Array  # bool: the current segment started from a pool
    d0: Snapshot  # [D] bank of initial states

    @property
    def obs(self) -> jax.Array:
        return self.core.obs

    @property
    def num_envs(self) -> int:
        return int(self.t.shape[0])


class Transition(NamedTuple):
    """One vectorised step, [B] (or [T, B] when stacked by a scan)."""

    obs: jax.Array  # observation the action was taken in
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array  # true next observation, *before* any reset (for bootstrapping)
    terminated: jax.Array  # bool: the simulator's own termination (a failure)
    truncated: jax.Array  # bool: the segment hit its step limit (not a failure)
    ep_return: jax.Array  # return of the segment, including this reward (read it where done)
    ep_length: jax.Array  # int32: steps in the segment, including this one
    from_pool: jax.Array  # bool: the segment that this step belongs to started from a pool
    t: jax.Array  # int32: time index of obs in its trajectory

    @property
    def done(self) -> jax.Array:
        return self.terminated | self.truncated


class ResetPlan(NamedTuple):
    """Where each env restarts if its segment ends at this step. All fields [B].

    Rows for envs that do not end are ignored, so a source may fill every row.
    """

    use_pool: jax.Array  # bool
    snapshot: Snapshot
    limit: jax.Array  # int32: step limit of a segment started from the pool


def d0_bank(env: Env, key: jax.Array, size: int) -> Snapshot:
    """`size` snapshots drawn from d0."""
    keys = jax.random.split(key, size)
    return jax.vmap(lambda k: snapshot(env.reset(k), 0))(keys)


def init(env: Env, key: jax.Array, num_envs: int, d0_size: int | None = None) -> EnvState:
    """B envs started from d0, with a d0 bank of `d0_size` rows (default: max(B, 256))."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    d0_size = d0_size or max(num_envs, 256)
    k_start, k_bank = jax.random.split(key)
    core = jax.vmap(env.reset)(jax.random.split(k_start, num_envs))
    zeros_i = jnp.zeros((num_envs,), jnp.int32)
    return EnvState(
        core=core,
        t=zeros_i,
        seg_t=zeros_i,
        limit=jnp.full((num_envs,), env.episode_length, jnp.int32),
        ep_return=jnp.zeros((num_envs,), jnp.float32),
        from_pool=jnp.zeros((num_envs,), bool),
        d0=d0_bank(env, k_bank, d0_size),
    )


def refresh_d0(env: Env, state: EnvState, key: jax.Array) -> EnvState:
    return state.replace(d0=d0_bank(env, key, len(state.d0)))


def lean(state: EnvState) -> EnvState:
    """What a training checkpoint keeps of a batch of envs (JAX physics): each env's
    `restorable` part and no d0 bank (None leaves; zeros once restored), as every training
    chunk draws a fresh bank (`refresh_d0`) before it steps. A Humanoid PPO population's
    checkpoint (5 seeds x 2,048 envs) takes 39 MiB with lean envs, 225 with whole ones."""
    return state.replace(core=restorable(state.core), d0=jax.tree.map(lambda _: None, state.d0))


def no_pool_plan(state: EnvState) -> ResetPlan:
    """A plan that sends every ended env back to d0."""
    b = state.num_envs
    return ResetPlan(
        use_pool=jnp.zeros((b,), bool),
        snapshot=jax.tree.map(lambda x: x[:1].repeat(b, 0), state.d0),
        limit=jnp.full((b,), 1, jnp.int32),
    )


def current_snapshots(state: EnvState) -> Snapshot:
    """Snapshots of the B current states (before the next action)."""
    return jax.vmap(snapshot)(state.core, state.t)


def _where(mask: jax.Array, a, b):
    def sel(x, y):
        m = mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
        return jnp.where(m, x, y)

    return jax.tree.map(sel, a, b)


def step(
    env: Env,
    state: EnvState,
    action: jax.Array,
    key: jax.Array,
    plan: ResetPlan | None = None,
) -> tuple[EnvState, Transition]:
    """Step B envs with `action` [B, action_size]; restart the ended ones from d0 or from `plan`."""
    nxt, terminated = jax.vmap(env.step)(state.core, action)
    seg_t = state.seg_t + 1
    ep_return = state.ep_return + nxt.reward
    truncated = (seg_t >= state.limit) & ~terminated
    done = terminated | truncated
    trans = Transition(
        obs=state.core.obs,
        action=action,
        reward=nxt.reward,
        next_obs=nxt.obs,
        terminated=terminated,
        truncated=truncated,
        ep_return=ep_return,
        ep_length=seg_t,
        from_pool=state.from_pool,
        t=state.t,
    )

    if plan is None:
        plan = no_pool_plan(state)
    use_pool = plan.use_pool & done
    d0_rows = jax.random.randint(key, (state.num_envs,), 0, len(state.d0))
    start = _where(use_pool, plan.snapshot, state.d0.take(d0_rows))
    # Only snapshot fields are selected: everything else in the simulator state is recomputed by
    # the next physics step, so a select over the whole mjx.Data would only cost bandwidth.
    merged = _where(done, start, jax.vmap(snapshot)(nxt, state.t + 1))
    core = jax.vmap(restore_into)(nxt, merged)
    new_limit = jnp.where(use_pool, plan.limit, env.episode_length).astype(jnp.int32)
    new = state.replace(
        core=core,
        t=merged.t,
        seg_t=jnp.where(done, 0, seg_t),
        limit=jnp.where(done, new_limit, state.limit),
        ep_return=jnp.where(done, 0.0, ep_return),
        from_pool=jnp.where(done, use_pool, state.from_pool),
    )
    return new, trans
