"""Observation attacks for evaluating PPO-family agents (PPO, SA-PPO, ATLA-PPO) under bounded
perturbations, as in Zhang et al. (2020, 2021): every attack moves the agent's *normalised*
observation x by at most eps in l_inf.

  none      x
  random    x + uniform noise in [-eps, eps]^O, fresh every step
  sgld      the SGLD maximiser of KL(pi(x) || pi(x')) (Zhang et al.'s "maximal action
            difference" attack, solved like SA-PPO's regulariser)
  learned   a trained ATLA adversary: x + eps * tanh(mean_adv(x)) (the "optimal attack" when the
            adversary was trained against this agent: `atla.attack_config`)

`evaluate_attacked` plays the deterministic policy tanh(mean(x')) from d0 under one attack;
`evaluate_attacks` under several at once, on the same starts, in one compiled program.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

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
    k_start, k_run = jax.random.split(key)
    core = jax.vmap(env.reset)(jax.random.split(k_start, num_episodes))
    ret, alive, length = _play(env, dist_fn, normalizer, attack, core, k_run, num_steps)
    return _summary(ret, alive, length)


def evaluate_attacks(
    env: Env,
    dist_fn: sappo.DistFn,
    normalizer: Normalizer | None,
    attacks: Mapping[str, Attack],
    key: jax.Array,
    num_episodes: int,
    num_steps: int | None = None,
) -> dict[str, dict[str, jax.Array]]:
    """`evaluate_attacked` for several attacks at once: {name: metrics}.

    Every attack plays the same num_episodes d0 starts (a paired comparison), and all of them
    run as one batch of len(attacks) * num_episodes envs, so the physics is compiled once
    instead of once per attack. Attack i draws its noise from fold_in(step key, i)."""
    names = list(attacks)
    a, n = len(names), num_episodes
    k_start, k_run = jax.random.split(key)
    one = jax.vmap(env.reset)(jax.random.split(k_start, n))
    core = jax.tree.map(lambda x: jnp.concatenate([x] * a), one)

    def blockwise(x: jax.Array, k: jax.Array) -> jax.Array:
        blocks = x.reshape((a, n) + x.shape[1:])
        out = [attacks[m](blocks[i], jax.random.fold_in(k, i)) for i, m in enumerate(names)]
        return jnp.concatenate(out)

    ret, alive, length = _play(env, dist_fn, normalizer, blockwise, core, k_run, num_steps)
    split = lambda x, i: x[i * n : (i + 1) * n]  # noqa: E731
    return {
        m: _summary(split(ret, i), split(alive, i), split(length, i)) for i, m in enumerate(names)
    }


def _play(
    env: Env,
    dist_fn: sappo.DistFn,
    normalizer: Normalizer | None,
    attack: Attack,
    core: Any,
    key: jax.Array,
    num_steps: int | None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Episodes from the batched start state `core` [N] under `attack`: per-episode return
    (up to the first termination), still-alive flag and length, each [N]."""
    num_steps = num_steps or env.episode_length

    def body(c, k):
        core, alive, ret, length = c
        x = networks.normalize(normalizer, core.obs)
        action = jnp.tanh(dist_fn(attack(x, k)).mean)
        core, term = jax.vmap(env.step)(core, action)
        ret = ret + jnp.where(alive, core.reward, 0.0)
        length = length + alive.astype(jnp.int32)
        return (core, alive & ~term, ret, length), None

    n = core.obs.shape[0]
    init = (core, jnp.ones((n,), bool), jnp.zeros((n,)), jnp.zeros((n,), jnp.int32))
    (_, alive, ret, length), _ = jax.lax.scan(body, init, jax.random.split(key, num_steps))
    return ret, alive, length


def _summary(ret: jax.Array, alive: jax.Array, length: jax.Array) -> dict[str, jax.Array]:
    return {
        "return": jnp.mean(ret),
        "failure_rate": jnp.mean((~alive).astype(jnp.float32)),
        "length": jnp.mean(length.astype(jnp.float32)),
    }
