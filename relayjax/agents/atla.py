"""ATLA-PPO (Zhang et al. 2021, "Robust RL on state observations with learned optimal adversary"):
the agent and a learned adversary trained in alternation.

The adversary is itself a PPO learner. Its observation is the agent's clean normalised observation
x, its action a perturbation: the agent sees x + eps * tanh(u_adv), u_adv ~ N(mean(x), std(x)),
so every perturbation lies in the l_inf ball of radius eps (in normalised-observation units, as in
the authors' code, whose env wrapper normalised states). Its reward is minus the agent's (scaled)
reward: it learns to lower the agent's return.

One cycle (one `chunk_iters` unit):
  agent_iters  agent iterations: a rollout with the adversary perturbing (sampled), the agent's
               PPO update on the perturbed inputs it saw; the observation normaliser and reward
               statistics move here only
  adv_iters    adversary iterations: a fresh rollout, the adversary's PPO update with the agent
               frozen (normalisation read-only, as the authors freeze their env normaliser)
Each phase collects its own rollout, so env_steps counts both; the authors alternate 1:1.
`agent_iters=0` trains an adversary alone against a fixed agent: the "optimal attack" used to
evaluate any agent (`attack_config` and `init(..., agent=, normalizer=)`).

The agent's critic sees the clean observation: V is a training device only, never part of the
exported policy, and a clean-state V is what reset sources (STA) ask for. The exported policy is
the agent; relay evaluation runs it on clean observations.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from relayjax import networks, resets
from relayjax.agents import ppo, sappo
from relayjax.agents import ppo_losses as L
from relayjax.agents.base import ExportParts, ModuleAgent, init_envs
from relayjax.envs import Env
from relayjax.networks import Normalizer
from relayjax.rollout import ResetSource, RolloutState, ValueFn, episode_stats

# Per-env eps from the authors' ATLA configs (Humanoid from their SA-PPO one).
ATLA_EPS = {"humanoid": 0.075, "hopper": 0.075, "walker2d": 0.05, "ant": 0.15}
# The `default` preset trains ATLA + SA (the authors' `adv_sa_ppo` mode, their most robust
# agents, there with an LSTM policy) with SA-PPO's per-env regulariser weight. On Hopper at 8M
# steps (docs/results.md, 2026-12-21) plain ATLA lost 54-59% of its return to SGLD and a
# learned adversary, more than plain PPO's 39-49%; with the regulariser at 0.1 it lost at most 1%.
# `--set sa_kappa=0` gives plain ATLA.
DEFAULT_SA_KAPPA = {e: sappo.SA_DEFAULTS[e]["sa_kappa"] for e in ATLA_EPS}
# The authors' 'paper' learning rates and entropy costs: (agent lr, agent value lr, agent entropy,
# adversary lr, adversary value lr, adversary entropy).
_PAPER = {
    "hopper": (3e-4, 2.5e-4, 0.01, 3e-3, 3e-5, 0.0),
    "walker2d": (4e-4, 3e-4, 3e-4, 1e-3, 1e-4, 1e-5),
    "ant": (5e-5, 1e-5, 3e-4, 3e-5, 1e-5, 1e-5),
    "humanoid": (1.5e-4, 1e-4, 0.0, 1.5e-4, 1e-4, 0.0),
    "inverted_pendulum": (3e-4, 2.5e-4, 0.0, 3e-4, 2.5e-4, 0.0),
}


@dataclasses.dataclass(frozen=True)
class ATLAConfig(ppo.PPOConfig):
    atla_eps: float = 0.075  # l_inf radius of the perturbation, normalised-observation units
    agent_iters: int = 1  # agent iterations per cycle
    adv_iters: int = 1  # adversary iterations per cycle
    adv_learning_rate: float = 3e-4
    adv_value_lr: float | None = None  # None: adv_learning_rate
    adv_entropy_cost: float = 0.0
    adv_clip_eps: float = 0.2
    adv_hidden: tuple[int, ...] | None = None  # None: the agent's
    adv_activation: str | None = None  # None: the agent's
    sa_kappa: float = 0.0  # > 0 adds SA-PPO's regulariser (ATLA + SA; DEFAULT_SA_KAPPA's preset)
    sgld_steps: int = 10

    @property
    def steps_per_cycle(self) -> int:
        return self.steps_per_iter * (self.agent_iters + self.adv_iters)

    @property
    def steps_per_chunk(self) -> int:
        return self.steps_per_cycle * self.chunk_iters


def validate(cfg: ATLAConfig) -> ATLAConfig:
    ppo.validate(cfg)
    if cfg.atla_eps < 0:
        raise ValueError(f"atla_eps must be >= 0, got {cfg.atla_eps}")
    if cfg.agent_iters < 0 or cfg.adv_iters < 0 or cfg.agent_iters + cfg.adv_iters == 0:
        raise ValueError(
            f"agent_iters and adv_iters must be >= 0 and not both 0, got "
            f"{cfg.agent_iters} and {cfg.adv_iters}"
        )
    if cfg.adv_clip_eps <= 0:
        raise ValueError(f"adv_clip_eps must be > 0, got {cfg.adv_clip_eps}")
    if cfg.adv_activation is not None:
        networks.check_activation(cfg.adv_activation)
    if cfg.sa_kappa < 0:
        raise ValueError(f"sa_kappa must be >= 0, got {cfg.sa_kappa}")
    return cfg


def default_config(env_name: str, preset: str = "default") -> ATLAConfig:
    base = ppo.preset_overrides(env_name, preset)
    base["atla_eps"] = ATLA_EPS.get(env_name, 0.1)
    if preset == "paper":
        lr, vlr, ent, alr, avlr, aent = _PAPER[env_name]
        base.update(
            learning_rate=lr,
            value_lr=vlr,
            entropy_cost=ent,
            adv_learning_rate=alr,
            adv_value_lr=avlr,
            adv_entropy_cost=aent,
            # the authors' 2441 cycles of 2048 agent + 2048 adversary steps
            total_steps=2441 * 2 * 2048,
        )
    else:
        # the same budget for the agent as plain PPO gets: both phases count
        base["total_steps"] = 2 * base["total_steps"]
        base["adv_learning_rate"] = base.get("learning_rate", ppo.PPOConfig.learning_rate)
        if preset == "default":
            # not the cpu / tiny presets: their SGLD steps would slow the CPU smoke runs
            base["sa_kappa"] = DEFAULT_SA_KAPPA.get(env_name, 0.0)
    return validate(ATLAConfig(**base))


def adversary_config(cfg: ATLAConfig) -> ppo.PPOConfig:
    """The adversary's PPO hyperparameters: the agent's batch shape and returns, its own rates."""
    shared = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(ppo.PPOConfig)}
    shared.update(
        learning_rate=cfg.adv_learning_rate,
        value_lr=cfg.adv_value_lr,
        entropy_cost=cfg.adv_entropy_cost,
        clip_eps=cfg.adv_clip_eps,
        hidden=cfg.adv_hidden if cfg.adv_hidden is not None else cfg.hidden,
        activation=cfg.adv_activation or cfg.activation,
    )
    return ppo.PPOConfig(**shared)


class ATLAState(NamedTuple):
    agent: ppo.Learner
    adversary: ppo.Learner
    normalizer: Normalizer
    reward_stats: L.ReturnStats
    rollout: RolloutState
    key: jax.Array
    env_steps: jax.Array  # int32 [], both phases


def init(
    cfg: ATLAConfig,
    env: Env,
    source: ResetSource,
    key: jax.Array,
    agent: ppo.Learner | None = None,
    normalizer: Normalizer | None = None,
    *,
    env_state: resets.EnvState | None = None,
) -> ATLAState:
    """A fresh agent and adversary (or the given agent and normaliser, e.g. to attack it), and
    the envs (`env_state`, or `base.start_envs` of this key)."""
    validate(cfg)
    k_agent, k_adv, k_src, k_run = jax.random.split(key, 4)
    env_state = init_envs(cfg, env, key, env_state)
    nets = ppo.make_nets(cfg, env.action_size)
    acfg = adversary_config(cfg)
    adv_nets = ppo.make_nets(acfg, env.obs_size)
    if agent is None:
        agent = ppo.init_learner(cfg, nets, env.obs_size, k_agent)
    return ATLAState(
        agent=agent,
        adversary=ppo.init_learner(acfg, adv_nets, env.obs_size, k_adv),
        normalizer=normalizer if normalizer is not None else networks.normalizer_init(env.obs_size),
        reward_stats=L.return_stats_init(cfg.num_envs),
        rollout=RolloutState(env_state, source.init(k_src)),
        key=k_run,
        env_steps=jnp.zeros((), jnp.int32),
    )


def perturbation(
    acfg: ppo.PPOConfig,
    adv_nets: ppo.Nets,
    adv_policy: Any,
    x: jax.Array,
    eps: float,
    key: jax.Array | None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(delta [N, O] with |delta| <= eps, u [N, O], log N(u) [N]) at clean normalised x.

    key None: the deterministic perturbation eps * tanh(mean) (for evaluation).
    """
    if key is None:
        u = ppo.policy_dist(acfg, adv_nets, adv_policy, x).mean
        return eps * jnp.tanh(u), u, jnp.zeros(x.shape[:-1])
    a, u, logp = ppo.sample_action(acfg, adv_nets, adv_policy, x, key)
    return eps * a, u, logp


