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

The fused update (config fields, off by default; `relayjax.agents.fused` says what each lever
does) is the same math in fewer kernels: `fused_update_step` on the `FusedSAC` layout, with
`ensemble_critic` (both Q heads as one ensemble), `fused_optimizer` (Adam and polyak over flat
vectors: one step for the critic, one for actor + log-temperature) and `fused_actor_pass` (one
actor forward over [next_obs; obs]: the critic target's a' ~ pi(s') and the policy loss use the
same actor params; the policy gradient flows back through the obs half only). With all three
off, `update_step` runs as written. The two agree to rtol 1e-5 / atol 1e-6 after several
updates (tests/test_fused.py).

The loop around it (collection, replay, normalisation, schedule) is `relayjax.agents.offpolicy`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from relayjax.agents import fused, offpolicy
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
# The fused update (relayjax.agents.fused): the same update in fewer, larger kernels

METRICS = ("critic_loss", "actor_loss", "q_mean", "entropy", "alpha")


class FusedSAC(NamedTuple):
    """The fused update's scan carry: SACLearner in the layout the levers of cfg ask for."""

    critic: fused.Group  # the critic (its heads stacked if ensemble_critic)
    actor: fused.Group  # the actor and, if learn_alpha, log_alpha
    target_critic: Any  # flat or a 1-tuple of trees (fused.targets_init)
    log_alpha: jax.Array  # used when the temperature is fixed (else the actor group's)


def to_fused(cfg: SACConfig, lr: SACLearner) -> tuple[FusedSAC, fused.Layout]:
    flat = cfg.fused_optimizer
    critic, target, critic_opt = fused.critic_in(
        cfg.ensemble_critic, lr.critic, lr.target_critic, lr.critic_opt
    )
    actor = (lr.actor, lr.log_alpha) if cfg.learn_alpha else (lr.actor,)
    actor_opt = (lr.actor_opt, lr.alpha_opt) if cfg.learn_alpha else (lr.actor_opt,)
    carry = FusedSAC(
        critic=fused.group_init(flat, [critic], [critic_opt]),
        actor=fused.group_init(flat, actor, actor_opt),
        target_critic=fused.targets_init(flat, [target]),
        log_alpha=lr.log_alpha,
    )
    return carry, fused.Layout((fused.shapes(critic),), tuple(fused.shapes(x) for x in actor))


def from_fused(cfg: SACConfig, c: FusedSAC, layout: fused.Layout, like: SACLearner) -> SACLearner:
    """The inverse of `to_fused`; `like` is the learner it was made from (its structure)."""
    ens, flat = cfg.ensemble_critic, cfg.fused_optimizer
    opt_like = fused.stack_adam(like.critic_opt) if ens else like.critic_opt
    (critic,), (critic_opt,) = fused.group_export(flat, c.critic, layout.critic, [opt_like])
    actor_like = (like.actor_opt, like.alpha_opt) if cfg.learn_alpha else (like.actor_opt,)
    actor, actor_opt = fused.group_export(flat, c.actor, layout.actor, actor_like)
    (target,) = fused.targets_trees(flat, c.target_critic, layout.critic)
    critic, target, critic_opt = fused.critic_out(ens, critic, target, critic_opt)
    return SACLearner(
        actor=actor[0],
        critic=critic,
        target_critic=target,
        actor_opt=actor_opt[0],
        critic_opt=critic_opt,
        log_alpha=actor[1] if cfg.learn_alpha else c.log_alpha,
        alpha_opt=actor_opt[1] if cfg.learn_alpha else like.alpha_opt,
    )


def fused_update_step(
    cfg: SACConfig,
    layout: fused.Layout,
    c: FusedSAC,
    batch: Batch,
    eps_next: jax.Array,
    eps_pi: jax.Array,
) -> tuple[FusedSAC, jax.Array]:
    """`update_step`'s math on the fused layout; returns (carry, METRICS as a vector [5])."""
    a_size = eps_pi.shape[-1]
    actor, critic, *_ = _nets(cfg, a_size)
    flat = cfg.fused_optimizer
    if cfg.ensemble_critic:
        q_fn = lambda p, o, a: fused.ensemble_q(p, o, a, cfg.q_activation)  # noqa: E731
    else:
        q_fn = critic.apply
    (critic_p,) = fused.group_params(flat, c.critic, layout.critic)
    actor_p, *la = fused.group_params(flat, c.actor, layout.actor)
    log_alpha = la[0] if cfg.learn_alpha else c.log_alpha
    (target_p,) = fused.targets_trees(flat, c.target_critic, layout.critic)
    alpha = jnp.exp(log_alpha)
    b = batch.obs.shape[0]
    if cfg.fused_actor_pass:
        # the actor's params are the same for a' ~ pi(s') and the policy loss at s: one forward
        both = jnp.concatenate([batch.next_obs, batch.obs])
        out, actor_vjp = jax.vjp(lambda p: actor.apply(p, both), actor_p)
        out_next, out_obs = out[:b], out[b:]
    else:
        out_next = actor.apply(actor_p, batch.next_obs)

    a_next, logp_next = tanh_gaussian(out_next, a_size, eps_next)
    q_next = q_fn(target_p, batch.next_obs, a_next)
    target = jax.lax.stop_gradient(
        soft_target(
            batch.reward, batch.terminated, q_next, logp_next, alpha, cfg.gamma, cfg.reward_scale
        )
    )

    def critic_loss(p):
        q = q_fn(p, batch.obs, batch.action)
        return jnp.sum(jnp.mean((q - target[:, None]) ** 2, 0)), q

    (loss_q, q), g = jax.value_and_grad(critic_loss, has_aux=True)(critic_p)
    critic_g = fused.group_adam(flat, c.critic, [g], layout.critic, [cfg.critic_lr])
    (critic_new,) = fused.group_params(flat, critic_g, layout.critic)

    def policy_loss(o):  # o: the actor's output at s
        a, logp = tanh_gaussian(o, a_size, eps_pi)
        return jnp.mean(alpha * logp - jnp.min(q_fn(critic_new, batch.obs, a), -1)), logp

    if cfg.fused_actor_pass:
        (loss_pi, logp), g_out = jax.value_and_grad(policy_loss, has_aux=True)(out_obs)
        (g_actor,) = actor_vjp(jnp.concatenate([jnp.zeros_like(out_next), g_out]))
    else:
        pi_of_params = lambda p: policy_loss(actor.apply(p, batch.obs))  # noqa: E731
        (loss_pi, logp), g_actor = jax.value_and_grad(pi_of_params, has_aux=True)(actor_p)

    logp = jax.lax.stop_gradient(logp)
    target_entropy = cfg.target_entropy_per_dim * a_size
    grads, lrs = [g_actor], [cfg.actor_lr]
    if cfg.learn_alpha:
        alpha_loss = lambda la: jnp.mean(-jnp.exp(la) * (logp + target_entropy))  # noqa: E731
        grads, lrs = [g_actor, jax.grad(alpha_loss)(log_alpha)], [cfg.actor_lr, cfg.alpha_lr]
    actor_g = fused.group_adam(flat, c.actor, grads, layout.actor, lrs)
    target_new = fused.polyak_targets(flat, c.target_critic, [critic_g], cfg.polyak)
    new = FusedSAC(critic_g, actor_g, target_new, c.log_alpha)
    metrics = jnp.stack([loss_q, loss_pi, jnp.mean(q), -jnp.mean(logp), alpha])
    return new, metrics


def fused_updates(
    cfg: SACConfig, learner: SACLearner, batches: Batch, eps: jax.Array
) -> tuple[SACLearner, dict[str, jax.Array]]:
    """U fused updates on batches [U, B, ...] with noise eps [U, 2, B, A]: the learner into the
    fused layout once, U steps, and back; metrics are means over the U updates."""
    carry, layout = to_fused(cfg, learner)

    def body(state, xs):
        c, total = state
        batch, e = xs
        c, m = fused_update_step(cfg, layout, c, batch, e[0], e[1])
        return (c, total + m), None

    init = (carry, jnp.zeros((len(METRICS),), jnp.float32))
    (c, total), _ = jax.lax.scan(body, init, (batches, eps), unroll=cfg.update_unroll)
    mean = total / batches.reward.shape[0]
    return from_fused(cfg, c, layout, learner), {k: mean[i] for i, k in enumerate(METRICS)}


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
        with fused.precision_scope(cfg.matmul_precision):
            if offpolicy.fused_update(cfg):
                return fused_updates(cfg, learner, batches, eps)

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
