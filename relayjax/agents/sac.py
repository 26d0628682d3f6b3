"""Soft Actor-Critic (Haarnoja et al. 2018), as in OpenAI Spinning Up (the paper's code), jitted.

- Policy: tanh-squashed Gaussian; the network's 2A outputs are the mean and log-std (clipped to
  [-20, 2] as in Spinning Up). The deterministic action is tanh(mean).
- Critic: twin Q with polyak-averaged targets; the soft target is
  r * reward_scale + gamma * (1 - terminated) * (min_i Q'_i(s', a') - alpha * log pi(a'|s')),
  a' ~ pi(s'). A truncation bootstraps (terminated is False), only a termination stops it.
- Order within one update, as Spinning Up: critic step, then the policy step against the freshly
  updated critic, then (if learned) the temperature, then the target networks.
- Temperature: fixed `alpha` (the paper: 0.2), or learned against the target entropy
  `target_entropy_per_dim * action_size` (SAC's usual -A; brax uses -A/2).

The loop around it (collection, replay, normalisation, schedule) is `relayjax.agents.offpolicy`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from relayjax.agents import offpolicy
from relayjax.agents.offpolicy import OffPolicyAgent, OffPolicyConfig
from relayjax.replay import Batch

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
POLICY_KIND = "tanh_gaussian"


@dataclasses.dataclass(frozen=True)
class SACConfig(OffPolicyConfig):
    learn_alpha: bool = True
    alpha: float = 1.0  # the fixed temperature, or the learned one's initial value
    alpha_lr: float = 3e-4
    target_entropy_per_dim: float = -1.0  # target entropy = this * action_size


class SACLearner(NamedTuple):
    actor: Any
    critic: Any
    target_critic: Any
    actor_opt: Any
    critic_opt: Any
    log_alpha: jax.Array  # [] float32
    alpha_opt: Any


# --------------------------------------------------------------------------------------------
# The math, as small pure functions (tests pin each on hand-made numbers)


def tanh_gaussian(out: jax.Array, action_size: int, eps: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample of the tanh-Gaussian given standard-normal noise eps [..., A].

    out [..., 2A] = (mean, log_std). Returns (action [..., A] in (-1, 1), log_prob [...]), with
    the change of variables log(1 - tanh(u)^2) written stably as 2 (log 2 - u - softplus(-2u)).
    """
    mean = out[..., :action_size]
    log_std = jnp.clip(out[..., action_size:], LOG_STD_MIN, LOG_STD_MAX)
    u = mean + jnp.exp(log_std) * eps
    logp_u = jnp.sum(-0.5 * eps**2 - log_std - 0.5 * math.log(2.0 * math.pi), -1)
    correction = jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), -1)
    return jnp.tanh(u), logp_u - correction


def soft_target(
    reward: jax.Array,
    terminated: jax.Array,
    next_q: jax.Array,
    next_logp: jax.Array,
    alpha: jax.Array,
    gamma: float,
    reward_scale: float = 1.0,
) -> jax.Array:
    """SAC's TD target [B]: next_q [B, 2] from the target critic at (s', a'), next_logp [B]."""
    next_v = jnp.min(next_q, -1) - alpha * next_logp
    return reward_scale * reward + gamma * (1.0 - terminated.astype(jnp.float32)) * next_v


def _nets(cfg: SACConfig, action_size: int):
    return (
        offpolicy.actor_network(POLICY_KIND, cfg, action_size),
        offpolicy.critic_network(cfg),
        optax.adam(cfg.actor_lr),
        optax.adam(cfg.critic_lr),
        optax.adam(cfg.alpha_lr),
    )