class _Played(NamedTuple):
    """One rollout of the agent under the adversary's perturbation (both phases collect it)."""

    nets: ppo.Nets
    acfg: ppo.PPOConfig
    adv_nets: ppo.Nets
    carry: Any  # the rollout carry to keep
    trans: Any  # [T, N] transitions (clean observations)
    agent_u: jax.Array  # [T, N, A] the agent's pre-tanh action at x + delta
    agent_logp: jax.Array  # [T, N]
    delta: jax.Array  # [T, N, O] the perturbation, |delta| <= atla_eps
    adv_u: jax.Array  # [T, N, O] the adversary's pre-tanh action
    adv_logp: jax.Array  # [T, N]


def _play(cfg: ATLAConfig, env: Env, source: ResetSource, st: ATLAState, key: jax.Array):
    """Collect cfg.rollout_length steps: the adversary perturbs the normalised observation, the
    agent acts on the perturbed one; both sample (training), each with its own key."""
    nets = ppo.make_nets(cfg, env.action_size)
    acfg = adversary_config(cfg)
    adv_nets = ppo.make_nets(acfg, env.obs_size)
    norm, agent, adv = st.normalizer, st.agent.params, st.adversary.params

    def act(obs, k):
        k_adv, k_act = jax.random.split(k)
        x = networks.normalize(norm, obs)
        delta, adv_u, adv_logp = perturbation(acfg, adv_nets, adv["policy"], x, cfg.atla_eps, k_adv)
        a, u, logp = ppo.sample_action(cfg, nets, agent["policy"], x + delta, k_act)
        return a, (u, logp, delta, adv_u, adv_logp)

    vfn = ppo.make_value_fn(nets, agent["value"], norm)
    carry, trans, outs = ppo.collect(env, source, act, vfn, st.rollout, key, cfg.rollout_length)
    return _Played(nets, acfg, adv_nets, carry, trans, *outs)


