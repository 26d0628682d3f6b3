"""ATLA-PPO: the adversary's perturbation stays inside the eps ball; ATLA learns the inverted
pendulum; an adversary trained against a frozen agent lowers its return."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import rollout
from relayjax.agents import atla, attacks, get_agent, ppo, sappo
from relayjax.agents.base import replace_config

# Two running stds. Measured on the 2-core CPU against seed 0 of `trained`: an adversary's
# deterministic perturbation at eps 2 topples the pole (return 1000 -> 3) after 20k steps of
# training, at eps 1 only after ~60k (its sampled perturbations do earlier: uniform noise of
# radius 1 alone drops the return to ~160, but the deterministic mean needs longer to move).
ATTACK_EPS = 2.0
ATTACK_STEPS = 30_720


def test_perturbation_stays_in_the_ball(hopper):
    cfg = atla.default_config("hopper", "tiny")
    acfg = atla.adversary_config(cfg)
    adv_nets = ppo.make_nets(acfg, hopper.obs_size)
    params = ppo.init_learner(acfg, adv_nets, hopper.obs_size, jax.random.PRNGKey(0)).params
    # a large last layer, so that tanh saturates and the bound is what holds deltas in
    params = jax.tree.map(lambda a: a * 300.0, params)
    x = jax.random.normal(jax.random.PRNGKey(1), (256, hopper.obs_size)) * 3
    for key in (jax.random.PRNGKey(2), None):
        delta, u, _ = atla.perturbation(acfg, adv_nets, params["policy"], x, cfg.atla_eps, key)
        assert delta.shape == x.shape
        assert float(jnp.max(jnp.abs(delta))) <= cfg.atla_eps * (1 + 1e-6)
        assert float(jnp.max(jnp.abs(delta))) > 0.5 * cfg.atla_eps
    with pytest.raises(ValueError, match="agent_iters"):
        atla.validate(replace_config(cfg, {"agent_iters": 0, "adv_iters": 0}))


def test_default_preset_trains_atla_with_the_sa_regulariser():
    """`default` is ATLA + SA at SA-PPO's per-env weight (plain ATLA was not robust on Hopper);
    the CPU presets stay plain, and `sa_kappa=0` turns it off."""
    for env_name in atla.ATLA_EPS:
        cfg = atla.default_config(env_name)
        assert cfg.sa_kappa == sappo.SA_DEFAULTS[env_name]["sa_kappa"] > 0, env_name
        assert atla.default_config(env_name, "paper").sa_kappa == 0.0
    assert atla.default_config("hopper", "cpu").sa_kappa == 0.0
    assert atla.default_config("hopper", "tiny").sa_kappa == 0.0
    assert atla.default_config("inverted_pendulum").sa_kappa == 0.0
    plain = replace_config(atla.default_config("hopper"), {"sa_kappa": 0.0})
    assert plain.sa_kappa == 0.0 and isinstance(plain, atla.ATLAConfig)


@pytest.fixture(scope="module")
def trained(pendulum):
    """ATLA on the pendulum, a population of 2 seeds vmapped as train.py does."""
    agent = get_agent("atla")
    cfg = agent.default_config("inverted_pendulum", "cpu")
    src = rollout.D0Source()
    keys = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
    state = jax.jit(jax.vmap(lambda k: agent.init(cfg, pendulum, src, k)))(keys)
    step = jax.jit(jax.vmap(lambda s: agent.train_chunk(cfg, pendulum, src, s)))
    history = []
    while int(state.env_steps[0]) < cfg.total_steps:
        state, m = step(state)
        history.append(jax.device_get(m))
    return cfg, state, history


@pytest.fixture(scope="module")
def evaluate(pendulum):
    """Return of a deterministic agent whose inputs a learned adversary perturbs by `scale` times
    its perturbation (0: clean). Everything is an argument, so it compiles once."""
    cfg = atla.attack_config(ppo.default_config("inverted_pendulum", "cpu"), ATTACK_EPS)
    acfg = atla.adversary_config(cfg)
    nets = ppo.make_nets(cfg, pendulum.action_size)
    adv_nets = ppo.make_nets(acfg, pendulum.obs_size)

    def run(agent_policy, norm, adv_policy, scale, eps, key):
        def dist_fn(x):
            return ppo.policy_dist(cfg, nets, agent_policy, x)

        def attack(x, k):
            return x + scale * atla.perturbation(acfg, adv_nets, adv_policy, x, eps, None)[0]

        return attacks.evaluate_attacked(pendulum, dist_fn, norm, attack, key, 16)["return"]

    run = jax.jit(run)
    return lambda *a: float(run(*a, jax.random.PRNGKey(99)))


@pytest.mark.slow
def test_atla_learns_inverted_pendulum(pendulum, trained, evaluate):
    cfg, state, history = trained
    rets = []
    for i in range(2):
        st = jax.tree.map(lambda x, i=i: x[i], state)
        parts = atla.export(cfg, pendulum, st)
        assert parts.meta["algo"] == "atla" and parts.meta["kind"] == "tanh_gaussian"
        rets.append(
            evaluate(parts.params, parts.normalizer, st.adversary.params["policy"], 0.0, 0.0)
        )
    print(f"ATLA pendulum clean eval returns {rets}")
    # both phases ran: each seed finished episodes in agent and in adversary phases. Summed over
    # the run, not read off the last chunk: once the pole stays up for the whole 1,000-step
    # episode, a chunk can end no episode of a phase (the first seed in a 2026-12-20 CI run: none).
    for k in ("episodes", "adv_episodes"):
        assert np.all(sum(h[k] for h in history) > 0), k
    random_return = 10.0  # a uniform random policy: ~4-7 (tests/test_ppo.py measures it)
    for r in rets:
        assert r > 10 * random_return
    assert np.mean(rets) > 300


@pytest.mark.slow
def test_learned_adversary_lowers_return(pendulum, trained, evaluate):
    """Train an adversary alone against the frozen ATLA agent of seed 0 (the 'optimal attack')."""
    cfg, state, _ = trained
    st = jax.tree.map(lambda x: x[0], state)
    acfg = atla.attack_config(ppo.default_config("inverted_pendulum", "cpu"), ATTACK_EPS)
    src = rollout.D0Source()
    ast = jax.jit(
        lambda k, agent, norm: atla.init(acfg, pendulum, src, k, agent=agent, normalizer=norm)
    )(jax.random.PRNGKey(3), st.agent, st.normalizer)
    step = jax.jit(lambda s: atla.train_chunk(acfg, pendulum, src, s))
    pol, norm = st.agent.params["policy"], st.normalizer
    clean = evaluate(pol, norm, ast.adversary.params["policy"], 0.0, ATTACK_EPS)
    before = evaluate(pol, norm, ast.adversary.params["policy"], 1.0, ATTACK_EPS)
    while int(ast.env_steps) < ATTACK_STEPS:
        ast, _ = step(ast)
    # the agent and its normaliser were frozen; only the adversary learned
    np.testing.assert_array_equal(ast.agent.params["policy"]["params"]["Dense_0"]["kernel"],
                                  pol["params"]["Dense_0"]["kernel"])  # fmt: skip
    np.testing.assert_array_equal(ast.normalizer.mean, norm.mean)
    after = evaluate(pol, norm, ast.adversary.params["policy"], 1.0, ATTACK_EPS)
    print(f"clean {clean:.1f}, untrained adversary {before:.1f}, trained adversary {after:.1f}")
    assert after < 0.5 * clean
    assert after < before
