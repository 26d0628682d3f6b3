"""Flax networks shared by every agent, and the running observation normaliser.

Every policy network maps a (normalised) observation to a vector whose first `action_size` entries,
squashed by tanh, are the deterministic action. That single rule (`deterministic_action`) is what
relay evaluation, analysis and the exported policy format rely on; the remaining entries (the
log-std of a Gaussian) matter only to the learner that owns them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": nn.relu,
    "tanh": jnp.tanh,
    "swish": nn.swish,
    "elu": nn.elu,
}
POLICY_KINDS = ("tanh_gaussian", "deterministic")
CRITIC_KINDS = ("twin_q", "value")


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    activation: str = "relu"
    out_scale: float = 1.0  # scale of the last layer's init; small values start policies near 0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        for h in self.hidden:
            x = act(nn.Dense(h, kernel_init=nn.initializers.lecun_uniform())(x))
        init = nn.initializers.variance_scaling(self.out_scale, "fan_in", "uniform")
        return nn.Dense(self.out, kernel_init=init)(x)


class TwinQ(nn.Module):
    """Two independent Q(s, a) heads; returns [..., 2]."""

    hidden: Sequence[int]
    activation: str = "relu"
    n: int = 2

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], -1)
        qs = [MLP(self.hidden, 1, self.activation, name=f"q{i}")(x)[..., 0] for i in range(self.n)]
        return jnp.stack(qs, -1)


def check_activation(name: str) -> str:
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; choose one of {', '.join(ACTIVATIONS)}")
    return name


def policy_network(kind: str, action_size: int, hidden: Sequence[int], activation: str) -> MLP:
    """The policy MLP for `kind`: 2*A outputs (mean, log-std) or A outputs (deterministic)."""
    if kind not in POLICY_KINDS:
        raise ValueError(f"unknown policy kind {kind!r}; choose one of {', '.join(POLICY_KINDS)}")
    out = 2 * action_size if kind == "tanh_gaussian" else action_size
    return MLP(tuple(hidden), out, check_activation(activation), out_scale=0.01)


def critic_network(kind: str, hidden: Sequence[int], activation: str) -> nn.Module:
    if kind == "twin_q":
        return TwinQ(tuple(hidden), check_activation(activation))
    if kind == "value":
        return MLP(tuple(hidden), 1, check_activation(activation))
    raise ValueError(f"unknown critic kind {kind!r}; choose one of {', '.join(CRITIC_KINDS)}")


def deterministic_action(net_out: jax.Array, action_size: int) -> jax.Array:
    return jnp.tanh(net_out[..., :action_size])


# --------------------------------------------------------------------------------------------
# Running observation normaliser (parallel Welford / Chan et al. update over a batch).


class Normalizer(NamedTuple):
    mean: jax.Array  # [obs_size]
    var: jax.Array  # [obs_size]
    count: jax.Array  # [] float32, number of observations seen


def normalizer_init(size: int) -> Normalizer:
    return Normalizer(jnp.zeros((size,)), jnp.ones((size,)), jnp.zeros(()))


def normalizer_update(norm: Normalizer, x: jax.Array) -> Normalizer:
    """Fold a batch x [..., size] into the running mean and variance."""
    x = x.reshape(-1, x.shape[-1])
    n = jnp.asarray(x.shape[0], jnp.float32)
    b_mean = jnp.mean(x, 0)
    b_var = jnp.var(x, 0)
    total = norm.count + n
    delta = b_mean - norm.mean
    mean = norm.mean + delta * n / total
    m2 = norm.var * norm.count + b_var * n + delta**2 * norm.count * n / total
    return Normalizer(mean, m2 / total, total)


def normalize(norm: Normalizer | None, x: jax.Array, clip: float = 10.0) -> jax.Array:
    """(x - mean) / std, clipped; identity when `norm` is None or has seen nothing yet."""
    if norm is None:
        return x
    std = jnp.sqrt(jnp.maximum(norm.var, 1e-6))
    y = jnp.clip((x - norm.mean) / std, -clip, clip)
    return jnp.where(norm.count > 0, y, x)
