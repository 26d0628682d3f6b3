"""What SAC and TD3 share: the config, the training state, the jitted collect + update loop, the
value function handed to reset sources, presets and export.

One iteration of `train_chunk` = one vectorised step of `cfg.num_envs` envs through the shared
collector (`relayjax.rollout.collect_step`), the new transitions into the replay buffer, then
`cfg.updates_per_step` gradient updates on minibatches of `cfg.batch_size` rows sampled in one
gather. So the update-to-data ratio is updates_per_step / num_envs gradient steps per env step.

- Exploration: uniformly random actions while this seed has taken fewer than `random_steps` env
  steps (Spinning Up's start_steps); the algorithm's own exploration afterwards.
- Updates start once the buffer holds `learning_starts` rows (Spinning Up's update_after).
- Bootstrapping: the buffer stores the simulator's *termination* flag and the true next
  observation (before any reset), so a truncation (time limit, end of a pool segment) bootstraps
  from next_obs and only a termination stops the target.
- Observation normalisation (optional): a running mean/var updated with every collected
  observation; both networks see normalised observations; the buffer keeps raw ones.

- The update (SAC / TD3) can be fused (`ensemble_critic`, `fused_optimizer`,
  `fused_actor_pass`, `matmul_precision`; `relayjax.agents.fused`): the same math in fewer,
  larger kernels, the learner state in its usual layout between updates_per_step-update calls.

Everything here is a pure function of (cfg, env, source, state) for ONE seed; train.py vmaps it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Protocol

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from relayjax import networks, replay, resets
from relayjax.agents import fused
from relayjax.agents.base import (
    ExportParts,
    check_preset,
    init_envs,
    replace_config,
)
from relayjax.envs import Env
from relayjax.networks import Normalizer
from relayjax.replay import Batch, ReplayState
from relayjax.rollout import ResetSource, RolloutState, ValueFn, collect_step, episode_stats

CRITIC_KIND = "twin_q"


@dataclasses.dataclass(frozen=True)
class OffPolicyConfig:
    """Hyperparameters shared by SAC and TD3. Step counts are env steps of ONE seed."""

    # collection and schedule
    num_envs: int = 128  # parallel envs per seed
    updates_per_step: int = 64  # gradient updates per vectorised step of num_envs envs
    batch_size: int = 512
    chunk_iters: int = 100  # vectorised steps per jitted train_chunk call
    total_steps: int = 1_000_000  # default run length (train.py's --steps overrides it)
    buffer_size: int = 1 << 20  # replay capacity (rows)
    learning_starts: int = 8192  # rows in the buffer before updates start
    random_steps: int = 8192  # env steps of uniform random actions at the start
    # learning
    gamma: float = 0.99
    polyak: float = 0.995  # target <- polyak * target + (1 - polyak) * online
    actor_lr: float = 6e-4
    critic_lr: float = 6e-4
    reward_scale: float = 1.0
    # loop unrolling of the gradient updates within one vectorised step: on a GPU each loop
    # iteration costs a host round trip for its condition, so unrolling trades compile time for
    # fewer of them (see benchmarks/bench_sac.py --unroll)
    update_unroll: int = 1
    # the fused update (relayjax.agents.fused): the same math in fewer, larger kernels (equal to
    # float32 rounding, tests/test_fused.py); all three False, the default for now, is the plain
    # update line for line (a different rounding changes a chaotic run's later trajectory, and
    # the tiny-preset learning test sits at its threshold either way)
    ensemble_critic: bool = False  # both Q heads as one ensemble: one matmul per layer for both
    fused_optimizer: bool = False  # Adam and polyak over flat parameter vectors
    fused_actor_pass: bool = False  # SAC: one actor forward over [next_obs; obs] (TD3: no-op)
    matmul_precision: str = "default"  # of the update's matmuls: fused.PRECISIONS
    # networks
    hidden: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    critic_hidden: tuple[int, ...] | None = None  # None: same as hidden
    critic_activation: str | None = None  # None: same as activation
    normalize_obs: bool = True

    @property
    def q_hidden(self) -> tuple[int, ...]:
        return tuple(self.hidden if self.critic_hidden is None else self.critic_hidden)

    @property
    def q_activation(self) -> str:
        return self.activation if self.critic_activation is None else self.critic_activation


def check_config(cfg: OffPolicyConfig) -> OffPolicyConfig:
    """Raises ValueError naming the first bad field; returns cfg."""
    positive = ("num_envs", "updates_per_step", "batch_size", "chunk_iters", "buffer_size")
    positive += ("update_unroll",)
    for name in positive:
        if int(getattr(cfg, name)) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    for name in ("learning_starts", "random_steps", "total_steps"):
        if int(getattr(cfg, name)) < 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(cfg, name)}")
    if cfg.buffer_size < cfg.num_envs:
        raise ValueError(f"buffer_size {cfg.buffer_size} must be >= num_envs {cfg.num_envs}")
    if not 0.0 <= cfg.gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {cfg.gamma}")
    if not 0.0 <= cfg.polyak < 1.0:
        raise ValueError(f"polyak must be in [0, 1), got {cfg.polyak}")
    for name in ("actor_lr", "critic_lr"):
        if float(getattr(cfg, name)) <= 0:
            raise ValueError(f"{name} must be > 0, got {getattr(cfg, name)}")
    for h in (cfg.hidden, cfg.q_hidden):
        if not h or any(int(x) < 1 for x in h):
            raise ValueError(f"hidden sizes must be positive integers, got {h}")
    networks.check_activation(cfg.activation)
    networks.check_activation(cfg.q_activation)
    fused.check_precision(cfg.matmul_precision)
    return cfg


def fused_update(cfg: OffPolicyConfig) -> bool:
    """Whether any lever of the fused update is on (else the plain update runs)."""
    return bool(cfg.ensemble_critic or cfg.fused_optimizer or cfg.fused_actor_pass)


# --------------------------------------------------------------------------------------------
# Networks


def actor_network(kind: str, cfg: OffPolicyConfig, action_size: int) -> nn.Module:
    return networks.policy_network(kind, action_size, cfg.hidden, cfg.activation)


def critic_network(cfg: OffPolicyConfig) -> nn.Module:
    return networks.critic_network(CRITIC_KIND, cfg.q_hidden, cfg.q_activation)


def polyak_update(target: Any, online: Any, polyak: float) -> Any:
    return jax.tree.map(lambda t, o: polyak * t + (1.0 - polyak) * o, target, online)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of x over mask (NaN where the mask is empty, so 'no data' is not read as 0)."""
    n = jnp.sum(mask.astype(jnp.float32))
    s = jnp.sum(jnp.where(mask, x, 0.0))
    return jnp.where(n > 0, s / jnp.maximum(n, 1.0), jnp.nan)


