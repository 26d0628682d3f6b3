"""MJX environments whose full simulator state can be saved and restored exactly.

`make_env(name)` returns an `Env`: a brax MJX environment (Humanoid, Walker2d, Hopper, Ant, with the
paper's termination = the simulator's own "unhealthy" test, and a 1000-step episode limit), plus the
small inverted pendulum used by the CPU learning tests.

Snapshots and why they are exact
--------------------------------
A `Snapshot` holds qpos, qvel, the last control, the constraint solver's warm start
(`qacc_warmstart`), the link transforms brax keeps in its pipeline state (`xpos`, `xquat`), the
observation recorded at that moment and the time index t.

- `mjx.step` recomputes every derived quantity (kinematics, contacts, constraint forces) from qpos,
  qvel, ctrl and qacc_warmstart before it integrates, so those four determine the physics exactly.
  The solver runs a bounded number of iterations from its warm start, so without `qacc_warmstart`
  the first restored step differs at float-rounding level and Humanoid amplifies that.
- brax stores link positions *before* integration (one substep behind qpos), and the rewards of
  Hopper, Walker2d, Ant (forward velocity) and Humanoid (centre-of-mass velocity) difference the
  previous state's link positions. Recomputing them from qpos at a restore changes the first reward,
  and the Humanoid observation by up to ~10 in absolute value. We keep them instead.
- The observation is stored as recorded, so a test agent sees exactly what the stranger saw.
- `restore` writes a snapshot into a state of zeros (no physics): until the first step recomputes
  them, derived fields (kinematics, contacts, brax's link velocities `xd`) read as zero. Read a
  restored state's observation, not its pipeline state. Rebuilding it with brax's `pipeline_init`
  instead is not exact: its forward pass re-normalises free-joint quaternions in qpos (an ulp for
  some states), and Humanoid and Ant amplify that within tens of steps.

Measured on the CPU (jax 0.10.2, mujoco-mjx 3.17.0, float32): after `restore` or `restore_into`
every later qpos, observation, reward and done flag is bit-identical to the original trajectory on
all four environments (tests/test_envs.py pins this with zero tolerance over 30 steps). XLA may
compile a batch of another size differently: on the CPU the physics stays bit-identical, but a
reward can round differently by an ulp (Hopper's forward velocity, seen at 3 of 20 steps of one
replayed state); on a GPU, fusions may differ more. So replays of restored states at another batch
shape need not be bit-exact; relay evaluation therefore measures the stranger's own reference
replay instead of assuming it.

Non-finite physics (NaN or inf in qpos, qvel, the reward or the observation) is treated as a
termination of that env: the reward and observation are zeroed so nothing non-finite reaches a
replay buffer, and the resets in `relayjax.resets` overwrite the whole simulator state.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import warnings
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from relayjax import physics as physics_impl

# mujoco.mjx prints a line when its optional warp backend is missing, and brax warns on every
# model load that its own pipelines are unmaintained (we use MJX, which is): keep both quiet.
warnings.filterwarnings("ignore", message="Brax System, piplines and environments")
with contextlib.redirect_stdout(io.StringIO()):
    from brax import envs as brax_envs
    from brax.envs.base import State

# The environments of the paper, plus a tiny one for fast CPU learning tests.
PAPER_ENVS = ("humanoid", "walker2d", "hopper", "ant")
TEST_ENVS = ("inverted_pendulum",)
ENV_NAMES = PAPER_ENVS + TEST_ENVS
EPISODE_LENGTH = 1000


@struct.dataclass
class Snapshot:
    """Everything needed to restart the simulator mid-episode. Leading axes are batch axes.

    Shapes for one state: qpos [nq], qvel [nv], ctrl [nu], qacc_warmstart [nv], xpos [nbody-1, 3],
    xquat [nbody-1, 4] (brax's link transforms, world body excluded), obs [obs_size], t [] int32
    (steps since the start of the episode the state was recorded in).
    """

    qpos: jax.Array
    qvel: jax.Array
    ctrl: jax.Array
    qacc_warmstart: jax.Array
    xpos: jax.Array
    xquat: jax.Array
    obs: jax.Array
    t: jax.Array

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.t.shape

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def take(self, idx: jax.Array) -> Snapshot:
        """Rows `idx` of a batched snapshot (gather along the leading axis)."""
        return jax.tree.map(lambda x: x[idx], self)

    def to_numpy(self) -> dict[str, np.ndarray]:
        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_numpy(cls, arrays: dict[str, Any], prefix: str = "") -> Snapshot:
        names = [f.name for f in dataclasses.fields(cls)]
        missing = [n for n in names if prefix + n not in arrays]
        if missing:
            raise ValueError(f"not a snapshot file: missing arrays {missing} (prefix {prefix!r})")
        return cls(**{n: jnp.asarray(arrays[prefix + n]) for n in names})


def snapshot(state: State, t: jax.Array | int = 0) -> Snapshot:
    """The snapshot of a brax state (vmappable: batch the state and t together)."""
    ps = state.pipeline_state
    return Snapshot(
        qpos=ps.qpos,
        qvel=ps.qvel,
        ctrl=ps.ctrl,
        qacc_warmstart=ps.qacc_warmstart,
        xpos=ps.x.pos,
        xquat=ps.x.rot,
        obs=state.obs,
        t=jnp.asarray(t, jnp.int32),
    )


def restore_into(state: State, snap: Snapshot) -> State:
    """Overwrite a live brax state with a snapshot, without any physics computation.

    Exact because the next `mjx.step` recomputes every derived field from the ones written here.
    This is the fast path used by the vectorised resets (a select, no forward pass).
    """
    ps = _write_snapshot(state.pipeline_state, snap)
    zero = jnp.zeros_like(state.reward)
    return state.replace(pipeline_state=ps, obs=snap.obs, reward=zero, done=zero)


def _write_snapshot(ps: Any, snap: Snapshot) -> Any:
    """Pipeline state `ps` with the fields a snapshot holds written over (brax keeps q / qd
    beside MJX's qpos / qvel)."""
    return ps.replace(
        qpos=snap.qpos,
        q=snap.qpos,
        qvel=snap.qvel,
        qd=snap.qvel,
        ctrl=snap.ctrl,
        qacc_warmstart=snap.qacc_warmstart,
        x=ps.x.replace(pos=snap.xpos, rot=snap.xquat),
    )


def restorable(state: State) -> State:
    """`state` with None for every pipeline-state leaf that the next `mjx.step` recomputes
    (kinematics, contacts, the solver's matrices; about nine tenths of a Humanoid state's
    bytes): it keeps what `restore_into` writes, the time and the constraint types. With zeros
    for the Nones, one step later the state is bit-identical to the original's next one, on
    the JAX implementation (Warp's restore starts from a template instead: keep its states
    whole). The state's obs, reward, done, metrics and info stay. Training checkpoints keep
    their envs so (`relayjax.resets.lean`)."""
    ps = state.pipeline_state
    blank = jax.tree.map(lambda _: None, ps)
    # the time: the physics does not read it, but it goes on counting
    kept = _write_snapshot(blank, snapshot(state)).replace(time=ps.time)
    impl = getattr(ps, "_impl", None)
    if hasattr(impl, "efc_type"):  # set once by make_data, not by a step (nor read by it)
        kept = kept.replace(_impl=blank._impl.replace(efc_type=impl.efc_type))
    return state.replace(pipeline_state=kept)


@dataclasses.dataclass(frozen=True)
class Env:
    """A paper environment on the MJX backend. Hashable, so it can be closed over by jitted code.

    `step` takes actions in [-1, 1] (clipped) and returns the next brax state and a boolean
    `terminated` (unhealthy or non-finite). Time limits are not handled here: see `relayjax.resets`.
    """

    name: str
    brax_env: Any = dataclasses.field(compare=False, hash=False, repr=False)
    episode_length: int = EPISODE_LENGTH
    options: tuple[tuple[str, Any], ...] = ()  # constructor kwargs, part of the identity
    physics: str = "jax"  # relayjax.physics.PHYSICS: MJX's JAX implementation or MuJoCo Warp
    worlds: int = 0  # on Warp, the most worlds one vectorised call steps (0 on JAX)
    # on Warp, the non-zero Warp fields of a reset state, that a restore starts from
    warp_template: Any = dataclasses.field(default=None, compare=False, hash=False, repr=False)

    @functools.cached_property
    def obs_size(self) -> int:
        # brax's observation_size runs a reset op by op (slow, minutes on a GPU); trace it instead
        return int(self._state_shapes.obs.shape[-1])

    @property
    def action_size(self) -> int:
        return int(self.brax_env.action_size)

    @property
    def dt(self) -> float:
        return float(self.brax_env.dt)

    def reset(self, key: jax.Array) -> State:
        """A state from the initial distribution d0 (vmappable over keys)."""
        return _reset(self, key)

    def step(self, state: State, action: jax.Array) -> tuple[State, jax.Array]:
        return _step(self, state, action)

    def _reset(self, key: jax.Array) -> State:
        return _as_float_reward(self.brax_env.reset(key))

    def _step(self, state: State, action: jax.Array) -> tuple[State, jax.Array]:
        action = jnp.clip(action, -1.0, 1.0)
        nxt = _as_float_reward(self.brax_env.step(state, action))
        ps = nxt.pipeline_state
        finite = (
            jnp.all(jnp.isfinite(ps.qpos))
            & jnp.all(jnp.isfinite(ps.qvel))
            & jnp.isfinite(nxt.reward)
            & jnp.all(jnp.isfinite(nxt.obs))
        )
        terminated = (nxt.done > 0) | ~finite
        nxt = nxt.replace(
            reward=jnp.where(finite, nxt.reward, 0.0),
            obs=jnp.where(finite, nxt.obs, 0.0),
            done=terminated.astype(nxt.done.dtype),
        )
        return nxt, terminated

    @functools.cached_property
    def _state_shapes(self) -> State:
        """Shapes and dtypes of one brax state of this env (traced once, no physics)."""
        return jax.eval_shape(self.reset, jax.random.PRNGKey(0))

    def restore(self, snap: Snapshot) -> State:
        """A fresh brax state from a snapshot (vmappable), with no physics: `restore_into` a
        state of zeros. Every field the next step reads is written; the rest (kinematics,
        contacts, solver quantities) are zeros that `mjx.step` recomputes before it integrates,
        and metrics / info / time start at zero. Rebuilding the state with brax's
        `pipeline_init` instead would run a forward pass that moves qpos by up to 1 ulp on the
        free-joint envs (measured 1.2e-7 on Humanoid), which Humanoid and Ant amplify into
        visibly different trajectories within 25 steps; it would also compile a whole forward
        pass into every program that restores."""
        if self.physics == "warp":
            blank = physics_impl.blank_state(self._state_shapes, self.warp_template)
        else:
            blank = jax.tree.map(lambda v: jnp.zeros(v.shape, v.dtype), self._state_shapes)
        return restore_into(blank, snap)

    def snapshot_spec(self) -> Snapshot:
        """Shapes and dtypes of one snapshot (a pytree of ShapeDtypeStruct)."""
        return jax.eval_shape(lambda s: snapshot(s, 0), self._state_shapes)


# One env's reset and step, each traced once per process and env: every program that resets or
# steps an env (training chunks, evaluation, relay kernels, their vmaps over envs and seeds) calls
# these, and jit reuses their jaxpr instead of tracing MJX's Python again (seconds per program on
# a CPU). XLA inlines the call, so the compiled programs are the same as with the step traced in
# place. Env is static: equal envs (same name, length and options) share the trace.
_reset = jax.jit(Env._reset, static_argnums=0)
_step = jax.jit(Env._step, static_argnums=0)


def _as_float_reward(state: State) -> State:
    # Some brax envs return python-float rewards and weakly typed metrics; make every leaf a
    # strongly typed array, so that a jitted loop's carry keeps one type and compiles once.
    state = state.replace(
        reward=jnp.asarray(state.reward, jnp.float32), done=jnp.asarray(state.done, jnp.float32)
    )
    return jax.tree.map(_strong, state)


def _strong(x: Any) -> Any:
    # adding a strongly typed zero is the public way to drop a weak type inside jit
    if isinstance(x, jax.Array | float | int) and not isinstance(x, bool):
        x = jnp.asarray(x)
        if x.dtype != jnp.bool_:
            return x + jnp.zeros((), x.dtype)
    return x


_ENV_KWARGS: dict[str, dict[str, Any]] = {
    # brax's defaults already follow gym's v3 termination ranges; we only pin the backend.
    "humanoid": {},
    "walker2d": {},
    "hopper": {},
    "ant": {},
    "inverted_pendulum": {},
}


def make_env(
    name: str,
    episode_length: int = EPISODE_LENGTH,
    physics: str | None = None,
    worlds: int | None = None,
    **kwargs: Any,
) -> Env:
    """The MJX environment `name` (one of ENV_NAMES). Extra kwargs go to the brax constructor.

    physics: "jax" (MJX's JAX implementation, brax's own) or "warp" (MuJoCo Warp); None takes
    $RELAYJAX_PHYSICS, else "jax" (see `relayjax.physics`). worlds: Warp's capacity, the most
    worlds one vectorised call may step; None takes $RELAYJAX_WARP_WORLDS, else 16384.
    """
    if name not in ENV_NAMES:
        raise ValueError(f"unknown env {name!r}; choose one of {', '.join(ENV_NAMES)}")
    if episode_length < 1:
        raise ValueError(f"episode_length must be >= 1, got {episode_length}")
    physics = physics_impl.resolve(physics)
    options = {**_ENV_KWARGS[name], **kwargs}
    brax_env = brax_envs.get_environment(name, backend="mjx", **options)
    capacity = 0
    if physics == "warp":
        capacity = physics_impl.resolve_worlds(worlds)
        brax_env = physics_impl.warp_env(brax_env, capacity)
    env = Env(
        name=name,
        brax_env=brax_env,
        episode_length=episode_length,
        options=tuple(sorted(options.items())),
        physics=physics,
        worlds=capacity,
    )
    if physics == "warp":
        template = physics_impl.warp_template(_reset(env, jax.random.PRNGKey(0)))
        env = dataclasses.replace(env, warp_template=template)
    return env


def random_policy(action_size: int) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """A uniform random policy (obs, key) -> action, for smoke runs and benchmarks."""

    def act(obs: jax.Array, key: jax.Array) -> jax.Array:
        return jax.random.uniform(key, obs.shape[:-1] + (action_size,), minval=-1.0, maxval=1.0)

    return act
