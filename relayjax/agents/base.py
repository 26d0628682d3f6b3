"""What every agent module provides, so that one CLI, one checkpoint format and one population
mechanism serve SAC, TD3, PPO, SA-PPO and ATLA-PPO alike.

An agent module (relayjax/agents/<name>.py) exposes an object `AGENT` with:

  name: str                                  'sac', 'td3', 'ppo', ...
  config_cls: type                           a frozen dataclass of hyperparameters
  default_config(env_name, preset) -> cfg    preset in PRESETS; per-env defaults
  init(cfg, env, source, key, *, env_state=None) -> state
                                             ONE seed's training state (a pytree); its envs are
                                             `start_envs(env, key, *env_sizes(cfg))` unless
                                             `env_state` hands them over (see start_envs)
  train_chunk(cfg, env, source, state) -> (state, metrics)
                                             pure and jittable: `cfg.chunk_iters` iterations of
                                             collect + update for ONE seed; metrics is a dict of
                                             scalars (sums/counts from rollout.episode_stats plus
                                             losses); train.py vmaps it over the seed axis
  env_steps(cfg, state) -> jax.Array          env steps taken so far by this seed
  export(cfg, env, state) -> ExportParts      what goes into the exported .policy file
  value_fn(cfg, state) -> ValueFn            the agent's value of observations, for reset sources

The trainer owns the env's reset source (`relayjax.rollout.D0Source`, the STA pool, the naive pool):
it is created by the CLI and handed to init/train_chunk; the agent passes its own value function
to the collector and never inspects the source.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import jax

from relayjax import resets
from relayjax.envs import Env
from relayjax.networks import Normalizer
from relayjax.resets import EnvState
from relayjax.rollout import ResetSource, ValueFn

PRESETS = ("default", "cpu", "paper", "tiny")


class ExportParts(NamedTuple):
    params: Any  # policy network params (one seed)
    normalizer: Normalizer | None
    critic: Any | None
    meta: dict[str, Any]  # kind, hidden, activation, normalize, critic_kind, critic_hidden, ...


class Agent(Protocol):
    name: str
    config_cls: type

    def default_config(self, env_name: str, preset: str = "default") -> Any: ...

    def init(
        self,
        cfg: Any,
        env: Env,
        source: ResetSource,
        key: jax.Array,
        *,
        env_state: EnvState | None = None,
    ) -> Any: ...

    def train_chunk(
        self, cfg: Any, env: Env, source: ResetSource, state: Any
    ) -> tuple[Any, dict[str, jax.Array]]: ...

    def env_steps(self, cfg: Any, state: Any) -> jax.Array: ...

    def export(self, cfg: Any, env: Env, state: Any) -> ExportParts: ...

    def value_fn(self, cfg: Any, state: Any) -> ValueFn: ...


@dataclasses.dataclass(frozen=True)
class ModuleAgent:
    """An `Agent` whose methods are an agent module's own functions (the PPO family): the
    module keeps its pure functions and states its AGENT in one expression."""

    name: str
    config_cls: type
    default_config: Callable[..., Any] = dataclasses.field(repr=False)
    check: Callable[[Any], Any] = dataclasses.field(repr=False)
    init: Callable[..., Any] = dataclasses.field(repr=False)
    train_chunk: Callable[..., tuple[Any, dict[str, jax.Array]]] = dataclasses.field(repr=False)
    export: Callable[[Any, Env, Any], ExportParts] = dataclasses.field(repr=False)
    value_fn: Callable[[Any, Any], ValueFn] = dataclasses.field(repr=False)
    env_steps: Callable[[Any, Any], jax.Array] = dataclasses.field(
        default=lambda cfg, state: state.env_steps, repr=False
    )


# folded into a seed's init key for its envs: independent of how an agent splits the rest
_START_TAG = 0x53544152


def env_sizes(cfg: Any) -> tuple[int, int | None]:
    """(num_envs, d0 bank rows or None for resets.init's default) of an agent's config."""
    return int(cfg.num_envs), int(getattr(cfg, "d0_size", 0) or 0) or None


def start_envs(env: Env, key: jax.Array, num_envs: int, d0_size: int | None = None) -> EnvState:
    """A seed's first `num_envs` envs and its d0 bank (`resets.init`), from the seed's init key.

    Every agent's `init` starts from these, and none of them depends on the algorithm, so
    relayjax.train computes them in a program of its own that runs of every algorithm with the
    same env, num_envs and bank size share: its MJX resets, which take most of an init's compile
    time (about 94% of SAC's on Hopper on the CPU), compile once per process (and once per
    compile cache), not once per algorithm and reset source."""
    return resets.init(env, jax.random.fold_in(key, _START_TAG), num_envs, d0_size)


def init_envs(cfg: Any, env: Env, key: jax.Array, env_state: EnvState | None) -> EnvState:
    """What an agent's `init` starts from: the `env_state` it was handed, else `start_envs`."""
    return env_state if env_state is not None else start_envs(env, key, *env_sizes(cfg))


def check_preset(preset: str) -> str:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    return preset


def replace_config(cfg: Any, overrides: dict[str, Any]) -> Any:
    """cfg with the given fields replaced; unknown names raise with the allowed ones."""
    names = {f.name for f in dataclasses.fields(cfg)}
    bad = sorted(set(overrides) - names)
    if bad:
        raise ValueError(f"unknown config field(s) {bad}; allowed: {', '.join(sorted(names))}")
    return dataclasses.replace(cfg, **overrides)
