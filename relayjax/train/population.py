"""The compiled population: a run's jitted programs (init, chunk, env steps, evaluation) over
its N seeds, shared between the runs of a process that need the same ones."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from relayjax import checkpoint, nonfinite, physics, rollout, sharding
from relayjax.agents import get_agent
from relayjax.agents.base import env_sizes, start_envs
from relayjax.envs import Env, make_env
from relayjax.sources import SourceSpec, build_source
from relayjax.train.spec import RunSpec

_EVAL_TAG = 0x5EED  # folded into each seed's key for evaluation keys, apart from training keys


@dataclasses.dataclass(frozen=True)
class Population:
    """The jitted programs of one run: init, chunk, env_steps and evaluation, over N seeds."""

    agent: Any
    cfg: Any
    env: Env
    source: Any
    keys: jax.Array  # [N, 2] uint32: PRNGKey(seed + i)
    eval_keys: jax.Array  # [N, 2]
    sharding: Any  # of the state: the seed axis over devices, or the one device
    init: Callable[[jax.Array], Any]
    chunk: Callable[[Any], tuple[Any, dict[str, jax.Array]]]
    env_steps: Callable[[Any], jax.Array]
    evaluate: Callable[[Any, jax.Array], dict[str, jax.Array]]
    # state -> (policy architecture, params, normalizer): what `evaluate` plays
    eval_inputs: Callable[[Any], tuple[tuple, Any, Any]]
    # state -> {"policy" / "normalizer" / "critic": bool [N]}: whether each seed's are finite
    finite: Callable[[Any], dict[str, jax.Array]]


def build_population(spec: RunSpec) -> Population:
    """The programs of a run. Runs of the same env / algo / config / source / evaluation in one
    process share their jitted functions, so a second run (a notebook cell, a resume, a test)
    does not trace MJX again."""
    # the seed axis over all devices when they divide --seeds (else one device, with a note)
    shard = sharding.is_sharded(sharding.seed_sharding(spec.seeds))
    progs = _programs(
        spec.env,
        spec.algo,
        spec.config,
        spec.source,
        spec.eval_episodes,
        spec.eval_steps,
        shard,
        spec.physics,
    )
    seeds = [spec.seed + i for i in range(spec.seeds)]
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    eval_keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), _EVAL_TAG) for s in seeds])
    return dataclasses.replace(progs, keys=keys, eval_keys=eval_keys)


# keyed by the spec's fields the programs depend on (all hashable), not by the whole spec: runs
# that differ only in their seeds, steps or checkpointing share them
@functools.lru_cache(maxsize=8)
def _programs(
    env_name: str,
    algo: str,
    cfg: Any,
    source_spec: SourceSpec,
    eval_episodes: int,
    eval_steps: int,
    shard: bool,
    physics: str = "jax",
) -> Population:
    if shard and physics != "jax":
        raise NotImplementedError(
            f"--physics {physics} runs a population on one device (its contact buffers have no "
            "seed axis to shard); use --physics jax on several devices"
        )
    env = make_env(env_name, physics=physics)
    agent = get_agent(algo)
    source = build_source(env, source_spec)
    # An explicit sharding even on one device: the state is then always *committed* to it, from
    # init and from a checkpoint alike, and jit does not recompile the chunk after a resume.
    placement: Any = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    if shard:
        placement = sharding.leading_axis_sharding(sharding.mesh(sharding.SEED_AXIS))

    start = _start_program(env, *env_sizes(cfg), placement)
    init_rest = jax.jit(
        jax.vmap(lambda k, e: agent.init(cfg, env, source, k, env_state=e)),
        out_shardings=placement,
    )

    def init(keys: jax.Array) -> Any:
        return init_rest(keys, start(keys))

    def eval_inputs(state: Any) -> tuple[tuple, Any, Any]:
        # the export of a stacked state is the stack of the seeds' exports (it only selects)
        parts = agent.export(cfg, env, state)
        return checkpoint.arch_of(parts.meta), parts.params, parts.normalizer

    def evaluate(state: Any, keys: jax.Array) -> dict[str, jax.Array]:
        arch, params, normalizer = eval_inputs(state)
        return eval_program(env, arch, eval_episodes, eval_steps)(params, normalizer, keys)

    none = jnp.zeros((0, 2), jnp.uint32)
    return Population(
        agent=agent,
        cfg=cfg,
        env=env,
        source=source,
        keys=none,
        eval_keys=none,
        sharding=placement,
        init=init,
        # donating the state lets XLA update replay buffers and env states in place
        # out_shardings: the state leaves as it came in. Left to XLA, zero-size leaves (MJX has
        # some) come out replicated, and the next call, seeing new input shardings, recompiles.
        chunk=jax.jit(
            jax.vmap(partial(agent.train_chunk, cfg, env, source)),
            donate_argnums=0,
            out_shardings=(placement, None),
        ),
        env_steps=jax.jit(jax.vmap(partial(agent.env_steps, cfg))),
        evaluate=evaluate,
        eval_inputs=eval_inputs,
        finite=jax.jit(lambda state: nonfinite.finite_flags(agent.export(cfg, env, state))),
    )


# Programs that do not depend on the algorithm or the reset source, shared by every run of the
# process that needs them (and, with the same shapes, found in the compile cache by later
# processes): SAC, STA and the naive method of a study compile their MJX resets and their
# evaluation once, not three times.


@functools.lru_cache(maxsize=16)
def _start_program(env: Env, num_envs: int, d0_size: int | None, placement: Any) -> Callable:
    """keys [N, 2] -> the N seeds' first envs and d0 banks (`agents.base.start_envs`)."""
    start = partial(start_envs, env, num_envs=num_envs, d0_size=d0_size)
    return jax.jit(jax.vmap(start), out_shardings=placement)


@functools.lru_cache(maxsize=16)
def eval_program(env: Env, arch: tuple, episodes: int, steps: int) -> Callable:
    """(policy params [N], normalizers [N], keys [N, 2]) -> each seed's ordinary evaluation
    (`rollout.evaluate` of its deterministic policy), for policies of architecture `arch`."""
    return _make_eval_program(env, arch, episodes, steps)


@functools.lru_cache(maxsize=8)
def host_eval_program(
    device: jax.Device, env: Env, arch: tuple, episodes: int, steps: int
) -> Callable:
    """`eval_program` for `relayjax.host_eval` on `device`: around an env made there, so that
    no array the program closes over (the MJX model) lives on the accelerator. On a machine
    whose default device it is, the device's own program (nothing to compile twice)."""
    if device == jax.devices()[0]:
        return eval_program(env, arch, episodes, steps)
    with jax.default_device(device):
        host_env = make_env(
            env.name,
            env.episode_length,
            physics=env.physics,
            worlds=env.worlds or None,
            **dict(env.options),
        )
    return _make_eval_program(host_env, arch, episodes, steps)


def _make_eval_program(env: Env, arch: tuple, episodes: int, steps: int) -> Callable:
    act = checkpoint.act_of_arch(arch)

    def evaluate(params: Any, normalizer: Any, keys: jax.Array) -> dict[str, jax.Array]:
        # the seeds' episodes as one batch (not a vmap over seeds): stepping stops at the last end
        act_all = partial(jax.vmap(act), params, normalizer)  # obs [N, E, O] -> [N, E, A]
        return rollout.evaluate_batched(env, act_all, keys, episodes, steps)

    return jax.jit(evaluate)


def unstack(tree: Any, i: int) -> Any:
    """Seed i of a population pytree (its envs' states on either physics)."""
    return physics.take(tree, i)
