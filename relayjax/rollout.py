"""The collector every trainer shares, the reset-source seam, and plain evaluation rollouts.

Reset sources
-------------
A reset source decides where ended envs restart. It is a static, hashable object (its config)
whose dynamic part is a pytree `source_state`, with three pure functions:

  init(key)                                       -> source_state
  plan(source_state, env_state, key, value_fn)    -> ResetPlan   (rows for every env; see resets)
  observe(source_state, prev_snapshots, trans)    -> source_state (take in what was just visited)

plus `metrics(source_state) -> dict` for logging. A source may also define
`plan_and_update(source_state, env_state, key, value_fn) -> (ResetPlan, source_state)`; the
collector then calls it instead of `plan`, so that the source can record what it chose (the STA
pool logs the value of its chosen candidates this way). `value_fn(obs [N, obs_size]) -> [N]` is the
learner's own value estimate (Q(s, pi(s)) for SAC/TD3, V(s) for PPO), handed in by the trainer so
that the source knows nothing of the learner. `D0Source` (ordinary resets) lives here; the STA pool
is in `relayjax.sta`, the naive method's pool in `relayjax.naive`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple, Protocol

import jax
import jax.numpy as jnp
from brax.envs.base import State

from relayjax import resets
from relayjax.envs import Env, Snapshot
from relayjax.resets import EnvState, ResetPlan, Transition

ValueFn = Callable[[jax.Array], jax.Array]
PolicyFn = Callable[[jax.Array, jax.Array], jax.Array]  # (obs [B, O], key) -> action [B, A]


class ResetSource(Protocol):
    # what the paper's tables call an agent trained with this source ("sta", "naive"), or None
    # for ordinary d0 resets; exported policies record it as their `method`
    method: ClassVar[str | None]

    def init(self, key: jax.Array) -> Any: ...

    def plan(
        self, source_state: Any, env_state: EnvState, key: jax.Array, value_fn: ValueFn
    ) -> ResetPlan | None: ...

    def observe(self, source_state: Any, prev: Snapshot, trans: Transition) -> Any: ...

    def metrics(self, source_state: Any) -> dict[str, jax.Array]: ...


@dataclasses.dataclass(frozen=True)
class D0Source:
    """Every ended env restarts from d0 and plays a full episode."""

    method: ClassVar[str | None] = None

    def init(self, key: jax.Array) -> Any:
        return ()

    def plan(self, source_state, env_state, key, value_fn) -> ResetPlan | None:
        return None

    def observe(self, source_state, prev, trans):
        return source_state

    def metrics(self, source_state) -> dict[str, jax.Array]:
        return {}


class RolloutState(NamedTuple):
    env: EnvState
    source: Any


def collect_step(
    env: Env,
    source: ResetSource,
    policy: PolicyFn,
    value_fn: ValueFn,
    carry: RolloutState,
    key: jax.Array,
) -> tuple[RolloutState, Transition]:
    """One vectorised step: act, step, restart ended envs as the source plans, let it observe."""
    k_act, k_plan, k_reset = jax.random.split(key, 3)
    action = policy(carry.env.obs, k_act)
    plan_and_update = getattr(source, "plan_and_update", None)
    if plan_and_update is not None:
        plan, src = plan_and_update(carry.source, carry.env, k_plan, value_fn)
    else:
        plan, src = source.plan(carry.source, carry.env, k_plan, value_fn), carry.source
    prev = resets.current_snapshots(carry.env)
    env_state, trans = resets.step(env, carry.env, action, k_reset, plan)
    return RolloutState(env_state, source.observe(src, prev, trans)), trans


def collect(
    env: Env,
    source: ResetSource,
    policy: PolicyFn,
    value_fn: ValueFn,
    carry: RolloutState,
    key: jax.Array,
    num_steps: int,
) -> tuple[RolloutState, Transition]:
    """`num_steps` vectorised steps under one scan; transitions stacked as [T, B, ...]."""

    def body(c, k):
        return collect_step(env, source, policy, value_fn, c, k)

    return jax.lax.scan(body, carry, jax.random.split(key, num_steps))


def episode_stats(trans: Transition) -> dict[str, jax.Array]:
    """Sums over the ended segments in a batch of transitions (any leading shape).

    'ordinary' = segments that started from d0; their return and termination count are the
    learning-curve numbers. Returns sums and counts, so chunks can be added before dividing.
    """
    done = trans.done
    ordinary = done & ~trans.from_pool
    f = lambda m: jnp.sum(m.astype(jnp.float32))  # noqa: E731
    return {
        "episodes": f(ordinary),
        "return_sum": jnp.sum(jnp.where(ordinary, trans.ep_return, 0.0)),
        "length_sum": jnp.sum(jnp.where(ordinary, trans.ep_length, 0)).astype(jnp.float32),
        "terminations": f(ordinary & trans.terminated),
        "pool_segments": f(done & trans.from_pool),
        "pool_terminations": f(done & trans.from_pool & trans.terminated),
    }


# --------------------------------------------------------------------------------------------
# Fixed-length rollouts without resets (evaluation and relay evaluation)


class Unroll(NamedTuple):
    """Per-env results of a fixed-length rollout from given start states, [N] each."""

    ret: jax.Array  # return up to and including the first termination
    length: jax.Array  # int32: steps until the first termination (num_steps if none)
    terminated: jax.Array  # bool: terminated within num_steps
    ret_at: jax.Array  # [len(checkpoints), N] return over the first c steps, up to termination
    ret_through_at: jax.Array  # [len(checkpoints), N] same, but playing on through terminations


Tap = Callable[[Any, jax.Array, State, State, jax.Array], tuple[Any, Any]]


def unroll(
    env: Env,
    act: Callable[[jax.Array], jax.Array],
    start: State,
    num_steps: int,
    checkpoints: tuple[int, ...] = (),
) -> Unroll:
    """Run `act(obs [N, O]) -> action [N, A]` for num_steps from `start` (a batched brax state).

    Physics keeps running after a termination, so one rollout answers both the simulator-failure
    definition and the paper's appendix variant that plays on and judges by return.
    """
    return unroll_tapped(env, act, start, num_steps, checkpoints)[0]


def unroll_tapped(
    env: Env,
    act: Callable[[jax.Array], jax.Array],
    start: State,
    num_steps: int,
    checkpoints: tuple[int, ...] = (),
    tap: Tap | None = None,
    tap_init: Any = None,
) -> tuple[Unroll, Any, Any]:
    """`unroll`, plus an optional tap that sees every step: the same loop, so that state
    generation (which records snapshots and per-step rewards) and relay evaluation share it.

    `tap(tap_carry, i, state, next_state, terminated) -> (tap_carry, y)` is called after step i
    (0-based) with the batched state before the step, the state after it and the step's
    termination flags [N]; the ys are stacked to [num_steps, ...]. Returns
    (Unroll, final tap_carry, ys); without a tap the last two are `tap_init` and None.
    """
    n = start.obs.shape[0]
    cps = jnp.asarray(checkpoints or (num_steps,), jnp.int32)

    def body(c, i):
        core, alive, ret, length, ret_at, ret_thr, ret_thr_at, tc = c
        nxt, term = jax.vmap(env.step)(core, act(core.obs))
        y = None
        if tap is not None:
            tc, y = tap(tc, i, core, nxt, term)
        r = nxt.reward
        ret = ret + jnp.where(alive, r, 0.0)
        ret_thr = ret_thr + r
        newly = alive & term
        length = jnp.where(newly, i + 1, length)
        alive = alive & ~term
        hit = (i + 1) == cps  # [C]
        ret_at = jnp.where(hit[:, None], ret[None], ret_at)
        ret_thr_at = jnp.where(hit[:, None], ret_thr[None], ret_thr_at)
        return (nxt, alive, ret, length, ret_at, ret_thr, ret_thr_at, tc), y

    zf = jnp.zeros((n,), jnp.float32)
    zc = jnp.zeros((cps.shape[0], n), jnp.float32)
    full = jnp.full((n,), num_steps, jnp.int32)
    init = (start, jnp.ones((n,), bool), zf, full, zc, zf, zc, tap_init)
    (_, alive, ret, length, ret_at, _, ret_thr_at, tc), ys = jax.lax.scan(
        body, init, jnp.arange(num_steps)
    )
    return Unroll(ret, length, ~alive, ret_at, ret_thr_at), tc, ys


def evaluate(
    env: Env,
    act: Callable[[jax.Array], jax.Array],
    key: jax.Array,
    num_episodes: int,
    num_steps: int | None = None,
) -> dict[str, jax.Array]:
    """Ordinary evaluation: `num_episodes` episodes from d0 with a deterministic policy
    `act(obs [E, O]) -> [E, A]`.

    Returns mean return, failure (termination) rate and mean length over the episodes. Stepping
    stops once all have terminated (`play_episodes`).
    """
    out = evaluate_batched(env, lambda obs: act(obs[0])[None], key[None], num_episodes, num_steps)
    return {k: v[0] for k, v in out.items()}


def evaluate_batched(
    env: Env,
    act: Callable[[jax.Array], jax.Array],
    keys: jax.Array,
    num_episodes: int,
    num_steps: int | None = None,
) -> dict[str, jax.Array]:
    """`evaluate` of S policies at once: keys [S, 2]; `act(obs [S, E, O]) -> [S, E, A]`, policy
    s acting on the rows of its own E episodes (whose starts are those `evaluate` draws from
    keys[s]). Returns each policy's means, [S] each (`play_policies` has the episodes)."""
    ep = play_policies(env, act, keys, num_episodes, num_steps)
    f = lambda x: jnp.mean(x.astype(jnp.float32), 1)  # noqa: E731
    return {
        "eval_return": f(ep.ret),
        "eval_failure_rate": f(ep.terminated),
        "eval_length": f(ep.length),
    }


