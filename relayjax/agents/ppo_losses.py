"""The pure maths of PPO, kept apart from rollouts and state so that it can be tested on hand-made
data and reused by SA-PPO and ATLA-PPO: GAE with terminations and truncations, the tanh-squashed
Gaussian, the clipped-surrogate loss, and running return statistics for reward normalisation.

Conventions: T is time, B the batch of envs, A the action size. Actions are stored *before* the
tanh (`u`, so a = tanh(u)): the tanh Jacobian is the same for the behaviour and the target policy
and cancels in the importance ratio, so log-probabilities are those of the Gaussian over u.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from relayjax.networks import Normalizer, normalizer_init, normalizer_update

_LOG_2PI = math.log(2.0 * math.pi)

# --------------------------------------------------------------------------------------------
# Generalised advantage estimation


def gae(
    reward: jax.Array,
    value: jax.Array,
    next_value: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    discount: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """Advantages and value targets over a [T, B] rollout with auto-resets.

    reward, value = V(obs_t), next_value = V(next_obs_t) where next_obs_t is the *true* next
    observation (before any reset), terminated / truncated bool: all [T, B].

    A termination is an absorbing state: no bootstrap. A truncation (time limit, end of a pool
    segment) is not: its TD error bootstraps from V(true last obs). Either way the advantage
    recursion stops there, because obs_{t+1} belongs to a new segment. The last step of the rollout
    bootstraps from next_value like any other step, so no separate bootstrap value is needed.

    Returns (advantage [T, B], target [T, B] = advantage + value).
    """
    not_term = 1.0 - terminated.astype(reward.dtype)
    cont = 1.0 - (terminated | truncated).astype(reward.dtype)
    delta = reward + discount * not_term * next_value - value

    def body(acc, x):
        d, c = x
        acc = d + discount * gae_lambda * c * acc
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(value[0]), (delta, cont), reverse=True)
    return adv, adv + value


# --------------------------------------------------------------------------------------------
# The tanh-squashed diagonal Gaussian (the 'tanh_gaussian' policy kind)


class Gaussian(NamedTuple):
    """A diagonal Gaussian over the pre-tanh action u; mean and std [..., A]."""

    mean: jax.Array
    std: jax.Array


def gaussian_from_output(net_out: jax.Array, action_size: int, min_std: float) -> Gaussian:
    """Split a policy network's 2*A outputs into mean and std = softplus(raw) + min_std.

    softplus keeps the std positive and smooth; min_std stops it collapsing to 0, which would blow
    up the log-probabilities. tanh(mean) is the shared deterministic action (`networks`).
    """
    mean = net_out[..., :action_size]
    std = jax.nn.softplus(net_out[..., action_size:]) + min_std
    return Gaussian(mean, std)


def log_prob(dist: Gaussian, u: jax.Array) -> jax.Array:
    """log N(u; mean, std) summed over the action axis: [...]."""
    z = (u - dist.mean) / dist.std
    return jnp.sum(-0.5 * z * z - jnp.log(dist.std) - 0.5 * _LOG_2PI, -1)


def tanh_log_det_jacobian(u: jax.Array) -> jax.Array:
    """sum_i log(d tanh(u_i) / d u_i) = sum_i log(1 - tanh(u_i)^2), in a form stable for large u."""
    return jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), -1)


def tanh_entropy(dist: Gaussian, key: jax.Array) -> jax.Array:
    """One-sample estimate of the entropy of tanh(u), u ~ dist: [...].

    H[tanh(u)] = H[u] + E[log |d tanh(u) / du|]; the second term has no closed form, so it is
    estimated at one fresh sample (the gradient flows through the reparameterised sample).
    """
    h_gauss = jnp.sum(0.5 + 0.5 * _LOG_2PI + jnp.log(dist.std), -1)
    u = dist.mean + dist.std * jax.random.normal(key, dist.mean.shape)
    return h_gauss + tanh_log_det_jacobian(u)


def kl(p: Gaussian, q: Gaussian) -> jax.Array:
    """KL(p || q) between diagonal Gaussians, summed over the action axis: [...].

    tanh is a bijection, so this is also the KL between the two tanh-squashed policies.
    """
    var_ratio = (p.std / q.std) ** 2
    d = (p.mean - q.mean) / q.std
    return 0.5 * jnp.sum(var_ratio + d * d - 1.0 - jnp.log(var_ratio), -1)


# --------------------------------------------------------------------------------------------
# The clipped-surrogate loss


class LossTerms(NamedTuple):
    policy_loss: jax.Array
    value_loss: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array  # E[(r - 1) - log r], a non-negative estimate of KL(old || new)
    clip_frac: jax.Array  # fraction of samples whose ratio was clipped


def surrogate_loss(
    dist: Gaussian,
    value: jax.Array,
    u: jax.Array,
    behaviour_logp: jax.Array,
    advantage: jax.Array,
    target: jax.Array,
    key: jax.Array,
    clip_eps: float,
    value_cost: float,
    entropy_cost: float,
    normalize_advantage: bool,
) -> tuple[jax.Array, LossTerms]:
    """PPO's loss on a minibatch of N samples.

    dist: the current policy at the samples ([N, A]); value [N] current V; u [N, A] the pre-tanh
    actions taken; behaviour_logp [N]; advantage, target [N] from `gae`. Returns (total, terms):
    total = -E[min(r A, clip(r, 1 - eps, 1 + eps) A)] + value_cost * 0.5 E[(V - target)^2]
            - entropy_cost * H.
    """
    logp = log_prob(dist, u)
    log_ratio = logp - behaviour_logp
    ratio = jnp.exp(log_ratio)
    if normalize_advantage:
        advantage = (advantage - jnp.mean(advantage)) / (jnp.std(advantage) + 1e-8)
    pg = jnp.minimum(ratio * advantage, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantage)
    policy_loss = -jnp.mean(pg)
    value_loss = 0.5 * jnp.mean((value - target) ** 2)
    entropy = jnp.mean(tanh_entropy(dist, key))
    total = policy_loss + value_cost * value_loss - entropy_cost * entropy
    terms = LossTerms(
        policy_loss=policy_loss,
        value_loss=value_loss,
        entropy=entropy,
        approx_kl=jax.lax.stop_gradient(jnp.mean((ratio - 1.0) - log_ratio)),
        clip_frac=jax.lax.stop_gradient(
            jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32))
        ),
    )
    return total, terms


# --------------------------------------------------------------------------------------------
# Reward normalisation by the running std of the discounted return (Engstrom et al. 2020)


class ReturnStats(NamedTuple):
    """Per-env running discounted return [B] and the running moments of all returns seen."""

    ret: jax.Array
    moments: Normalizer  # over a 1-vector


def return_stats_init(num_envs: int) -> ReturnStats:
    return ReturnStats(jnp.zeros((num_envs,)), normalizer_init(1))


def normalize_rewards(
    stats: ReturnStats,
    reward: jax.Array,
    done: jax.Array,
    discount: float,
    clip: float = 10.0,
) -> tuple[ReturnStats, jax.Array]:
    """Divide rewards [T, B] by the running std of the discounted return, then clip to +-clip.

    The return accumulator restarts after every ended segment (done [T, B]). Only scaling, no
    shift: subtracting a mean would change which behaviour is optimal where episodes terminate.
    The statistics are updated with this rollout's returns before scaling it.
    """

    def body(ret, x):
        r, d = x
        ret = ret * discount + r
        return jnp.where(d, 0.0, ret), ret

    ret, rets = jax.lax.scan(body, stats.ret, (reward, done))
    moments = normalizer_update(stats.moments, rets[..., None])
    scaled = reward / jnp.sqrt(moments.var[0] + 1e-8)
    return ReturnStats(ret, moments), jnp.clip(scaled, -clip, clip)
