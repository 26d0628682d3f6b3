"""PPO on MJX: clipped surrogate, GAE, minibatch epochs, a tanh-squashed Gaussian policy, trained as
one fully jitted program over thousands of parallel envs (one seed here; train.py vmaps seeds).

One iteration
-------------
1. Collect T = unroll_length * batch_size * num_minibatches / num_envs steps of all num_envs envs
   with the shared collector (`rollout.collect_step`), sampling u ~ N(mean, std), a = tanh(u).
2. Fold the rollout's observations into the running normaliser (saved with the policy).
3. V of every observation and of every *true* next observation; rewards times reward_scaling (and,
   optionally, divided by the running std of the discounted return); GAE over the whole rollout:
   a termination stops the bootstrap, a truncation (time limit, end of a pool segment) bootstraps
   from V(true last obs) (`ppo_losses.gae`).
4. num_updates_per_batch epochs over the T * num_envs samples, shuffled into num_minibatches
   minibatches of unroll_length * batch_size samples each; Adam, global-norm gradient clipping.

The hyperparameters keep brax's meaning (batch_size counts unrolls of unroll_length), so brax's
settings carry over unchanged and give the same number of samples per gradient step. Two choices
differ from brax and are deliberate: GAE runs over the whole T-step rollout rather than being cut
at every unroll of unroll_length (the same data, less truncation bias in the advantages), and
truncations bootstrap from V(true last obs) rather than being masked out.

Reuse by SA-PPO and ATLA-PPO: `collect` takes any (obs, key) -> (action, extras) function,
`prepare_batch` any policy inputs (e.g. perturbed observations), and `update` an extra loss term.

The hyperparameters and presets are in `ppo_config` (re-exported here), the losses in
`ppo_losses`; this module holds the networks, the rollout, the update and the training loop.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from relayjax import networks, resets, rollout
from relayjax.agents import ppo_losses as L
from relayjax.agents.base import ExportParts, ModuleAgent, init_envs
from relayjax.agents.ppo_config import PPOConfig, default_config, validate
from relayjax.agents.ppo_config import preset_overrides as preset_overrides  # re-exported
from relayjax.envs import Env
from relayjax.networks import Normalizer
from relayjax.resets import Transition
from relayjax.rollout import ResetSource, RolloutState, ValueFn

POLICY_KIND = "tanh_gaussian"


# --------------------------------------------------------------------------------------------
# Networks and the learner (params + optimiser)


class Nets(NamedTuple):
    policy: nn.Module
    value: nn.Module
    action_size: int


def make_nets(cfg: PPOConfig, action_size: int) -> Nets:
    """The exported architectures: `networks.policy_network('tanh_gaussian')` and a V critic."""
    return Nets(
        policy=networks.policy_network(POLICY_KIND, action_size, cfg.hidden, cfg.activation),
        value=networks.critic_network("value", cfg.critic_hidden, cfg.critic_activation),
        action_size=action_size,
    )


class Learner(NamedTuple):
    params: dict[str, Any]  # {'policy': ..., 'value': ...}
    opt_state: Any


def _optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    # The learning rate is applied outside (`update`), so that it can follow the env-step
    # schedule and differ between the policy and the value net, with one Adam state.
    return optax.scale_by_adam(eps=cfg.adam_eps)


def clip_grads(grads: dict[str, Any], max_norm: float | None) -> dict[str, Any]:
    """Clip the policy's and the value net's gradients to global norm max_norm *separately*.

    One joint norm would let the value loss (large with unnormalised returns) shrink every
    policy step; clipping each network on its own keeps the two step sizes independent.
    """
    if max_norm is None:
        return grads
    out = {}
    for name, g in grads.items():
        norm = optax.global_norm(g)
        scale = jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-12))
        out[name] = jax.tree.map(lambda x, s=scale: x * s, g)
    return out


def init_learner(cfg: PPOConfig, nets: Nets, obs_size: int, key: jax.Array) -> Learner:
    k_pi, k_v = jax.random.split(key)
    dummy = jnp.zeros((1, obs_size))
    params = {"policy": nets.policy.init(k_pi, dummy), "value": nets.value.init(k_v, dummy)}
    return Learner(params, _optimizer(cfg).init(params))


def policy_dist(cfg: PPOConfig, nets: Nets, params: Any, x: jax.Array) -> L.Gaussian:
    """The policy's Gaussian over u at (already normalised) inputs x [..., obs_size]."""
    return L.gaussian_from_output(nets.policy.apply(params, x), nets.action_size, cfg.min_std)


def value(nets: Nets, params: Any, x: jax.Array) -> jax.Array:
    return nets.value.apply(params, x)[..., 0]