# --------------------------------------------------------------------------------------------
# The algorithm-specific part


class Learner(Protocol):
    """What SAC / TD3 plug into the shared loop. `learner` is the algorithm's params pytree;
    every observation handed to these functions is already normalised."""

    policy_kind: str

    def init_learner(self, cfg: Any, obs_size: int, action_size: int, key: jax.Array) -> Any: ...

    def explore(
        self, cfg: Any, learner: Any, obs: jax.Array, key: jax.Array, action_size: int
    ) -> jax.Array: ...

    def update(
        self, cfg: Any, learner: Any, batches: Batch, key: jax.Array, grad_steps: jax.Array
    ) -> tuple[Any, dict[str, jax.Array]]:
        """`batches` leaves are [updates_per_step, batch_size, ...]; one update per leading row."""
        ...

    def check(self, cfg: Any) -> None: ...


@struct.dataclass
class OffPolicyState:
    """ONE seed's full training state (train.py stacks these on a leading seed axis)."""

    learner: Any  # algorithm params + optimiser states + temperature
    normalizer: Normalizer
    replay: ReplayState
    rollout: RolloutState  # env batch + reset-source state
    key: jax.Array
    env_steps: jax.Array  # int32 []
    grad_steps: jax.Array  # int32 []
    action_size: int = struct.field(pytree_node=False, default=0)


