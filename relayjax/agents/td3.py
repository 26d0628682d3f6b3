"""Twin Delayed DDPG (Fujimoto et al. 2018), as in OpenAI Spinning Up (the paper's code), jitted.

- Policy: deterministic, a = tanh(mu(s)); exploration adds N(0, act_noise^2), clipped to [-1, 1].
- Target policy smoothing: a' = clip(mu'(s') + clip(target_noise * N(0, 1), -noise_clip,
  noise_clip), -1, 1), with mu' the target policy.
- Clipped double Q: target = r * reward_scale + gamma * (1 - terminated) * min_i Q'_i(s', a').
  A truncation bootstraps (terminated is False), only a termination stops it.
- Delayed policy updates: one policy step (maximising Q_1(s, mu(s))) and one polyak step of both
  target networks after every `policy_delay` critic steps.

When updates_per_step is a multiple of policy_delay (the usual case), the updates run as groups
of `policy_delay` critic steps + one policy step, so no step computes a policy gradient it then
throws away (a `lax.cond` would, once vmapped over seeds). Otherwise a cond on the global update
counter keeps the same schedule across vectorised steps.

The fused update (config fields, off by default; `relayjax.agents.fused`) runs the same schedule
with `fused_critic_step` / `fused_actor_step` on the `FusedTD3` layout: the twin critic as one
ensemble (`ensemble_critic`), Adam over flat vectors and one polyak step over both targets as one
vector (`fused_optimizer`); `fused_actor_pass` has nothing to share in TD3 (a' comes from the
target actor). With the levers off, `critic_step` / `actor_step` run as written; the two agree to
rtol 1e-5 / atol 1e-6 (tests/test_fused.py).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from relayjax import networks
from relayjax.agents import fused, offpolicy
from relayjax.agents.offpolicy import OffPolicyAgent, OffPolicyConfig
from relayjax.replay import Batch

POLICY_KIND = "deterministic"


@dataclasses.dataclass(frozen=True)
class TD3Config(OffPolicyConfig):
    act_noise: float = 0.1  # std of the exploration noise
    target_noise: float = 0.2  # std of the target policy smoothing noise
    noise_clip: float = 0.5
    policy_delay: int = 2


class TD3Learner(NamedTuple):
    actor: Any
    critic: Any
    target_actor: Any
    target_critic: Any
    actor_opt: Any
    critic_opt: Any


# --------------------------------------------------------------------------------------------
# The math, as small pure functions (tests pin each on hand-made numbers)


def smoothed_action(
    target_out: jax.Array, noise: jax.Array, target_noise: float, noise_clip: float
) -> jax.Array:
    """Target policy smoothing: target_out [B, A] is mu' before tanh, noise [B, A] ~ N(0, 1)."""
    eps = jnp.clip(target_noise * noise, -noise_clip, noise_clip)
    return jnp.clip(jnp.tanh(target_out) + eps, -1.0, 1.0)


def td3_target(
    reward: jax.Array,
    terminated: jax.Array,
    next_q: jax.Array,
    gamma: float,
    reward_scale: float = 1.0,
) -> jax.Array:
    """Clipped double-Q target [B]; next_q [B, 2] from the target critic at (s', a')."""
    return reward_scale * reward + gamma * (1.0 - terminated.astype(jnp.float32)) * jnp.min(
        next_q, -1
    )


def _nets(cfg: TD3Config, action_size: int):
    return (
        offpolicy.actor_network(POLICY_KIND, cfg, action_size),
        offpolicy.critic_network(cfg),
        optax.adam(cfg.actor_lr),
        optax.adam(cfg.critic_lr),
    )