def lr_scale(cfg: PPOConfig, env_steps: jax.Array) -> jax.Array:
    """Multiplier of the learning rate: 1, or a linear decay to 0 over total_steps."""
    if not cfg.anneal_lr:
        return jnp.ones(())
    return jnp.clip(1.0 - env_steps.astype(jnp.float32) / cfg.total_steps, 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# Rollouts


def sample_action(
    cfg: PPOConfig, nets: Nets, params: Any, x: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(action = tanh(u) [B, A], u [B, A], log N(u) [B]) at normalised inputs x [B, O]."""
    dist = policy_dist(cfg, nets, params, x)
    u = dist.mean + dist.std * jax.random.normal(key, dist.mean.shape)
    return jnp.tanh(u), u, L.log_prob(dist, u)


def collect(
    env: Env,
    source: ResetSource,
    act: Callable[[jax.Array, jax.Array], tuple[jax.Array, Any]],
    value_fn: ValueFn,
    carry: RolloutState,
    key: jax.Array,
    num_steps: int,
) -> tuple[RolloutState, Transition, Any]:
    """The shared collector, with a policy that also returns extras (u, log-probs, ...).

    act(obs [B, O], key) -> (action [B, A], extras). Each step calls `rollout.collect_step` with
    the action already chosen, so the reset-source seam is exactly the one every trainer uses.
    Returns the carry, transitions [T, B, ...] and extras stacked on a leading T axis.
    """

    def body(c: RolloutState, k: jax.Array):
        k_act, k_step = jax.random.split(k)
        action, extras = act(c.env.obs, k_act)
        c, trans = rollout.collect_step(env, source, lambda _o, _k: action, value_fn, c, k_step)
        return c, (trans, extras)

    carry, (trans, extras) = jax.lax.scan(body, carry, jax.random.split(key, num_steps))
    return carry, trans, extras


class Batch(NamedTuple):
    """Training samples, leading axis N (or [T, B] before flattening)."""

    x: jax.Array  # the policy's input, as it saw it (normalised, possibly perturbed)
    u: jax.Array  # pre-tanh action taken
    logp: jax.Array  # behaviour log N(u)
    critic_x: jax.Array  # the critic's input (normalised observation)
    advantage: jax.Array
    target: jax.Array


def prepare_batch(
    cfg: PPOConfig,
    nets: Nets,
    value_params: Any,
    x: jax.Array,
    critic_x: jax.Array,
    critic_next_x: jax.Array,
    u: jax.Array,
    logp: jax.Array,
    reward: jax.Array,
    trans: Transition,
) -> Batch:
    """GAE over a [T, B] rollout (reward already scaled), flattened to N = T * B samples."""
    v = value(nets, value_params, critic_x)
    v_next = value(nets, value_params, critic_next_x)
    adv, target = L.gae(
        reward, v, v_next, trans.terminated, trans.truncated, cfg.discount, cfg.gae_lambda
    )
    batch = Batch(x, u, logp, critic_x, adv, target)
    return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), batch)


def scale_rewards(
    cfg: PPOConfig, stats: L.ReturnStats, trans: Transition, update_stats: bool = True
) -> tuple[L.ReturnStats, jax.Array]:
    """Rewards [T, B] times reward_scaling, then (with normalize_rewards) divided by the running
    return std. `update_stats=False` scales with the statistics as they are (ATLA's adversary
    phase must not move the agent's normalisation)."""
    r = trans.reward * cfg.reward_scaling
    if cfg.normalize_rewards:
        new, scaled = L.normalize_rewards(stats, r, trans.done, cfg.discount, cfg.reward_clip)
        if update_stats:
            return new, scaled
        return stats, jnp.clip(
            r / jnp.sqrt(stats.moments.var[0] + 1e-8), -cfg.reward_clip, cfg.reward_clip
        )
    return stats, r


# --------------------------------------------------------------------------------------------
# The update

# extra_loss(params, minibatch, key) -> (scalar added to the loss, dict of scalar metrics)
ExtraLoss = Callable[[Any, Batch, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]


def update(
    cfg: PPOConfig,
    nets: Nets,
    learner: Learner,
    batch: Batch,
    key: jax.Array,
    lr_mult: jax.Array,
    extra_loss: ExtraLoss | None = None,
) -> tuple[Learner, dict[str, jax.Array]]:
    """num_updates_per_batch epochs of num_minibatches Adam steps on a flat batch [N, ...].

    Returns the new learner and the loss terms averaged over all steps.
    """
    n = batch.advantage.shape[0]
    m = cfg.num_minibatches
    tx = _optimizer(cfg)
    vlr = cfg.learning_rate if cfg.value_lr is None else cfg.value_lr

    def loss_fn(params, mb: Batch, k):
        k_ent, k_extra = jax.random.split(k)
        dist = policy_dist(cfg, nets, params["policy"], mb.x)
        v = value(nets, params["value"], mb.critic_x)
        total, terms = L.surrogate_loss(
            dist,
            v,
            mb.u,
            mb.logp,
            mb.advantage,
            mb.target,
            k_ent,
            cfg.clip_eps,
            cfg.value_cost,
            cfg.entropy_cost,
            cfg.normalize_advantage,
        )
        metrics = terms._asdict()
        if extra_loss is not None:
            extra, extra_metrics = extra_loss(params["policy"], mb, k_extra)
            total = total + extra
            metrics.update(extra_metrics)
        return total, metrics

    def sgd_step(lrn: Learner, xs):
        mb, k = xs
        grads, metrics = jax.grad(loss_fn, has_aux=True)(lrn.params, mb, k)
        metrics["policy_grad_norm"] = optax.global_norm(grads["policy"])
        metrics["value_grad_norm"] = optax.global_norm(grads["value"])
        grads = clip_grads(grads, cfg.max_grad_norm)
        steps, opt_state = tx.update(grads, lrn.opt_state, lrn.params)
        rates = {"policy": cfg.learning_rate * lr_mult, "value": vlr * lr_mult}
        steps = {
            name: jax.tree.map(lambda s, r=rates[name]: -r * s, tree)
            for name, tree in steps.items()
        }
        return Learner(optax.apply_updates(lrn.params, steps), opt_state), metrics

    def epoch(lrn: Learner, k):
        k_perm, k_mb = jax.random.split(k)
        perm = jax.random.permutation(k_perm, n)
        mbs = jax.tree.map(lambda a: a[perm].reshape((m, n // m) + a.shape[1:]), batch)
        return jax.lax.scan(sgd_step, lrn, (mbs, jax.random.split(k_mb, m)))

    learner, metrics = jax.lax.scan(
        epoch, learner, jax.random.split(key, cfg.num_updates_per_batch)
    )
    return learner, jax.tree.map(jnp.mean, metrics)


# --------------------------------------------------------------------------------------------
# The agent: state, one iteration, train_chunk


class PPOState(NamedTuple):
    learner: Learner
    normalizer: Normalizer
    reward_stats: L.ReturnStats
    rollout: RolloutState
    key: jax.Array
    env_steps: jax.Array  # int32 []


def init(
    cfg: PPOConfig,
    env: Env,
    source: ResetSource,
    key: jax.Array,
    *,
    env_state: resets.EnvState | None = None,
) -> PPOState:
    """One seed's training state: fresh networks, Adam, normaliser and num_envs envs from d0
    (`env_state`, or `base.start_envs` of this key)."""
    validate(cfg)
    k_net, k_src, k_run = jax.random.split(key, 3)
    nets = make_nets(cfg, env.action_size)
    env_state = init_envs(cfg, env, key, env_state)
    return PPOState(
        learner=init_learner(cfg, nets, env.obs_size, k_net),
        normalizer=networks.normalizer_init(env.obs_size),
        reward_stats=L.return_stats_init(cfg.num_envs),
        rollout=RolloutState(env_state, source.init(k_src)),
        key=k_run,
        env_steps=jnp.zeros((), jnp.int32),
    )


def make_value_fn(nets: Nets, value_params: Any, norm: Normalizer) -> ValueFn:
    return lambda obs: value(nets, value_params, networks.normalize(norm, obs))


def value_fn(cfg: PPOConfig, state: PPOState) -> ValueFn:
    """V(obs [N, O]) -> [N], in the learner's (scaled-reward) units, for reset sources."""
    nets = make_nets(cfg, 1)  # the value net does not depend on the action size
    return make_value_fn(nets, state.learner.params["value"], state.normalizer)


def play(
    cfg: PPOConfig, env: Env, source: ResetSource, nets: Nets, state: PPOState, key: jax.Array
) -> tuple[RolloutState, Transition, tuple[jax.Array, jax.Array]]:
    """One rollout of cfg.rollout_length steps per env with the current stochastic policy.

    Returns the next rollout carry, the transitions [T, N, ...] and the policy's pre-squash
    samples and log-probabilities (u [T, N, A], logp [T, N]) for the PPO ratio."""
    params, norm = state.learner.params, state.normalizer

    def act(obs, k):
        a, u, logp = sample_action(cfg, nets, params["policy"], networks.normalize(norm, obs), k)
        return a, (u, logp)

    vfn = make_value_fn(nets, params["value"], norm)
    return collect(env, source, act, vfn, state.rollout, key, cfg.rollout_length)


def iteration(
    cfg: PPOConfig,
    env: Env,
    source: ResetSource,
    state: PPOState,
    extra_loss: Callable[[PPOState], ExtraLoss | None] | None = None,
) -> tuple[PPOState, StepMetrics]:
    """Collect one rollout and update on it. `extra_loss(state)` may add a loss term (SA-PPO)."""
    nets = make_nets(cfg, env.action_size)
    key, k_col, k_upd = jax.random.split(state.key, 3)
    params, norm = state.learner.params, state.normalizer
    carry, trans, (u, logp) = play(cfg, env, source, nets, state, k_col)
    if cfg.normalize:
        norm = networks.normalizer_update(norm, trans.obs)
    x = networks.normalize(norm, trans.obs)
    x_next = networks.normalize(norm, trans.next_obs)
    reward_stats, reward = scale_rewards(cfg, state.reward_stats, trans)
    batch = prepare_batch(cfg, nets, params["value"], x, x, x_next, u, logp, reward, trans)
    extra = extra_loss(state) if extra_loss is not None else None
    learner, metrics = update(
        cfg, nets, state.learner, batch, k_upd, lr_scale(cfg, state.env_steps), extra
    )
    new = PPOState(
        learner=learner,
        normalizer=norm,
        reward_stats=reward_stats,
        rollout=carry,
        key=key,
        env_steps=state.env_steps + cfg.steps_per_iter,
    )
    return new, StepMetrics(rollout.episode_stats(trans), metrics)


class StepMetrics(NamedTuple):
    """What one iteration reports: `sums` are added over a chunk (episode sums and counts from
    `rollout.episode_stats`), `means` are averaged (losses)."""

    sums: dict[str, jax.Array]
    means: dict[str, jax.Array]


def train_chunk(
    cfg: PPOConfig, env: Env, source: ResetSource, state: PPOState
) -> tuple[PPOState, dict[str, jax.Array]]:
    """cfg.chunk_iters PPO iterations for ONE seed (pure, jittable, vmappable over seeds)."""
    return chunk(cfg, env, source, state, lambda s: iteration(cfg, env, source, s))


def chunk(
    cfg: PPOConfig,
    env: Env,
    source: ResetSource,
    state: Any,
    step: Callable[[Any], tuple[Any, StepMetrics]],
) -> tuple[Any, dict[str, jax.Array]]:
    """Refresh the d0 bank once, then cfg.chunk_iters calls of `step` under one scan.

    `state` is any NamedTuple with fields `rollout` and `key` (PPO, SA-PPO and ATLA states).
    """
    key, k_d0 = jax.random.split(state.key)
    ro = state.rollout
    ro = ro._replace(env=resets.refresh_d0(env, ro.env, k_d0))
    state = state._replace(rollout=ro, key=key)
    state, metrics = jax.lax.scan(lambda s, _: step(s), state, None, length=cfg.chunk_iters)
    out = {k: jnp.sum(v, 0) for k, v in metrics.sums.items()}
    out.update({k: jnp.mean(v, 0) for k, v in metrics.means.items()})
    out.update(source.metrics(state.rollout.source))
    return state, out


def env_steps(cfg: PPOConfig, state: PPOState) -> jax.Array:
    return state.env_steps


def export_meta(cfg: PPOConfig, env: Env, algo: str) -> dict[str, Any]:
    """The architecture and identity that `checkpoint.act_fn` / `value_fn` rebuild from."""
    return {
        "env": env.name,
        "algo": algo,
        "kind": POLICY_KIND,
        "hidden": [int(h) for h in cfg.hidden],
        "activation": cfg.activation,
        "normalize": bool(cfg.normalize),
        "obs_size": env.obs_size,
        "action_size": env.action_size,
        "critic_kind": "value",
        "critic_hidden": [int(h) for h in cfg.critic_hidden],
        "critic_activation": cfg.critic_activation,
        "critic_normalized": True,
    }


def export_parts(
    cfg: PPOConfig, env: Env, learner: Learner, norm: Normalizer, algo: str
) -> ExportParts:
    """The policy net, the normaliser (if used) and V, with the architecture in meta."""
    return ExportParts(
        params=learner.params["policy"],
        normalizer=norm if cfg.normalize else None,
        critic=learner.params["value"],
        meta=export_meta(cfg, env, algo),
    )


def export(cfg: PPOConfig, env: Env, state: PPOState) -> ExportParts:
    return export_parts(cfg, env, state.learner, state.normalizer, "ppo")


AGENT = ModuleAgent(
    name="ppo",
    config_cls=PPOConfig,
    default_config=default_config,
    check=validate,
    init=init,
    train_chunk=train_chunk,
    export=export,
    value_fn=value_fn,
    env_steps=env_steps,
)