def play_policies(
    env: Env,
    act: Callable[[jax.Array], jax.Array],
    keys: jax.Array,
    num_episodes: int,
    num_steps: int | None = None,
) -> Episodes:
    """E episodes from d0 for each of S policies: keys [S, 2] (policy s's starts are those
    `evaluate` draws from keys[s]); `act(obs [S, E, O]) -> [S, E, A]`. Returns `Episodes` whose
    ret / length / terminated are [S, E].

    All S x E episodes step as one batch of envs, not under a vmap over the policies, so that
    stepping stops when the last of them has ended: a vmapped `lax.cond` runs both branches.
    """
    s, e = keys.shape[0], int(num_episodes)
    # one vmap over the S x E starts' keys, not a vmap of vmaps whose states are then reshaped:
    # the same states, and Warp's data (whose contact buffers are shared by all worlds of a call,
    # not batched) cannot be reshaped leaf by leaf
    flat_keys = jax.vmap(lambda k: jax.random.split(k, e))(keys).reshape((s * e,) + keys.shape[1:])
    flat = jax.vmap(env.reset)(flat_keys)

    def act_flat(obs: jax.Array) -> jax.Array:
        a = act(obs.reshape((s, e) + obs.shape[1:]))
        return a.reshape((s * e,) + a.shape[2:])

    ep = play_episodes(env, act_flat, flat, num_steps or env.episode_length)
    per = lambda x: x.reshape(s, e)  # noqa: E731
    return Episodes(per(ep.ret), per(ep.length), per(ep.terminated), ep.played)