def critic_step(
    cfg: TD3Config, learner: TD3Learner, batch: Batch, noise: jax.Array
) -> tuple[TD3Learner, dict[str, jax.Array]]:
    """One critic update on a normalised batch [B, ...] with smoothing noise [B, A] ~ N(0, 1)."""
    actor, critic, _, critic_tx = _nets(cfg, noise.shape[-1])
    a_next = smoothed_action(
        actor.apply(learner.target_actor, batch.next_obs), noise, cfg.target_noise, cfg.noise_clip
    )
    q_next = critic.apply(learner.target_critic, batch.next_obs, a_next)
    target = jax.lax.stop_gradient(
        td3_target(batch.reward, batch.terminated, q_next, cfg.gamma, cfg.reward_scale)
    )

    def loss(p):
        q = critic.apply(p, batch.obs, batch.action)
        return jnp.sum(jnp.mean((q - target[:, None]) ** 2, 0)), q

    (loss_q, q), g = jax.value_and_grad(loss, has_aux=True)(learner.critic)
    upd, critic_opt = critic_tx.update(g, learner.critic_opt, learner.critic)
    new = learner._replace(critic=optax.apply_updates(learner.critic, upd), critic_opt=critic_opt)
    return new, {"critic_loss": loss_q, "q_mean": jnp.mean(q)}


def actor_step(
    cfg: TD3Config, learner: TD3Learner, batch: Batch, action_size: int
) -> tuple[TD3Learner, jax.Array]:
    """One policy update (maximise Q_1(s, mu(s))), then polyak steps of both targets."""
    actor, critic, actor_tx, _ = _nets(cfg, action_size)

    def loss(p):
        a = networks.deterministic_action(actor.apply(p, batch.obs), action_size)
        return -jnp.mean(critic.apply(learner.critic, batch.obs, a)[..., 0])

    loss_pi, g = jax.value_and_grad(loss)(learner.actor)
    upd, actor_opt = actor_tx.update(g, learner.actor_opt, learner.actor)
    actor_params = optax.apply_updates(learner.actor, upd)
    new = learner._replace(
        actor=actor_params,
        actor_opt=actor_opt,
        target_actor=offpolicy.polyak_update(learner.target_actor, actor_params, cfg.polyak),
        target_critic=offpolicy.polyak_update(learner.target_critic, learner.critic, cfg.polyak),
    )
    return new, loss_pi


