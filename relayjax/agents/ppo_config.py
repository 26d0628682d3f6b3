"""PPO's hyperparameters: `PPOConfig`, its checks (`validate`) and the per-env presets
(`preset_overrides`, `default_config`: GPU scale, cpu, tiny and the paper's). SA-PPO and
ATLA-PPO extend it; `relayjax.agents.ppo` re-exports these names."""

from __future__ import annotations

import dataclasses
from typing import Any

from relayjax import networks
from relayjax.agents.base import check_preset
from relayjax.envs import ENV_NAMES


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Hyperparameters of one PPO learner. Frozen and hashable: jitted code closes over it."""

    # rollout and batch shape (brax's meaning: batch_size unrolls of unroll_length per minibatch)
    num_envs: int = 2048
    unroll_length: int = 10
    batch_size: int = 1024
    num_minibatches: int = 32
    num_updates_per_batch: int = 8  # epochs over each batch
    chunk_iters: int = 4  # iterations per train_chunk call
    total_steps: int = 50_000_000  # the run's budget; the LR annealing schedule uses it
    d0_size: int = 0  # rows of the d0 bank (0: resets' default, max(num_envs, 256))
    # returns
    discount: float = 0.97
    gae_lambda: float = 0.95
    reward_scaling: float = 1.0
    normalize_rewards: bool = False  # divide by the running std of the discounted return
    reward_clip: float = 10.0  # clip of normalised rewards (only with normalize_rewards)
    # loss and optimiser
    clip_eps: float = 0.3
    value_cost: float = 0.5
    entropy_cost: float = 1e-3
    normalize_advantage: bool = True
    learning_rate: float = 3e-4
    value_lr: float | None = None  # None: learning_rate
    anneal_lr: bool = False  # linear decay to 0 over total_steps
    adam_eps: float = 1e-8
    max_grad_norm: float | None = 1.0
    # networks
    hidden: tuple[int, ...] = (32, 32, 32, 32)
    activation: str = "swish"
    critic_hidden: tuple[int, ...] = (256, 256, 256, 256, 256)
    critic_activation: str = "swish"
    min_std: float = 1e-3
    normalize: bool = True  # running observation normalisation

    @property
    def rollout_length(self) -> int:
        """T: steps per env per iteration."""
        return self.unroll_length * self.batch_size * self.num_minibatches // self.num_envs

    @property
    def steps_per_iter(self) -> int:
        return self.rollout_length * self.num_envs

    @property
    def minibatch_size(self) -> int:
        return self.unroll_length * self.batch_size

    @property
    def steps_per_chunk(self) -> int:
        return self.steps_per_iter * self.chunk_iters


def validate(cfg: PPOConfig) -> PPOConfig:
    """Raise a one-line error naming the bad value; return cfg unchanged otherwise."""
    positive = (
        "num_envs",
        "unroll_length",
        "batch_size",
        "num_minibatches",
        "num_updates_per_batch",
        "chunk_iters",
        "total_steps",
    )
    for name in positive:
        v = getattr(cfg, name)
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if (cfg.batch_size * cfg.num_minibatches) % cfg.num_envs:
        raise ValueError(
            f"batch_size * num_minibatches ({cfg.batch_size} * {cfg.num_minibatches}) must be a "
            f"multiple of num_envs ({cfg.num_envs})"
        )
    for name, lo, hi in (("discount", 0.0, 1.0), ("gae_lambda", 0.0, 1.0)):
        v = getattr(cfg, name)
        if not lo <= v <= hi:
            raise ValueError(f"{name} must be in [{lo}, {hi}], got {v}")
    if cfg.clip_eps <= 0:
        raise ValueError(f"clip_eps must be > 0, got {cfg.clip_eps}")
    if cfg.max_grad_norm is not None and cfg.max_grad_norm <= 0:
        raise ValueError(f"max_grad_norm must be > 0 or None, got {cfg.max_grad_norm}")
    networks.check_activation(cfg.activation)
    networks.check_activation(cfg.critic_activation)
    return cfg


# --------------------------------------------------------------------------------------------
# Per-env defaults and presets

# 'default': GPU scale. Humanoid, Ant and the pendulum follow brax's training notebook for MJX;
# brax gives no PPO settings for Hopper and Walker2d, so they take Humanoid's batch shape
# (_LONG: 10-step unrolls, 8 epochs; the pendulum's and Ant's, _SHORT: 5-step unrolls, 4 epochs).
_LONG = dict(
    num_envs=2048,
    unroll_length=10,
    batch_size=1024,
    num_minibatches=32,
    num_updates_per_batch=8,
    discount=0.97,
    chunk_iters=5,
)
_SHORT = {**_LONG, "unroll_length": 5, "num_updates_per_batch": 4}
_DEFAULT: dict[str, dict[str, Any]] = {
    "humanoid": _LONG | dict(reward_scaling=0.1, entropy_cost=1e-3, total_steps=50_000_000),
    "ant": _SHORT
    | dict(
        num_envs=4096,
        batch_size=2048,
        reward_scaling=10.0,
        entropy_cost=1e-2,
        total_steps=50_000_000,
    ),
    "hopper": _LONG | dict(reward_scaling=1.0, entropy_cost=1e-3, total_steps=20_000_000),
    "walker2d": _LONG | dict(reward_scaling=1.0, entropy_cost=1e-3, total_steps=30_000_000),
    "inverted_pendulum": _SHORT
    | dict(reward_scaling=10.0, entropy_cost=1e-2, total_steps=2_000_000),
}

# 'cpu': small enough for a 2-core machine (64 envs, 2560 steps an iteration, small critic).
_CPU = dict(
    num_envs=64,
    unroll_length=5,
    batch_size=64,
    num_minibatches=8,
    num_updates_per_batch=8,
    critic_hidden=(64, 64),
    chunk_iters=4,
)
_CPU_STEPS = {
    "humanoid": 2_000_000,
    "ant": 2_000_000,
    "hopper": 1_000_000,
    "walker2d": 1_000_000,
    "inverted_pendulum": 200_000,
}

# 'tiny': compiles and runs in seconds; for tests and smoke runs, learns nothing.
_TINY = dict(
    num_envs=8,
    unroll_length=4,
    batch_size=4,
    num_minibatches=2,
    num_updates_per_batch=2,
    hidden=(16, 16),
    critic_hidden=(16, 16),
    chunk_iters=2,
    total_steps=2_000,
)

# 'paper': the PPO of Engstrom et al. (2020) that the relay paper used (via Zhang et al.'s code):
# 2048 steps an iteration, 32 minibatches, 10 epochs, gamma 0.99, clip 0.2, no entropy bonus,
# rewards scaled by the return std and clipped at 10, (64, 64) tanh networks, annealed Adam
# (eps 1e-5), no gradient clipping, 1M steps. 16 envs x 128 steps replace one env x 2048 steps.
_PAPER = dict(
    num_envs=16,
    unroll_length=4,
    batch_size=16,
    num_minibatches=32,
    num_updates_per_batch=10,
    discount=0.99,
    gae_lambda=0.95,
    reward_scaling=1.0,
    normalize_rewards=True,
    clip_eps=0.2,
    entropy_cost=0.0,
    anneal_lr=True,
    adam_eps=1e-5,
    max_grad_norm=None,
    hidden=(64, 64),
    activation="tanh",
    critic_hidden=(64, 64),
    critic_activation="tanh",
    total_steps=1_000_000,
    chunk_iters=25,
)
# learning rates (policy, value) of Zhang et al.'s vanilla PPO configs
_PAPER_LR = {
    "humanoid": (1.5e-4, 1e-4),
    "hopper": (3e-4, 2.5e-4),
    "walker2d": (4e-4, 3e-4),
    "ant": (3e-4, 2.5e-4),
    "inverted_pendulum": (3e-4, 2.5e-4),
}


def preset_overrides(env_name: str, preset: str) -> dict[str, Any]:
    """The config fields that `preset` sets for `env_name` (on top of PPOConfig's defaults)."""
    check_preset(preset)
    if env_name not in ENV_NAMES:
        raise ValueError(f"unknown env {env_name!r}; choose one of {', '.join(ENV_NAMES)}")
    base = dict(_DEFAULT[env_name])
    if preset == "cpu":
        base.update(_CPU, total_steps=_CPU_STEPS[env_name])
    elif preset == "tiny":
        base.update(_TINY)
    elif preset == "paper":
        lr, vlr = _PAPER_LR[env_name]
        base.update(_PAPER, learning_rate=lr, value_lr=vlr)
    return base


def default_config(env_name: str, preset: str = "default") -> PPOConfig:
    return validate(PPOConfig(**preset_overrides(env_name, preset)))