def update_step(
    cfg: SACConfig,
    learner: SACLearner,
    batch: Batch,
    eps_next: jax.Array,
    eps_pi: jax.Array,
) -> tuple[SACLearner, dict[str, jax.Array]]:
    """One SAC update on a normalised batch [B, ...] with given policy noise eps_* [B, A]."""
    a_size = eps_pi.shape[-1]
    actor, critic, actor_tx, critic_tx, alpha_tx = _nets(cfg, a_size)
    alpha = jnp.exp(learner.log_alpha)

    # critic
    a_next, logp_next = tanh_gaussian(actor.apply(learner.actor, batch.next_obs), a_size, eps_next)
    q_next = critic.apply(learner.target_critic, batch.next_obs, a_next)
    target = jax.lax.stop_gradient(
        soft_target(
            batch.reward,
            batch.terminated,
            q_next,
            logp_next,
            alpha,
            cfg.gamma,
            cfg.reward_scale,
        )
    )

    def critic_loss(p):
        q = critic.apply(p, batch.obs, batch.action)  # [B, 2]
        # Spinning Up: sum over the two heads of each head's mean squared error
        return jnp.sum(jnp.mean((q - target[:, None]) ** 2, 0)), q

    (loss_q, q), g = jax.value_and_grad(critic_loss, has_aux=True)(learner.critic)
    upd, critic_opt = critic_tx.update(g, learner.critic_opt, learner.critic)
    critic_params = optax.apply_updates(learner.critic, upd)

    # policy, against the updated critic
    def actor_loss(p):
        a, logp = tanh_gaussian(actor.apply(p, batch.obs), a_size, eps_pi)
        q_pi = jnp.min(critic.apply(critic_params, batch.obs, a), -1)
        return jnp.mean(alpha * logp - q_pi), logp

    (loss_pi, logp), g = jax.value_and_grad(actor_loss, has_aux=True)(learner.actor)
    upd, actor_opt = actor_tx.update(g, learner.actor_opt, learner.actor)
    actor_params = optax.apply_updates(learner.actor, upd)

    # temperature
    log_alpha, alpha_opt = learner.log_alpha, learner.alpha_opt
    target_entropy = cfg.target_entropy_per_dim * a_size
    logp = jax.lax.stop_gradient(logp)
    if cfg.learn_alpha:

        def alpha_loss(la):
            return jnp.mean(-jnp.exp(la) * (logp + target_entropy))

        g = jax.grad(alpha_loss)(log_alpha)
        upd, alpha_opt = alpha_tx.update(g, alpha_opt, log_alpha)
        log_alpha = optax.apply_updates(log_alpha, upd)

    new = SACLearner(
        actor=actor_params,
        critic=critic_params,
        target_critic=offpolicy.polyak_update(learner.target_critic, critic_params, cfg.polyak),
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        log_alpha=log_alpha,
        alpha_opt=alpha_opt,
    )
    metrics = {
        "critic_loss": loss_q,
        "actor_loss": loss_pi,
        "q_mean": jnp.mean(q),
        "entropy": -jnp.mean(logp),
        "alpha": alpha,
    }
    return new, metrics


# --------------------------------------------------------------------------------------------
# The Learner plugged into the shared loop


@dataclasses.dataclass(frozen=True)
class SACLearnerFns:
    policy_kind: str = POLICY_KIND

    def check(self, cfg: SACConfig) -> None:
        if cfg.alpha <= 0:
            raise ValueError(f"alpha must be > 0, got {cfg.alpha}")
        if cfg.learn_alpha and cfg.alpha_lr <= 0:
            raise ValueError(f"alpha_lr must be > 0, got {cfg.alpha_lr}")

    def init_learner(
        self, cfg: SACConfig, obs_size: int, action_size: int, key: jax.Array
    ) -> SACLearner:
        actor, critic, actor_tx, critic_tx, alpha_tx = _nets(cfg, action_size)
        k_pi, k_q = jax.random.split(key)
        obs = jnp.zeros((1, obs_size))
        pi = actor.init(k_pi, obs)
        q = critic.init(k_q, obs, jnp.zeros((1, action_size)))
        log_alpha = jnp.asarray(math.log(cfg.alpha), jnp.float32)
        return SACLearner(
            actor=pi,
            critic=q,
            target_critic=q,
            actor_opt=actor_tx.init(pi),
            critic_opt=critic_tx.init(q),
            log_alpha=log_alpha,
            alpha_opt=alpha_tx.init(log_alpha),
        )

    def explore(
        self, cfg: SACConfig, learner: SACLearner, obs: jax.Array, key: jax.Array, action_size: int
    ) -> jax.Array:
        out = offpolicy.actor_network(POLICY_KIND, cfg, action_size).apply(learner.actor, obs)
        eps = jax.random.normal(key, out.shape[:-1] + (action_size,))
        return tanh_gaussian(out, action_size, eps)[0]

    def update(
        self,
        cfg: SACConfig,
        learner: SACLearner,
        batches: Batch,
        key: jax.Array,
        grad_steps: jax.Array,
    ) -> tuple[SACLearner, dict[str, jax.Array]]:
        u, b = batches.reward.shape
        a_size = batches.action.shape[-1]
        eps = jax.random.normal(key, (u, 2, b, a_size))

        def body(lr, xs):
            batch, e = xs
            return update_step(cfg, lr, batch, e[0], e[1])

        learner, metrics = jax.lax.scan(body, learner, (batches, eps), unroll=cfg.update_unroll)
        return learner, jax.tree.map(jnp.mean, metrics)


def _presets(env_name: str, preset: str) -> dict[str, Any]:
    out = offpolicy.common_presets(env_name, preset)
    if preset == "paper":
        out.update(learn_alpha=False, alpha=0.2)  # the paper's fixed temperature
    return out


AGENT = OffPolicyAgent(
    name="sac", config_cls=SACConfig, learner=SACLearnerFns(), preset_overrides=_presets
)