def run_updates(
    cfg: TD3Config,
    learner: Any,
    batches: Batch,
    noise: jax.Array,
    grad_steps: jax.Array,
    grouped: bool,
    critic_fn: Callable[..., tuple[Any, dict[str, jax.Array]]] | None = None,
    actor_fn: Callable[..., tuple[Any, jax.Array]] | None = None,
) -> tuple[Any, dict[str, jax.Array]]:
    """U updates on batches [U, B, ...] with smoothing noise [U, B, A]; grad_steps = updates done
    before. `grouped` (needs U % policy_delay == 0 and grad_steps % policy_delay == 0) and the
    cond path follow the same schedule and give the same result. `critic_fn(learner, batch,
    noise)` and `actor_fn(learner, batch)` are the two steps (default: `critic_step` and
    `actor_step` on a TD3Learner; the fused update passes its own on its own carry)."""
    u = batches.reward.shape[0]
    a_size = noise.shape[-1]
    d = int(cfg.policy_delay)
    critic_fn = critic_fn or functools.partial(critic_step, cfg)
    actor_fn = actor_fn or (lambda lr, batch: actor_step(cfg, lr, batch, a_size))
    if grouped:
        if u % d:
            raise ValueError("grouped TD3 updates need updates_per_step % policy_delay == 0")
        regroup = lambda x: x.reshape((u // d, d) + x.shape[1:])  # noqa: E731
        xs = (jax.tree.map(regroup, batches), regroup(noise))

        def group(lr, g):
            bs, ns = g

            def crit(lr2, x):
                return critic_fn(lr2, x[0], x[1])

            lr, m = jax.lax.scan(crit, lr, (bs, ns))
            last = jax.tree.map(lambda x: x[-1], bs)
            lr, loss_pi = actor_fn(lr, last)
            return lr, (m, loss_pi)

        learner, (m, loss_pi) = jax.lax.scan(group, learner, xs, unroll=cfg.update_unroll)
        metrics = jax.tree.map(jnp.mean, m)
        metrics["actor_loss"] = jnp.mean(loss_pi)
        return learner, metrics

    def step(carry, x):
        lr, n = carry
        batch, nz = x
        lr, m = critic_fn(lr, batch, nz)
        due = (n + 1) % d == 0
        lr, loss_pi = jax.lax.cond(
            due,
            lambda v: actor_fn(v, batch),
            lambda v: (v, jnp.zeros((), jnp.float32)),
            lr,
        )
        return (lr, n + 1), (m, loss_pi, due)

    (learner, _), (m, loss_pi, due) = jax.lax.scan(
        step, (learner, grad_steps), (batches, noise), unroll=cfg.update_unroll
    )
    metrics = jax.tree.map(jnp.mean, m)
    metrics["actor_loss"] = offpolicy.masked_mean(loss_pi, due)
    return learner, metrics


# --------------------------------------------------------------------------------------------
# The fused update (relayjax.agents.fused): the same update in fewer, larger kernels


class FusedTD3(NamedTuple):
    """The fused update's scan carry: TD3Learner in the layout the levers of cfg ask for."""

    critic: fused.Group  # its heads stacked if ensemble_critic
    actor: fused.Group
    targets: Any  # (target_actor, target_critic), flat or trees (fused.targets_init)


def to_fused(cfg: TD3Config, lr: TD3Learner) -> tuple[FusedTD3, fused.Layout]:
    flat = cfg.fused_optimizer
    critic, target, critic_opt = fused.critic_in(
        cfg.ensemble_critic, lr.critic, lr.target_critic, lr.critic_opt
    )
    carry = FusedTD3(
        critic=fused.group_init(flat, [critic], [critic_opt]),
        actor=fused.group_init(flat, [lr.actor], [lr.actor_opt]),
        targets=fused.targets_init(flat, [lr.target_actor, target]),
    )
    return carry, fused.Layout((fused.shapes(critic),), (fused.shapes(lr.actor),))


def from_fused(cfg: TD3Config, c: FusedTD3, layout: fused.Layout, like: TD3Learner) -> TD3Learner:
    """The inverse of `to_fused`; `like` is the learner it was made from (its structure)."""
    ens, flat = cfg.ensemble_critic, cfg.fused_optimizer
    opt_like = fused.stack_adam(like.critic_opt) if ens else like.critic_opt
    (critic,), (critic_opt,) = fused.group_export(flat, c.critic, layout.critic, [opt_like])
    (actor,), (actor_opt,) = fused.group_export(flat, c.actor, layout.actor, [like.actor_opt])
    target_actor, target = fused.targets_trees(flat, c.targets, layout.actor + layout.critic)
    critic, target, critic_opt = fused.critic_out(ens, critic, target, critic_opt)
    return TD3Learner(
        actor=actor,
        critic=critic,
        target_actor=target_actor,
        target_critic=target,
        actor_opt=actor_opt,
        critic_opt=critic_opt,
    )


def _q_fn(cfg: TD3Config) -> Callable[[Any, jax.Array, jax.Array], jax.Array]:
    if cfg.ensemble_critic:
        return lambda p, o, a: fused.ensemble_q(p, o, a, cfg.q_activation)
    return offpolicy.critic_network(cfg).apply


def fused_critic_step(
    cfg: TD3Config, layout: fused.Layout, c: FusedTD3, batch: Batch, noise: jax.Array
) -> tuple[FusedTD3, dict[str, jax.Array]]:
    """`critic_step`'s math on the fused layout."""
    actor = offpolicy.actor_network(POLICY_KIND, cfg, noise.shape[-1])
    q_fn, flat = _q_fn(cfg), cfg.fused_optimizer
    target_actor, target_critic = fused.targets_trees(flat, c.targets, layout.actor + layout.critic)
    a_next = smoothed_action(
        actor.apply(target_actor, batch.next_obs), noise, cfg.target_noise, cfg.noise_clip
    )
    q_next = q_fn(target_critic, batch.next_obs, a_next)
    target = jax.lax.stop_gradient(
        td3_target(batch.reward, batch.terminated, q_next, cfg.gamma, cfg.reward_scale)
    )

    def loss(p):
        q = q_fn(p, batch.obs, batch.action)
        return jnp.sum(jnp.mean((q - target[:, None]) ** 2, 0)), q

    (critic_p,) = fused.group_params(flat, c.critic, layout.critic)
    (loss_q, q), g = jax.value_and_grad(loss, has_aux=True)(critic_p)
    critic_g = fused.group_adam(flat, c.critic, [g], layout.critic, [cfg.critic_lr])
    return c._replace(critic=critic_g), {"critic_loss": loss_q, "q_mean": jnp.mean(q)}


def fused_actor_step(
    cfg: TD3Config, layout: fused.Layout, action_size: int, c: FusedTD3, batch: Batch
) -> tuple[FusedTD3, jax.Array]:
    """`actor_step`'s math on the fused layout: the policy step, then one polyak step of both
    targets."""
    actor = offpolicy.actor_network(POLICY_KIND, cfg, action_size)
    q_fn, flat = _q_fn(cfg), cfg.fused_optimizer
    (critic_p,) = fused.group_params(flat, c.critic, layout.critic)
    (actor_p,) = fused.group_params(flat, c.actor, layout.actor)

    def loss(p):
        a = networks.deterministic_action(actor.apply(p, batch.obs), action_size)
        return -jnp.mean(q_fn(critic_p, batch.obs, a)[..., 0])

    loss_pi, g = jax.value_and_grad(loss)(actor_p)
    actor_g = fused.group_adam(flat, c.actor, [g], layout.actor, [cfg.actor_lr])
    targets = fused.polyak_targets(flat, c.targets, [actor_g, c.critic], cfg.polyak)
    return FusedTD3(c.critic, actor_g, targets), loss_pi


# --------------------------------------------------------------------------------------------
# The Learner plugged into the shared loop


@dataclasses.dataclass(frozen=True)
class TD3LearnerFns:
    policy_kind: str = POLICY_KIND

    def check(self, cfg: TD3Config) -> None:
        if cfg.policy_delay < 1:
            raise ValueError(f"policy_delay must be >= 1, got {cfg.policy_delay}")
        for name in ("act_noise", "target_noise", "noise_clip"):
            if getattr(cfg, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(cfg, name)}")

    def init_learner(
        self, cfg: TD3Config, obs_size: int, action_size: int, key: jax.Array
    ) -> TD3Learner:
        actor, critic, actor_tx, critic_tx = _nets(cfg, action_size)
        k_pi, k_q = jax.random.split(key)
        obs = jnp.zeros((1, obs_size))
        pi = actor.init(k_pi, obs)
        q = critic.init(k_q, obs, jnp.zeros((1, action_size)))
        return TD3Learner(
            actor=pi,
            critic=q,
            target_actor=pi,
            target_critic=q,
            actor_opt=actor_tx.init(pi),
            critic_opt=critic_tx.init(q),
        )

    def explore(
        self, cfg: TD3Config, learner: TD3Learner, obs: jax.Array, key: jax.Array, action_size: int
    ) -> jax.Array:
        out = offpolicy.actor_network(POLICY_KIND, cfg, action_size).apply(learner.actor, obs)
        a = networks.deterministic_action(out, action_size)
        return jnp.clip(a + cfg.act_noise * jax.random.normal(key, a.shape), -1.0, 1.0)

    def update(
        self,
        cfg: TD3Config,
        learner: TD3Learner,
        batches: Batch,
        key: jax.Array,
        grad_steps: jax.Array,
    ) -> tuple[TD3Learner, dict[str, jax.Array]]:
        noise = jax.random.normal(key, batches.action.shape)
        # updates_per_step % delay == 0 keeps grad_steps a multiple of delay at every call
        grouped = cfg.updates_per_step % cfg.policy_delay == 0
        with fused.precision_scope(cfg.matmul_precision):
            if not offpolicy.fused_update(cfg):
                return run_updates(cfg, learner, batches, noise, grad_steps, grouped)
            carry, layout = to_fused(cfg, learner)
            a_size = batches.action.shape[-1]
            carry, metrics = run_updates(
                cfg,
                carry,
                batches,
                noise,
                grad_steps,
                grouped,
                critic_fn=functools.partial(fused_critic_step, cfg, layout),
                actor_fn=functools.partial(fused_actor_step, cfg, layout, a_size),
            )
            return from_fused(cfg, carry, layout, learner), metrics


def _presets(env_name: str, preset: str) -> dict[str, Any]:
    return offpolicy.common_presets(env_name, preset)


AGENT = OffPolicyAgent(
    name="td3", config_cls=TD3Config, learner=TD3LearnerFns(), preset_overrides=_presets
)
