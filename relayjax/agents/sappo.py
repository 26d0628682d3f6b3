"""SA-PPO with the SGLD solver (Zhang et al. 2020, "Robust deep RL against adversarial perturbations
on state observations"): PPO plus the state-adversarial smoothness regulariser

    kappa * E_s [ max_{||delta||_inf <= eps} KL( pi(s) || pi(s + delta) ) ],

whose inner maximum is found by a few steps of stochastic gradient Langevin dynamics (signed
gradient ascent with decaying Gaussian noise, projected back onto the eps box after every step).

- s is the *normalised* observation (the policy's input), as in Zhang et al., whose environment
  wrapper normalised states before the policy saw them: eps is in units of running std.
- The clean side pi(s) is held fixed (stop-gradient), the perturbed state is a constant: the
  gradient of the regulariser flows through pi(s + delta) only, as in the authors' code.
- KL between the two pre-tanh Gaussians; tanh is a bijection, so this is also the KL between the
  two squashed action distributions. (The authors' policies have a state-independent std, where
  this KL is ||(mu(s) - mu(s'))/sigma||^2 / 2; ours have a state-dependent one.)
- eps ramps linearly from 0 over the first `sa_eps_ramp` of total_steps (the authors' linear
  scheduler over 3662 of 4882 iterations on Humanoid, 732 of 976 on Hopper / Walker2d).

Everything else is `relayjax.agents.ppo`: the same state, rollout, update and export; only the
loss gains the regulariser.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from relayjax.agents import ppo
from relayjax.agents import ppo_losses as L
from relayjax.agents.base import ExportParts, ModuleAgent
from relayjax.envs import Env
from relayjax.rollout import ResetSource

# Per-env defaults from Zhang et al.'s best SGLD configs (Ant from their convex-relaxation one).
SA_DEFAULTS: dict[str, dict[str, float]] = {
    "humanoid": {"sa_eps": 0.075, "sa_kappa": 0.01},
    "hopper": {"sa_eps": 0.075, "sa_kappa": 0.1},
    "walker2d": {"sa_eps": 0.05, "sa_kappa": 0.1},
    "ant": {"sa_eps": 0.15, "sa_kappa": 0.003},
    "inverted_pendulum": {"sa_eps": 0.1, "sa_kappa": 0.1},
}


@dataclasses.dataclass(frozen=True)
class SAPPOConfig(ppo.PPOConfig):
    sa_kappa: float = 0.1  # weight of the regulariser (the authors' robust_ppo_reg)
    sa_eps: float = 0.075  # final l_inf radius, in normalised-observation units
    sa_eps_ramp: float = 0.75  # eps grows linearly from 0 over this fraction of total_steps
    sgld_steps: int = 10
    sgld_beta: float = 1e-5  # inverse temperature of the SGLD noise (the authors' value)


def validate(cfg: SAPPOConfig) -> SAPPOConfig:
    ppo.validate(cfg)
    if cfg.sa_kappa < 0:
        raise ValueError(f"sa_kappa must be >= 0, got {cfg.sa_kappa}")
    if cfg.sa_eps < 0:
        raise ValueError(f"sa_eps must be >= 0, got {cfg.sa_eps}")
    if not 0.0 <= cfg.sa_eps_ramp <= 1.0:
        raise ValueError(f"sa_eps_ramp must be in [0, 1], got {cfg.sa_eps_ramp}")
    if cfg.sgld_steps < 1:
        raise ValueError(f"sgld_steps must be >= 1, got {cfg.sgld_steps}")
    if cfg.sgld_beta < 0:
        raise ValueError(f"sgld_beta must be >= 0, got {cfg.sgld_beta}")
    return cfg


def default_config(env_name: str, preset: str = "default") -> SAPPOConfig:
    base = ppo.preset_overrides(env_name, preset)
    sa = dict(SA_DEFAULTS[env_name])
    if preset == "paper":
        # the authors' budgets: 2M steps (976 x 2048) on Hopper / Walker2d, 10M on Humanoid / Ant
        big = env_name in ("humanoid", "ant")
        base["total_steps"] = 10_000_000 if big else 2_000_000
    return validate(SAPPOConfig(**base, **sa))


def eps_at(cfg: SAPPOConfig, env_steps: jax.Array) -> jax.Array:
    """The scheduled radius after `env_steps` steps: a linear ramp from 0 to sa_eps."""
    if cfg.sa_eps_ramp == 0:
        return jnp.asarray(cfg.sa_eps, jnp.float32)
    frac = env_steps.astype(jnp.float32) / (cfg.sa_eps_ramp * cfg.total_steps)
    return cfg.sa_eps * jnp.clip(frac, 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# The SGLD inner maximisation

DistFn = Callable[[jax.Array], L.Gaussian]


def sgld_iterates(
    dist_fn: DistFn,
    x: jax.Array,
    key: jax.Array,
    eps: jax.Array | float,
    steps: int,
    beta: float = 1e-5,
) -> jax.Array:
    """SGLD ascent on KL(pi(x) || pi(x')) over x' in the l_inf box of radius eps around x.

    x [N, O]; returns every iterate [steps + 1, N, O] (the first is the random start, the last is
    the attack). Step size eps / steps: each step moves every coordinate by +-step, the sign of
    the gradient plus Gaussian noise of std sqrt(2 step beta) / (i + 2) (the authors' "inverse
    beta" of 1e-5: gradients are small here), then clips back into the box, so every iterate
    stays within eps of x.
    """
    eps = jnp.asarray(eps, x.dtype)
    step = eps / steps
    noise_scale = jnp.sqrt(2.0 * step * beta)
    clean = jax.tree.map(jax.lax.stop_gradient, dist_fn(x))
    lo, hi = x - eps, x + eps

    def objective(xp):
        return jnp.sum(L.kl(clean, dist_fn(xp)))

    k0, k_steps = jax.random.split(key)
    start = x + jnp.sign(jax.random.normal(k0, x.shape)) * step

    def body(xp, inp):
        i, k = inp
        g = jax.grad(objective)(xp)
        noise = noise_scale / (i + 2.0) * jax.random.normal(k, x.shape)
        xp = jnp.clip(xp + jnp.sign(g + noise) * step, lo, hi)
        return xp, xp

    _, its = jax.lax.scan(body, start, (jnp.arange(steps), jax.random.split(k_steps, steps)))
    return jax.lax.stop_gradient(jnp.concatenate([start[None], its], 0))


def sgld_attack(
    dist_fn: DistFn, x: jax.Array, key: jax.Array, eps: jax.Array | float, steps: int, beta=1e-5
) -> jax.Array:
    """The SGLD solution x' [N, O] (the last iterate)."""
    return sgld_iterates(dist_fn, x, key, eps, steps, beta)[-1]


def sa_regularizer(
    dist_fn: DistFn,
    x: jax.Array,
    key: jax.Array,
    eps: jax.Array | float,
    steps: int,
    beta: float = 1e-5,
) -> jax.Array:
    """E_x[KL(stop_grad pi(x) || pi(x'))] at the SGLD solution x' (differentiable in pi's params).

    Zero for a policy that ignores its input; positive for one that does not (and eps > 0).
    """
    x_adv = sgld_attack(dist_fn, x, key, eps, steps, beta)
    clean = jax.tree.map(jax.lax.stop_gradient, dist_fn(x))
    return jnp.mean(L.kl(clean, dist_fn(x_adv)))


def make_extra_loss(cfg: SAPPOConfig, env: Env, eps: jax.Array) -> ppo.ExtraLoss:
    nets = ppo.make_nets(cfg, env.action_size)

    def extra(policy_params: Any, mb: ppo.Batch, key: jax.Array):
        def dist_fn(x):
            return ppo.policy_dist(cfg, nets, policy_params, x)

        reg = sa_regularizer(dist_fn, mb.x, key, eps, cfg.sgld_steps, cfg.sgld_beta)
        return cfg.sa_kappa * reg, {"sa_kl": reg, "sa_eps": eps}

    return extra


# --------------------------------------------------------------------------------------------
# The agent (PPO's state, rollout and export)


def train_chunk(
    cfg: SAPPOConfig, env: Env, source: ResetSource, state: ppo.PPOState
) -> tuple[ppo.PPOState, dict[str, jax.Array]]:
    def step(s: ppo.PPOState):
        extra = lambda st: make_extra_loss(cfg, env, eps_at(cfg, st.env_steps))  # noqa: E731
        return ppo.iteration(cfg, env, source, s, extra)

    return ppo.chunk(cfg, env, source, state, step)


def export(cfg: SAPPOConfig, env: Env, state: ppo.PPOState) -> ExportParts:
    return ppo.export_parts(cfg, env, state.learner, state.normalizer, "sappo")


AGENT = ModuleAgent(
    name="sappo",
    config_cls=SAPPOConfig,
    default_config=default_config,
    check=validate,
    init=lambda cfg, env, source, key, **kw: ppo.init(validate(cfg), env, source, key, **kw),
    train_chunk=train_chunk,
    export=export,
    value_fn=ppo.value_fn,
)
