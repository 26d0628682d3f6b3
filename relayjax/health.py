"""Signed health margins of the environments' terminations, and their smooth minimum.

Every environment of `relayjax.envs` terminates when its state leaves a box (brax's "unhealthy"
test, with the constructor's default ranges, which `make_env` keeps): Hopper when its torso height
z <= 0.7, its torso angle |q[2]| >= 0.2 or any of |q[2:]|, |qd| >= 100; Walker2d when z is
outside (0.8, 2.0) or |q[2]| >= 1; Ant and Humanoid when z is outside (0.2, 1.0) and (1.0, 2.0);
the inverted pendulum when its pole angle |q[1]| > 0.2. `margins` writes each bound as a signed
distance (metres, radians, or qpos / qvel units), positive inside: a state is healthy exactly
when every margin is > 0, so the termination flag is `min(margins) <= 0` (tests pin this against
the env's own flag, and the ranges against brax's constructor defaults).

`soft_min` (-tau * logsumexp(-x / tau)) is the smooth surrogate the gradient search descends:
it lies below the true minimum by at most tau * log(n) and its gradient spreads over the terms
within a few tau of it, where the hard minimum's gradient is that of one term only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# env -> ((lower, upper) of the torso height z, bound of |angle|, index of the angle in q);
# None where the env has no such bound. brax's defaults (see the module docstring).
_Z_RANGE = {
    "hopper": (0.7, None),
    "walker2d": (0.8, 2.0),
    "ant": (0.2, 1.0),
    "humanoid": (1.0, 2.0),
}
_ANGLE = {"hopper": (0.2, 2), "walker2d": (1.0, 2), "inverted_pendulum": (0.2, 1)}
_STATE_BOUND = {"hopper": 100.0}  # |q[2:]| and |qd| (brax's healthy_state_range)
ENVS = ("hopper", "walker2d", "ant", "humanoid", "inverted_pendulum")


def brax_ranges(env_name: str) -> dict[str, tuple[float, float]]:
    """The ranges above in brax's constructor terms ({'healthy_z_range': (lo, hi), ...}, upper
    bounds without a limit as inf), so that a test can hold them against brax's defaults."""
    out = {}
    if env_name in _Z_RANGE:
        lo, hi = _Z_RANGE[env_name]
        out["healthy_z_range"] = (lo, float("inf") if hi is None else hi)
    if env_name in _ANGLE and env_name != "inverted_pendulum":
        b = _ANGLE[env_name][0]
        out["healthy_angle_range"] = (-b, b)
    if env_name in _STATE_BOUND:
        b = _STATE_BOUND[env_name]
        out["healthy_state_range"] = (-b, b)
    return out


def margins(env_name: str, pipeline_state) -> jax.Array:
    """[..., M]: the signed margins of one env's healthy box at a brax pipeline state (leading
    axes batch axes); healthy iff all are > 0. Raises for an env without a table."""
    if env_name not in ENVS:
        raise ValueError(f"no health margin for env {env_name!r}; known: {', '.join(ENVS)}")
    q = pipeline_state.q
    out = []
    if env_name in _Z_RANGE:
        z = pipeline_state.x.pos[..., 0, 2]
        lo, hi = _Z_RANGE[env_name]
        out.append(z - lo)
        if hi is not None:
            out.append(hi - z)
    if env_name in _ANGLE:
        bound, i = _ANGLE[env_name]
        out.append(bound - jnp.abs(q[..., i]))
    if env_name in _STATE_BOUND:
        vec = jnp.concatenate([q[..., 2:], pipeline_state.qd], axis=-1)
        out.append(_STATE_BOUND[env_name] - jnp.max(jnp.abs(vec), axis=-1))
    return jnp.stack(out, axis=-1)


def soft_min(x: jax.Array, tau: float, axis: int | tuple[int, ...] = -1) -> jax.Array:
    """Smooth minimum over `axis`: -tau * logsumexp(-x / tau), within tau * log(n) below min."""
    return -tau * jax.nn.logsumexp(-x / tau, axis=axis)
