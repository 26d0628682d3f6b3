"""Which physics implementation steps the envs: MJX's JAX implementation or MuJoCo Warp.

brax's MJX envs step `mujoco.mjx` with `impl="jax"`. mujoco-mjx also runs MuJoCo Warp through the
same API (`impl="warp"`, needs `pip install 'relayjax[warp]'`), which on an H100 steps our models
1.5-1.9x (Humanoid), 1.05-1.5x (Ant) and 4.5-8x (Walker2d, Hopper) as fast as the JAX
implementation at 1k-32k worlds (docs/results.md, *Physics*). `warp_env` puts a brax env on Warp
and keeps brax's observations, rewards and terminations: they are computed by brax's own env code
from the same pipeline state, so only the physics step changes.

How the bridge works: brax's `PipelineEnv` calls a pipeline object's `init(sys, q, qd, act, ctrl,
debug)` and `step(sys, state, act, debug)`. `WarpPipeline` is such an object: it makes a Warp
`mjx.Data` from the MuJoCo model, runs `mjx.forward` / `mjx.step` with the Warp model, and fills
the fields brax's pipeline state adds to `mjx.Data` (q, qd and the link transforms x, xd) the way
brax's MJX pipeline does. Contacts stay inside Warp's data (brax's state gets `contact=None`): none
of our envs' observations read them.

What Warp changes for a caller:
- Warp allocates the contact buffers of all worlds of one vectorised call together
  (`naconmax`), so an env on Warp has a capacity: `worlds`, the most worlds one call may step
  (seeds x envs for a population, states x agents for a relay chunk). Beyond it Warp drops
  contacts and sets its `overflow` flag, which `overflowed(state)` reads. The room per world
  comes from a CPU MuJoCo rollout of the same model (its largest contact and constraint counts,
  doubled).
- Those contact buffers have no batch axis (the constraint rows do): index a batch of Warp
  states with `take` (or `mjx.Data`'s own indexing) and merge them with `mjx.Data.where`, not a
  leaf-by-leaf `tree.map`. Our resets never merge whole states: they write a snapshot's fields
  into a live state (`envs.restore_into`).
- A restore starts from a reset state's fields rather than zeros (`warp_template`).
- Not differentiable: gradient search (`relayjax.search`, method grad) needs `physics="jax"`.
- Not the same physics to the last digit: brax runs Humanoid's and Ant's Newton solver for one
  iteration, and the two implementations take that iteration differently (a qpos gap of 0.08 after
  one Humanoid env step; 1e-6 on Hopper). On a CPU a restored snapshot replays bit for bit on
  Warp as on JAX; on an H100 Warp's replays differ in the last bits (up to 2e-6 over 30 steps:
  its kernels sum in no fixed order). A state file records the physics it was generated on, and
  relay evaluation measures the reference replays on the physics it runs.

On an H100 the env layer on Warp ran Humanoid's relay evaluation 1.41x and PPO training 1.43x as
fast as on JAX (docs/results.md). The default stays "jax": the studies published here ran on it.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from typing import Any

import numpy as np

PHYSICS = ("jax", "warp")
# The process-wide choice for code that builds envs by name (train takes `--physics` instead).
ENV_VAR = "RELAYJAX_PHYSICS"
WORLDS_VAR = "RELAYJAX_WARP_WORLDS"
DEFAULT_WORLDS = 16384
# brax's solver settings live on its System's `opt`, not on the MuJoCo model it was loaded from.
OPT_FIELDS = ("timestep", "iterations", "ls_iterations", "solver", "disableflags", "cone")


def warp_installed() -> bool:
    """Whether warp-lang can be imported (mujoco-mjx's `impl="warp"` needs it)."""
    try:
        import warp  # noqa: F401
    except ImportError:
        return False
    return True


def resolve(physics: str | None = None) -> str:
    """The physics to use: `physics` if given, else $RELAYJAX_PHYSICS, else "jax".

    Raises ValueError for a name outside PHYSICS, and ImportError for "warp" without warp-lang.
    """
    source = "physics"
    if physics is None:
        physics, source = os.environ.get(ENV_VAR) or "jax", f"${ENV_VAR}"
    if physics not in PHYSICS:
        raise ValueError(f"{source} must be one of {', '.join(PHYSICS)}, got {physics!r}")
    if physics == "warp" and not warp_installed():
        raise ImportError(
            f"{source}=warp needs MuJoCo Warp: pip install 'relayjax[warp]' (warp-lang), "
            "or use physics jax"
        )
    return physics


def resolve_worlds(worlds: int | None = None) -> int:
    """Warp's capacity: `worlds` if given, else $RELAYJAX_WARP_WORLDS, else DEFAULT_WORLDS."""
    source = "worlds"
    if worlds is None:
        raw, source = os.environ.get(WORLDS_VAR), f"${WORLDS_VAR}"
        try:
            worlds = DEFAULT_WORLDS if raw is None else int(raw)
        except ValueError:
            raise ValueError(f"{source} must be a whole number, got {raw!r}") from None
    if worlds < 1:
        raise ValueError(f"{source} must be >= 1, got {worlds}")
    return int(worlds)


def mj_model(brax_env: Any) -> Any:
    """The env's MuJoCo model with the solver options brax set on its System (a copy)."""
    sys_ = brax_env.sys
    m = sys_.mj_model.__copy__()
    for f in OPT_FIELDS:
        value = getattr(sys_.opt, f)
        setattr(m.opt, f, float(value) if f == "timestep" else int(value))
    return m


def contact_bounds(m: Any, steps: int = 2000, seed: int = 0) -> tuple[int, int]:
    """(contacts, constraints) one world needs, with room to spare: twice the largest counts of a
    CPU rollout under uniform random controls (restarted when the model blows up), plus a
    margin."""
    import mujoco

    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    ncon = nefc = 0
    for _ in range(steps):
        d.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(m, d)
        if not np.all(np.isfinite(d.qpos)):
            mujoco.mj_resetData(m, d)
        ncon, nefc = max(ncon, d.ncon), max(nefc, d.nefc)
    return 2 * ncon + 8, 2 * nefc + 32


def put_warp_model(m: Any) -> Any:
    """`mjx.put_model(m, impl="warp")` with Warp's overflow messages off: brax's 1-iteration
    Newton solver (Ant, Humanoid) reaches its iteration limit at every step by design, and Warp
    would print that from every step of every world."""
    from mujoco import mjx

    mx = mjx.put_model(m, impl="warp")
    return mx.replace(opt=mx.opt.replace(_impl=mx.opt._impl.replace(warn_overflow=0)))


def _kinematics(sys: Any, data: Any) -> tuple[Any, Any]:
    """brax's link transforms x and world-frame link velocities xd from MJX data (as brax's MJX
    pipeline computes them)."""
    from brax.base import Motion, Transform

    x = Transform(pos=data.xpos[1:], rot=data.xquat[1:])
    cvel = Motion(vel=data.cvel[1:, 3:], ang=data.cvel[1:, :3])
    offset = data.xpos[1:, :] - data.subtree_com[sys.body_rootid[1:]]
    xd = Transform.create(pos=offset).vmap().do(cvel)
    return x, xd


@dataclasses.dataclass(frozen=True, eq=False)
class WarpPipeline:
    """brax's pipeline interface (init / step) over MuJoCo Warp. `model` is the MuJoCo model
    Warp's data is made from; naconmax covers all worlds of one call, njmax is per world."""

    model: Any
    naconmax: int
    njmax: int

    def init(self, sys: Any, q: Any, qd: Any, act: Any = None, ctrl: Any = None, debug=False):
        from brax.mjx.base import State
        from mujoco import mjx

        d = mjx.make_data(self.model, impl="warp", naconmax=self.naconmax, njmax=self.njmax)
        d = d.replace(qpos=q, qvel=qd)
        if act is not None:
            d = d.replace(act=act)
        if ctrl is not None:
            d = d.replace(ctrl=ctrl)
        d = mjx.forward(sys, d)
        x, xd = _kinematics(sys, d)
        return State(q=d.qpos, qd=d.qvel, x=x, xd=xd, contact=None, **d.__dict__)

    def step(self, sys: Any, state: Any, act: Any, debug: bool = False):
        from mujoco import mjx

        d = mjx.step(sys, state.replace(ctrl=act))
        x, xd = _kinematics(sys, d)
        return d.replace(q=d.qpos, qd=d.qvel, x=x, xd=xd)


def warp_env(brax_env: Any, worlds: int) -> Any:
    """A copy of the brax MJX env `brax_env` that steps MuJoCo Warp, for at most `worlds` worlds
    per vectorised call. brax's env code (observation, reward, termination) is unchanged."""
    import warp

    # else Warp prints a line for every kernel module it loads (the setting's name by version)
    if hasattr(warp, "LOG_WARNING"):
        warp.config.log_level = warp.LOG_WARNING
    else:
        warp.config.quiet = True
    m = mj_model(brax_env)
    ncon, nefc = contact_bounds(m)
    mx = put_warp_model(m)
    env = copy.copy(brax_env)
    env.sys = brax_env.sys.replace(**mx.__dict__)
    env._pipeline = WarpPipeline(model=m, naconmax=int(worlds) * ncon, njmax=nefc)
    return env


def warp_template(state: Any) -> dict[str, np.ndarray]:
    """The non-zero fields of one env state's pipeline state, by tree path, as numpy arrays: a
    restore on Warp starts from these instead of zeros. Warp's step reads more of the previous
    data than MJX's JAX step (which bodies are awake, the sparse layouts of actuator moments and
    dofs, kinematics): from zeros its next step diverges (by 9.7 in Hopper's observation within
    20 steps), from any reset state it replays a snapshot bit for bit. Warp's contact buffers are
    left out: shared by all worlds of a call, large, and rewritten by every step."""
    import jax

    out = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(state.pipeline_state):
        key = jax.tree_util.keystr(path)
        value = np.asarray(leaf)
        if not key.startswith("._impl.contact__") and np.any(value != 0):
            out[key] = value
    return out


def blank_state(state_shapes: Any, template: dict[str, np.ndarray]) -> Any:
    """A state of zeros shaped like `state_shapes` (a brax env state of ShapeDtypeStructs), with
    the Warp fields of `template` (see `warp_template`) set, as constants."""
    import jax
    import jax.numpy as jnp

    def fill(path, sd):
        key = jax.tree_util.keystr(path)
        head, _, tail = key.partition(".pipeline_state")
        value = template.get(tail) if not head and tail else None
        if value is not None and value.shape == sd.shape:
            return jnp.asarray(value, sd.dtype)
        return jnp.zeros(sd.shape, sd.dtype)

    return jax.tree_util.tree_map_with_path(fill, state_shapes)


def take(tree: Any, idx: Any) -> Any:
    """Rows `idx` of a batched pytree along its leading axis (a seed of a population, say),
    MJX data included: Warp's shared contact buffers have no batch axis, and `mjx.Data`'s own
    indexing leaves them whole."""
    import jax
    from mujoco import mjx

    return jax.tree.map(lambda x: x[idx], tree, is_leaf=lambda x: isinstance(x, mjx.Data))


def overflowed(state: Any) -> Any:
    """Whether Warp dropped contacts or constraints in the step that made `state` (a brax env
    state on Warp; always False on the JAX implementation)."""
    import jax.numpy as jnp

    ps = state.pipeline_state
    impl = getattr(ps, "_impl", None)
    flag = getattr(impl, "overflow", None)
    if flag is None:
        return jnp.zeros((), bool)
    return jnp.any(flag != 0)