def transition_rows(trans: resets.Transition) -> Batch:
    """The rows the replay stores for a batch of transitions: `terminated`, not `done`."""
    return Batch(
        obs=trans.obs,
        action=trans.action,
        reward=trans.reward,
        next_obs=trans.next_obs,
        terminated=trans.terminated,
    )


def normalize_batch(norm: Normalizer | None, batch: Batch) -> Batch:
    return batch._replace(
        obs=networks.normalize(norm, batch.obs), next_obs=networks.normalize(norm, batch.next_obs)
    )


def q_of_policy(
    cfg: OffPolicyConfig, kind: str, action_size: int, actor: Any, critic: Any, obs: jax.Array
) -> jax.Array:
    """min_i Q_i(obs, pi_det(obs)) on normalised obs [N, obs_size] -> [N]."""
    out = actor_network(kind, cfg, action_size).apply(actor, obs)
    act = networks.deterministic_action(out, action_size)
    return jnp.min(critic_network(cfg).apply(critic, obs, act), -1)


# --------------------------------------------------------------------------------------------
# The agent


@dataclasses.dataclass(frozen=True)
class OffPolicyAgent:
    """An `relayjax.agents.base.Agent` built from a `Learner` and a preset table."""

    name: str
    config_cls: type
    learner: Any = dataclasses.field(repr=False)
    preset_overrides: Callable[[str, str], dict[str, Any]] = dataclasses.field(repr=False)

    # -- configuration
    def default_config(self, env_name: str, preset: str = "default") -> Any:
        check_preset(preset)
        cfg = replace_config(self.config_cls(), self.preset_overrides(env_name, preset))
        return self.check(cfg)

    def check(self, cfg: Any) -> Any:
        check_config(cfg)
        self.learner.check(cfg)
        return cfg

    # -- state
    def init(
        self,
        cfg: Any,
        env: Env,
        source: ResetSource,
        key: jax.Array,
        *,
        env_state: resets.EnvState | None = None,
    ) -> OffPolicyState:
        k_learn, k_src, k_state = jax.random.split(key, 3)
        learner = self.learner.init_learner(cfg, env.obs_size, env.action_size, k_learn)
        env_state = init_envs(cfg, env, key, env_state)
        example = Batch(
            obs=jax.ShapeDtypeStruct((env.obs_size,), jnp.float32),
            action=jax.ShapeDtypeStruct((env.action_size,), jnp.float32),
            reward=jax.ShapeDtypeStruct((), jnp.float32),
            next_obs=jax.ShapeDtypeStruct((env.obs_size,), jnp.float32),
            terminated=jax.ShapeDtypeStruct((), jnp.bool_),
        )
        return OffPolicyState(
            learner=learner,
            normalizer=networks.normalizer_init(env.obs_size),
            replay=replay.init(example, cfg.buffer_size),
            rollout=RolloutState(env_state, source.init(k_src)),
            key=k_state,
            env_steps=jnp.zeros((), jnp.int32),
            grad_steps=jnp.zeros((), jnp.int32),
            action_size=env.action_size,
        )

    def env_steps(self, cfg: Any, state: OffPolicyState) -> jax.Array:
        return state.env_steps

    def _norm(self, cfg: Any, state: OffPolicyState) -> Normalizer | None:
        return state.normalizer if cfg.normalize_obs else None

    def value_fn(self, cfg: Any, state: OffPolicyState) -> ValueFn:
        """obs [N, obs_size] (raw) -> min_i Q_i(s, pi_det(s)) [N], as the exported value_fn."""
        return _value_fn(cfg, self.learner.policy_kind, state, self._norm(cfg, state))

    # -- training
    def train_chunk(
        self, cfg: Any, env: Env, source: ResetSource, state: OffPolicyState
    ) -> tuple[OffPolicyState, dict[str, jax.Array]]:
        key, k_d0, k_iters = jax.random.split(state.key, 3)
        # a fresh d0 bank per chunk keeps starts from d0 distributed as d0 (see resets)
        env_state = resets.refresh_d0(env, state.rollout.env, k_d0)
        state = state.replace(key=key, rollout=state.rollout._replace(env=env_state))

        # The chunk's new rows are staged and written once after the scan (replay.Staged says
        # why); a chunk of more rows than the buffer holds writes them as it goes.
        staged = replay.stage_or_none(state.replay, cfg.chunk_iters * cfg.num_envs)

        def body(carry: tuple[OffPolicyState, Any], k: jax.Array):
            st, stg = carry
            st, stg, out = self._iteration(cfg, env, source, st, stg, k)
            return (st, stg), out

        keys = jax.random.split(k_iters, cfg.chunk_iters)
        (state, staged), (stats, upd, ready) = jax.lax.scan(body, (state, staged), keys)
        state = state.replace(replay=replay.commit(state.replay, staged))
        metrics = {k: jnp.sum(v) for k, v in stats.items()}
        metrics.update({k: masked_mean(v, ready) for k, v in upd.items()})
        metrics["update_iters"] = jnp.sum(ready.astype(jnp.float32))
        metrics["buffer_size"] = state.replay.size.astype(jnp.float32)
        metrics["grad_steps"] = state.grad_steps.astype(jnp.float32)
        for k, v in source.metrics(state.rollout.source).items():
            metrics[f"source_{k}"] = jnp.asarray(v, jnp.float32)
        return state, metrics

    def _iteration(
        self,
        cfg: Any,
        env: Env,
        source: ResetSource,
        st: OffPolicyState,
        staged: replay.Staged | None,
        key: jax.Array,
    ):
        k_col, k_sample, k_upd = jax.random.split(key, 3)
        learner_fns = self.learner
        norm = self._norm(cfg, st)

        def policy(obs: jax.Array, k: jax.Array) -> jax.Array:
            k_pi, k_rand = jax.random.split(k)
            x = networks.normalize(norm, obs)
            act = learner_fns.explore(cfg, st.learner, x, k_pi, st.action_size)
            rand = jax.random.uniform(k_rand, act.shape, minval=-1.0, maxval=1.0)
            return jnp.where(st.env_steps < cfg.random_steps, rand, act)

        value = _value_fn(cfg, learner_fns.policy_kind, st, norm)
        rollout, trans = collect_step(env, source, policy, value, st.rollout, k_col)
        normalizer = st.normalizer
        if cfg.normalize_obs:
            normalizer = networks.normalizer_update(normalizer, trans.obs)
        buf, staged, size, batches = replay.add_and_sample(
            st.replay,
            staged,
            transition_rows(trans),
            k_sample,
            (cfg.updates_per_step, cfg.batch_size),
        )
        ready = size >= max(int(cfg.learning_starts), 1)
        batches = normalize_batch(normalizer if cfg.normalize_obs else None, batches)

        def do_update(learner: Any, batches: Batch):
            return learner_fns.update(cfg, learner, batches, k_upd, st.grad_steps)

        out_shape = jax.eval_shape(do_update, st.learner, batches)

        def skip(learner: Any, batches: Batch):
            return learner, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out_shape[1])

        # Under vmap over seeds this cond becomes a select (both branches run); that only
        # wastes the compute of the first learning_starts rows.
        learner, upd = jax.lax.cond(ready, do_update, skip, st.learner, batches)
        new = OffPolicyState(
            learner=learner,
            normalizer=normalizer,
            replay=buf,
            rollout=rollout,
            key=st.key,
            env_steps=st.env_steps + cfg.num_envs,
            grad_steps=st.grad_steps + jnp.where(ready, cfg.updates_per_step, 0),
            action_size=st.action_size,
        )
        return new, staged, (episode_stats(trans), upd, ready)

    # -- export
    def export(self, cfg: Any, env: Env, state: OffPolicyState) -> ExportParts:
        meta = {
            "env": env.name,
            "algo": self.name,
            "kind": self.learner.policy_kind,
            "hidden": [int(h) for h in cfg.hidden],
            "activation": cfg.activation,
            "normalize": bool(cfg.normalize_obs),
            "obs_size": env.obs_size,
            "action_size": env.action_size,
            "critic_kind": CRITIC_KIND,
            "critic_hidden": [int(h) for h in cfg.q_hidden],
            "critic_activation": cfg.q_activation,
            "critic_normalized": True,
        }
        return ExportParts(
            params=state.learner.actor,
            normalizer=self._norm(cfg, state),
            critic=state.learner.critic,
            meta=meta,
        )


