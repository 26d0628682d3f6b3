"""Observation attacks for evaluating PPO-family agents (PPO, SA-PPO, ATLA-PPO) under bounded
perturbations, as in Zhang et al. (2020, 2021): every attack moves the agent's *normalised*
observation x by at most eps in l_inf.

  none      x
  random    x + uniform noise in [-eps, eps]^O, fresh every step
  sgld      the SGLD maximiser of KL(pi(x) || pi(x')) (Zhang et al.'s "maximal action
            difference" attack, solved like SA-PPO's regulariser)
  learned   a trained ATLA adversary: x + eps * tanh(mean_adv(x)) (the "optimal attack" when the
            adversary was trained against this agent: `atla.attack_config`)

`evaluate_attacked` plays the deterministic policy tanh(mean(x')) from d0 under one attack.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from relayjax import networks
from relayjax.agents import ppo, sappo
from relayjax.envs import Env
from relayjax.networks import Normalizer

ATTACKS = ("none", "random", "sgld", "learned")
# attack(x [N, O], key) -> x' [N, O]
Attack = Callable[[jax.Array, jax.Array], jax.Array]


def make_attack(
    kind: str,
    eps: float,
    dist_fn: sappo.DistFn | None = None,
    adversary: Callable[[jax.Array], jax.Array] | None = None,
    sgld_steps: int = 10,
) -> Attack:
    """The attack `kind` (one of ATTACKS) of radius eps. sgld needs the agent's dist_fn (x ->
    Gaussian), learned the adversary's x -> x' (e.g. `atla.adversary_fn`)."""
    if kind == "none":
        return lambda x, k: x
    if kind == "random":
        return lambda x, k: x + jax.random.uniform(k, x.shape, minval=-eps, maxval=eps)
    if kind == "sgld":
        if dist_fn is None:
            raise ValueError("the sgld attack needs the agent's dist_fn")
        return lambda x, k: sappo.sgld_attack(dist_fn, x, k, eps, sgld_steps)
    if kind == "learned":
        if adversary is None:
            raise ValueError("the learned attack needs an adversary (x -> x')")
        return lambda x, k: adversary(x)
    raise ValueError(f"unknown attack {kind!r}; choose one of {', '.join(ATTACKS)}")


def agent_dist_fn(cfg: ppo.PPOConfig, env: Env, policy_params) -> sappo.DistFn:
    nets = ppo.make_nets(cfg, env.action_size)
    return lambda x: ppo.policy_dist(cfg, nets, policy_params, x)


def evaluate_attacked(
    env: Env,
    dist_fn: sappo.DistFn,
    normalizer: Normalizer | None,
    attack: Attack,
    key: jax.Array,
    num_episodes: int,
    num_steps: int | None = None,
) -> dict[str, jax.Array]:
    """Mean return, failure rate and length of the deterministic policy tanh(mean(attack(x)))
    over num_episodes episodes from d0 (return counted up to the first termination)."""
    num_steps = num_steps or env.episode_length
    k_start, k_run = jax.random.split(key)
    core = jax.vmap(env.reset)(jax.random.split(k_start, num_episodes))

    def body(c, k):
        core, alive, ret, length = c
        x = networks.normalize(normalizer, core.obs)
        action = jnp.tanh(dist_fn(attack(x, k)).mean)
        core, term = jax.vmap(env.step)(core, action)
        ret = ret + jnp.where(alive, core.reward, 0.0)
        length = length + alive.astype(jnp.int32)
        return (core, alive & ~term, ret, length), None

    n = num_episodes
    init = (core, jnp.ones((n,), bool), jnp.zeros((n,)), jnp.zeros((n,), jnp.int32))
    (_, alive, ret, length), _ = jax.lax.scan(body, init, jax.random.split(k_run, num_steps))
    return {
        "return": jnp.mean(ret),
        "failure_rate": jnp.mean((~alive).astype(jnp.float32)),
        "length": jnp.mean(length.astype(jnp.float32)),
    }