def _agent_phase(cfg: ATLAConfig, env: Env, source: ResetSource, st: ATLAState):
    key, k_col, k_upd = jax.random.split(st.key, 3)
    p = _play(cfg, env, source, st, k_col)
    nets, trans, agent = p.nets, p.trans, st.agent.params
    norm = st.normalizer
    if cfg.normalize:
        norm = networks.normalizer_update(norm, trans.obs)
    x = networks.normalize(norm, trans.obs)
    x_next = networks.normalize(norm, trans.next_obs)
    reward_stats, reward = ppo.scale_rewards(cfg, st.reward_stats, trans)
    batch = ppo.prepare_batch(
        cfg, nets, agent["value"], x + p.delta, x, x_next, p.agent_u, p.agent_logp, reward, trans
    )
    extra = None
    if cfg.sa_kappa > 0:
        scfg = sappo.SAPPOConfig(
            **{f.name: getattr(cfg, f.name) for f in dataclasses.fields(ppo.PPOConfig)},
            sa_kappa=cfg.sa_kappa,
            sa_eps=cfg.atla_eps,
            sgld_steps=cfg.sgld_steps,
        )
        extra = sappo.make_extra_loss(scfg, env, jnp.asarray(cfg.atla_eps, jnp.float32))
    learner, metrics = ppo.update(
        cfg, nets, st.agent, batch, k_upd, ppo.lr_scale(cfg, st.env_steps), extra
    )
    new = st._replace(
        agent=learner,
        normalizer=norm,
        reward_stats=reward_stats,
        rollout=p.carry,
        key=key,
        env_steps=st.env_steps + cfg.steps_per_iter,
    )
    return new, ppo.StepMetrics(episode_stats(trans), metrics)