def _value_fn(cfg: Any, kind: str, state: OffPolicyState, norm: Normalizer | None) -> ValueFn:
    learner = state.learner

    def value(obs: jax.Array) -> jax.Array:
        x = networks.normalize(norm, obs)
        return q_of_policy(cfg, kind, state.action_size, learner.actor, learner.critic, x)

    return value


# --------------------------------------------------------------------------------------------
# Presets

# run lengths (env steps per seed) of the 'default' preset; the paper trained SAC/TD3 for 3M
DEFAULT_STEPS = {
    "humanoid": 3_000_000,
    "ant": 3_000_000,
    "walker2d": 2_000_000,
    "hopper": 1_000_000,
    "inverted_pendulum": 100_000,
}


def common_presets(env_name: str, preset: str) -> dict[str, Any]:
    """Overrides of OffPolicyConfig's defaults for a preset (shared by SAC and TD3)."""
    if preset == "default":
        # The fast massively parallel setting (brax's MJX SAC notebook: 128 envs, batch 512,
        # 64 updates per vectorised step) with the paper's gamma.
        return {"total_steps": DEFAULT_STEPS.get(env_name, 1_000_000)}
    if preset == "paper":
        # Spinning Up's SAC / TD3 (spinup/algos/pytorch/sac/sac.py, the base of the authors'
        # gsac2.py), point by point: one env, one update per env step (Spinning Up runs them in
        # bursts of update_every = 50 every 50 steps; here they interleave, the same ratio),
        # batch 100, lr 1e-3 for actor and critics, gamma 0.99, polyak 0.995, a 1M replay,
        # 10k uniform-random steps, updates after 1k, (256, 256) ReLU, no observation
        # normalisation; SAC adds a fixed alpha 0.2 (sac.py). 3M steps: the paper's text (the
        # authors' STA launcher runs 900 epochs of 4000 steps, 3.6M). A population (--seeds N)
        # is N such one-env agents in one program.
        return {
            "num_envs": 1,
            "updates_per_step": 1,
            "batch_size": 100,
            "chunk_iters": 1000,
            "total_steps": 3_000_000,
            "buffer_size": 1_000_000,
            "learning_starts": 1000,
            "random_steps": 10_000,
            "gamma": 0.99,
            "polyak": 0.995,
            "actor_lr": 1e-3,
            "critic_lr": 1e-3,
            "normalize_obs": False,
        }
    if preset == "cpu":
        # small enough for a 2-core CPU in a few minutes (a smoke run, not a converged agent)
        return {
            "num_envs": 16,
            "updates_per_step": 8,
            "batch_size": 128,
            "chunk_iters": 50,
            "total_steps": 20_000 if env_name == "inverted_pendulum" else 50_000,
            "buffer_size": 100_000,
            "learning_starts": 1000,
            "random_steps": 1000,
            "actor_lr": 1e-3,
            "critic_lr": 1e-3,
            "hidden": (64, 64),
        }
    if preset == "tiny":
        # for tests and notebooks: compiles and runs in seconds; still learns inverted_pendulum
        # (SAC, seeds 0-5: five of six above 5x their untrained return by 12k steps, all six
        # by 20k)
        return {
            "num_envs": 8,
            "updates_per_step": 4,
            "batch_size": 64,
            "chunk_iters": 10,
            "total_steps": 12_000 if env_name == "inverted_pendulum" else 800,
            "buffer_size": 16_384,
            "learning_starts": 500,
            "random_steps": 500,
            "actor_lr": 1e-3,
            "critic_lr": 1e-3,
            "hidden": (32, 32),
        }
    raise ValueError(f"unknown preset {preset!r}")
