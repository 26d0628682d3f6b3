"""SA-PPO: the SGLD inner maximisation stays in the eps ball and finds larger KL than random
points; the regulariser is zero for a policy that ignores its input and positive otherwise; eps
ramps up; SA-PPO learns the inverted pendulum."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import checkpoint, rollout
from relayjax.agents import get_agent, ppo, sappo
from relayjax.agents import ppo_losses as L
from relayjax.agents.base import replace_config

OBS, ACT, N = 11, 3, 64


@pytest.fixture(scope="module")
def policy():
    cfg = sappo.default_config("hopper", "tiny")
    nets = ppo.make_nets(cfg, ACT)
    params = nets.policy.init(jax.random.PRNGKey(0), jnp.zeros((1, OBS)))
    x = jax.random.normal(jax.random.PRNGKey(1), (N, OBS))
    return cfg, nets, params, x


def _dist_fn(cfg, nets, params):
    return lambda x: ppo.policy_dist(cfg, nets, params, x)


def _blind(params):
    # zero the first layer's kernel: the output no longer depends on the input at all
    p = jax.tree.map(lambda a: a, params)
    first = p["params"]["Dense_0"]
    p["params"]["Dense_0"] = {**first, "kernel": jnp.zeros_like(first["kernel"])}
    return p


@pytest.mark.parametrize("eps", [0.01, 0.1, 1.0])
def test_sgld_iterates_stay_in_the_ball(policy, eps):
    cfg, nets, params, x = policy
    its = jax.jit(sappo.sgld_iterates, static_argnums=(0, 4))(
        _dist_fn(cfg, nets, params), x, jax.random.PRNGKey(2), eps, 10
    )
    assert its.shape == (11, N, OBS)
    dev = np.abs(np.asarray(its) - np.asarray(x)[None])
    assert dev.max() <= eps * (1 + 1e-5)
    assert dev.max() >= 0.5 * eps  # it does move: every step is +-eps/steps per coordinate


def test_sgld_finds_more_kl_than_random_points(policy):
    cfg, nets, params, x = policy
    dist_fn = _dist_fn(cfg, nets, params)
    eps = 0.5
    clean = dist_fn(x)
    x_adv = sappo.sgld_attack(dist_fn, x, jax.random.PRNGKey(3), eps, 10)
    kl_sgld = float(jnp.mean(L.kl(clean, dist_fn(x_adv))))
    corners = x + eps * jnp.sign(jax.random.normal(jax.random.PRNGKey(4), (20,) + x.shape))
    kl_rand = float(jnp.mean(jax.vmap(lambda xr: L.kl(clean, dist_fn(xr)))(corners)))
    assert kl_sgld > 1.5 * kl_rand > 0


def test_regularizer_zero_iff_policy_ignores_input(policy):
    cfg, nets, params, x = policy
    reg = jax.jit(sappo.sa_regularizer, static_argnums=(0, 4))
    key = jax.random.PRNGKey(5)
    blind = float(reg(_dist_fn(cfg, nets, _blind(params)), x, key, 0.3, 10))
    seeing = float(reg(_dist_fn(cfg, nets, params), x, key, 0.3, 10))
    at_zero_eps = float(reg(_dist_fn(cfg, nets, params), x, key, 0.0, 10))
    assert blind == 0.0
    assert at_zero_eps == 0.0
    assert seeing > 1e-6


def test_regularizer_gradient_pushes_towards_smoothness(policy):
    cfg, nets, params, x = policy

    def reg_of(p):
        return sappo.sa_regularizer(_dist_fn(cfg, nets, p), x, jax.random.PRNGKey(6), 0.3, 10)

    r0, g = jax.value_and_grad(reg_of)(params)
    stepped = jax.tree.map(lambda p, d: p - 0.05 * d, params, g)
    assert float(optax_norm(g)) > 0
    assert float(reg_of(stepped)) < float(r0)


def optax_norm(tree):
    return jnp.sqrt(sum(jnp.sum(a * a) for a in jax.tree.leaves(tree)))


def test_eps_schedule():
    cfg = replace_config(
        sappo.default_config("hopper", "tiny"),
        {"sa_eps": 0.2, "sa_eps_ramp": 0.5, "total_steps": 1000},
    )
    at = lambda n: float(sappo.eps_at(cfg, jnp.asarray(n)))  # noqa: E731
    assert at(0) == 0.0
    assert at(250) == pytest.approx(0.1)
    assert at(500) == pytest.approx(0.2)
    assert at(900) == pytest.approx(0.2)


def test_bad_config_names_the_value():
    cfg = sappo.default_config("hopper", "tiny")
    with pytest.raises(ValueError, match="sa_eps_ramp"):
        sappo.validate(replace_config(cfg, {"sa_eps_ramp": 2.0}))
    with pytest.raises(ValueError, match="sgld_steps"):
        sappo.validate(replace_config(cfg, {"sgld_steps": 0}))


@pytest.mark.slow
def test_sappo_learns_inverted_pendulum(pendulum):
    """A population of 2 seeds, vmapped as train.py does."""
    agent = get_agent("sappo")
    cfg = agent.default_config("inverted_pendulum", "cpu")
    src = rollout.D0Source()
    keys = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
    state = jax.jit(jax.vmap(lambda k: agent.init(cfg, pendulum, src, k)))(keys)
    step = jax.jit(jax.vmap(lambda s: agent.train_chunk(cfg, pendulum, src, s)))
    history = []
    while int(state.env_steps[0]) < cfg.total_steps:
        state, m = step(state)
        history.append(jax.device_get(m))
    parts = [agent.export(cfg, pendulum, jax.tree.map(lambda x, i=i: x[i], state)) for i in (0, 1)]
    assert parts[0].meta["algo"] == "sappo" and parts[0].meta["kind"] == "tanh_gaussian"
    act = checkpoint.act_fn(parts[0].meta)
    ev = jax.jit(lambda p, n, k: rollout.evaluate(pendulum, lambda o: act(p, n, o), k, 16))
    key = jax.random.PRNGKey(99)
    rets = [float(ev(p.params, p.normalizer, key)["eval_return"]) for p in parts]
    kl = [np.round(h["sa_kl"], 4).tolist() for h in history[::4]]
    print(f"SA-PPO pendulum eval returns {rets}; sa_kl {kl}")
    # the regulariser was active (eps ramped up from 0 to sa_eps) and the agents still learned
    assert np.all(history[0]["sa_eps"] < history[-1]["sa_eps"])
    np.testing.assert_allclose(history[-1]["sa_eps"], cfg.sa_eps, rtol=1e-5)
    assert all(np.all(h["sa_kl"] >= 0) for h in history) and np.all(history[-1]["sa_kl"] > 0)
    random_return = 10.0  # a uniform random policy: ~4-7 (tests/test_ppo.py measures it)
    for r in rets:
        assert r > 10 * random_return
    assert np.mean(rets) > 300