def _adversary_phase(cfg: ATLAConfig, env: Env, source: ResetSource, st: ATLAState):
    key, k_col, k_upd = jax.random.split(st.key, 3)
    p = _play(cfg, env, source, st, k_col)
    acfg, adv_nets, trans, adv = p.acfg, p.adv_nets, p.trans, st.adversary.params
    x = networks.normalize(st.normalizer, trans.obs)
    x_next = networks.normalize(st.normalizer, trans.next_obs)
    _, reward = ppo.scale_rewards(cfg, st.reward_stats, trans, update_stats=False)
    batch = ppo.prepare_batch(
        acfg, adv_nets, adv["value"], x, x, x_next, p.adv_u, p.adv_logp, -reward, trans
    )
    learner, metrics = ppo.update(
        acfg, adv_nets, st.adversary, batch, k_upd, ppo.lr_scale(cfg, st.env_steps)
    )
    new = st._replace(
        adversary=learner, rollout=p.carry, key=key, env_steps=st.env_steps + cfg.steps_per_iter
    )
    stats = {"adv_" + k: v for k, v in episode_stats(trans).items()}
    return new, ppo.StepMetrics(stats, {"adv_" + k: v for k, v in metrics.items()})


def cycle(cfg: ATLAConfig, env: Env, source: ResetSource, st: ATLAState):
    """agent_iters agent iterations, then adv_iters adversary iterations (a static sequence)."""
    sums: dict[str, list[jax.Array]] = {}
    means: dict[str, list[jax.Array]] = {}
    for phase, n in ((_agent_phase, cfg.agent_iters), (_adversary_phase, cfg.adv_iters)):
        for _ in range(n):
            st, m = phase(cfg, env, source, st)
            for k, v in m.sums.items():
                sums.setdefault(k, []).append(v)
            for k, v in m.means.items():
                means.setdefault(k, []).append(v)
    return st, ppo.StepMetrics(
        {k: sum(v) for k, v in sums.items()}, {k: jnp.mean(jnp.stack(v)) for k, v in means.items()}
    )


def train_chunk(
    cfg: ATLAConfig, env: Env, source: ResetSource, state: ATLAState
) -> tuple[ATLAState, dict[str, jax.Array]]:
    """cfg.chunk_iters cycles for ONE seed. Training returns ('return_sum', ...) are those of
    the agent phase, under the adversary; train.py's evaluation is on clean observations."""
    return ppo.chunk(cfg, env, source, state, lambda s: cycle(cfg, env, source, s))


def export(cfg: ATLAConfig, env: Env, state: ATLAState) -> ExportParts:
    """The agent (what relay evaluation uses); the adversary stays in the training state."""
    return ppo.export_parts(cfg, env, state.agent, state.normalizer, "atla")


def value_fn(cfg: ATLAConfig, state: ATLAState) -> ValueFn:
    nets = ppo.make_nets(cfg, 1)
    return ppo.make_value_fn(nets, state.agent.params["value"], state.normalizer)


def adversary_fn(cfg: ATLAConfig, env: Env, state: ATLAState):
    """x [N, O] (normalised) -> the deterministic perturbed input x + eps * tanh(mean_adv(x))."""
    acfg = adversary_config(cfg)
    adv_nets = ppo.make_nets(acfg, env.obs_size)
    policy = state.adversary.params["policy"]

    def attack(x: jax.Array) -> jax.Array:
        delta, _, _ = perturbation(acfg, adv_nets, policy, x, cfg.atla_eps, None)
        return x + delta

    return attack


def attack_config(cfg: ppo.PPOConfig, eps: float, **overrides: Any) -> ATLAConfig:
    """An adversary-only ATLA config (agent frozen) for attacking a PPO-family agent."""
    shared = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(ppo.PPOConfig)}
    shared.update(overrides)
    return validate(ATLAConfig(**shared, atla_eps=eps, agent_iters=0, adv_iters=1))


AGENT = ModuleAgent(
    name="atla",
    config_cls=ATLAConfig,
    default_config=default_config,
    check=validate,
    init=init,
    train_chunk=train_chunk,
    export=export,
    value_fn=value_fn,
)