class Episodes(NamedTuple):
    """`play_episodes`' results: `Unroll`'s first three, [N] each ([S, E] from
    `play_policies`), and the steps it played."""

    ret: jax.Array
    length: jax.Array
    terminated: jax.Array
    played: jax.Array  # int32 scalar: steps simulated, the longest length (num_steps at most)


def play_episodes(
    env: Env,
    act: Callable[[jax.Array], jax.Array],
    start: State,
    num_steps: int,
) -> Episodes:
    """`unroll`'s (ret, length, terminated) [N] from `start`, but simulating no step after the
    last env has terminated: a scan of num_steps whose body steps the envs under a `lax.cond`
    on any of them being alive, and otherwise passes its carry through.

    An agent early in training falls within ~100 of its 1000 steps, so this makes its ordinary
    evaluations several times cheaper (Hopper, 2 seeds x 4 episodes on a 2-core CPU: 1.2 s
    against 7-13 s). A scan, not a while loop: XLA compiles this one about as fast as `unroll`
    and the while loop about 1.5x slower (its HLO came out twice the size). The numbers are
    `unroll`'s: nothing is counted after an env terminates, and the envs still running step as
    they would, up to float rounding in the policy (XLA may fuse its arithmetic differently
    inside the cond's branch; a high-gain feedback controller on inverted_pendulum turned that
    into episodes a few steps longer or shorter). Under vmap the cond becomes a select and
    every step runs, so batch several policies' episodes into one env batch instead
    (`evaluate_batched`).
    """
    n = start.obs.shape[0]

    def step(c, i):
        core, alive, ret, length, played = c
        nxt, term = jax.vmap(env.step)(core, act(core.obs))
        ret = ret + jnp.where(alive, nxt.reward, 0.0)
        ended = alive & term
        return nxt, alive & ~ended, ret, jnp.where(ended, i + 1, length), played + 1

    def body(c, i):
        return jax.lax.cond(jnp.any(c[1]), step, lambda c, i: c, c, i), None

    init = (
        start,
        jnp.ones((n,), bool),
        jnp.zeros((n,), jnp.float32),
        jnp.full((n,), num_steps, jnp.int32),
        jnp.int32(0),
    )
    (_, alive, ret, length, played), _ = jax.lax.scan(body, init, jnp.arange(num_steps))
    return Episodes(ret, length, ~alive, played)
