"""PPO: GAE against a plain-Python reference, truncation bootstrapping, the normaliser and the
exported policy, learning the inverted pendulum, and resume == uninterrupted."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from relayjax import checkpoint, networks, rollout
from relayjax.agents import get_agent, ppo
from relayjax.agents import ppo_losses as L
from relayjax.agents.base import replace_config
from relayjax.envs import random_policy
from relayjax.resets import Transition


def _gae_reference(r, v, vn, term, trunc, gamma, lam):
    """Textbook GAE, one env and one step at a time."""
    t_len, b_len = r.shape
    adv = np.zeros_like(r)
    for b in range(b_len):
        acc = 0.0
        for t in reversed(range(t_len)):
            boot = 0.0 if term[t, b] else gamma * vn[t, b]
            delta = r[t, b] + boot - v[t, b]
            acc = delta if (term[t, b] or trunc[t, b]) else delta + gamma * lam * acc
            adv[t, b] = acc
    return adv, adv + v


def _random_rollout(seed, t_len=37, b_len=5):
    rng = np.random.default_rng(seed)
    r = rng.normal(size=(t_len, b_len)).astype(np.float32)
    v = rng.normal(size=(t_len, b_len)).astype(np.float32)
    vn = rng.normal(size=(t_len, b_len)).astype(np.float32)
    term = rng.random((t_len, b_len)) < 0.1
    trunc = (rng.random((t_len, b_len)) < 0.1) & ~term  # as resets.step reports them
    return r, v, vn, term, trunc


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(("gamma", "lam"), [(0.99, 0.95), (0.97, 1.0), (0.9, 0.0)])
def test_gae_matches_reference(seed, gamma, lam):
    r, v, vn, term, trunc = _random_rollout(seed)
    assert term.any() and trunc.any()
    adv, target = jax.jit(L.gae, static_argnums=(5, 6))(r, v, vn, term, trunc, gamma, lam)
    ref_adv, ref_target = _gae_reference(r, v, vn, term, trunc, gamma, lam)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(target, ref_target, rtol=1e-5, atol=1e-5)


def test_gae_bootstraps_truncation_but_not_termination():
    # one env, 3 steps: step 0 truncated, step 1 terminated, step 2 the rollout's last step
    r = np.array([[1.0], [2.0], [3.0]], np.float32)
    v = np.array([[10.0], [20.0], [30.0]], np.float32)
    vn = np.array([[100.0], [200.0], [300.0]], np.float32)  # V of the TRUE next obs
    term = np.array([[False], [True], [False]])
    trunc = np.array([[True], [False], [False]])
    g, lam = 0.9, 0.8
    adv, _ = L.gae(r, v, vn, term, trunc, g, lam)
    adv = np.asarray(adv)[:, 0]
    assert adv[0] == pytest.approx(1.0 + g * 100.0 - 10.0)  # truncated: bootstraps, stops
    assert adv[1] == pytest.approx(2.0 - 20.0)  # terminated: no bootstrap
    assert adv[2] == pytest.approx(3.0 + g * 300.0 - 30.0)  # rollout end: bootstraps


def test_prepare_batch_bootstraps_from_true_last_obs():
    """At a truncation the target uses V(next_obs) (the true last obs), not V(obs[t+1]) (the
    first obs of the next segment)."""
    cfg = dataclasses.replace(
        ppo.default_config("hopper", "tiny"), discount=0.9, gae_lambda=0.0, hidden=(8,)
    )
    nets = ppo.make_nets(cfg, 2)
    lrn = ppo.init_learner(cfg, nets, 3, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    t_len, b_len = 4, 2
    obs = jnp.asarray(rng.normal(size=(t_len, b_len, 3)), jnp.float32)
    next_obs = jnp.asarray(rng.normal(size=(t_len, b_len, 3)), jnp.float32)
    reward = jnp.asarray(rng.normal(size=(t_len, b_len)), jnp.float32)
    trunc = jnp.zeros((t_len, b_len), bool).at[1, 0].set(True)
    term = jnp.zeros((t_len, b_len), bool).at[2, 1].set(True)
    zeros = jnp.zeros((t_len, b_len))
    trans = Transition(obs, zeros, reward, next_obs, term, trunc, zeros, zeros, trunc, zeros)
    u = jnp.zeros((t_len, b_len, 2))
    batch = ppo.prepare_batch(
        cfg, nets, lrn.params["value"], obs, obs, next_obs, u, zeros, reward, trans
    )
    target = np.asarray(batch.target).reshape(t_len, b_len)
    v = lambda x: float(ppo.value(nets, lrn.params["value"], x))  # noqa: E731
    # lambda = 0: target = r + gamma * V(next) unless terminated
    assert target[1, 0] == pytest.approx(float(reward[1, 0]) + 0.9 * v(next_obs[1, 0]), abs=1e-5)
    assert target[1, 0] != pytest.approx(float(reward[1, 0]) + 0.9 * v(obs[2, 0]), abs=1e-3)
    assert target[2, 1] == pytest.approx(float(reward[2, 1]), abs=1e-6)


def test_tanh_gaussian_helpers():
    key = jax.random.PRNGKey(3)
    mean = jax.random.normal(key, (1000, 3))
    std = jnp.exp(jax.random.normal(jax.random.PRNGKey(4), (1000, 3)) * 0.3)
    p = L.Gaussian(mean, std)
    u = mean + std * jax.random.normal(jax.random.PRNGKey(5), mean.shape)
    ref = jax.scipy.stats.norm.logpdf(u, mean, std).sum(-1)
    np.testing.assert_allclose(L.log_prob(p, u), ref, rtol=1e-5, atol=1e-5)
    # log|d tanh/du| in its stable form
    uu = jnp.linspace(-5, 5, 11)[:, None]
    np.testing.assert_allclose(
        L.tanh_log_det_jacobian(uu),
        np.log(1 - np.tanh(np.asarray(uu, np.float64)) ** 2)[:, 0],
        atol=1e-5,
    )
    assert float(jnp.max(jnp.abs(L.kl(p, p)))) < 1e-6
    q = L.Gaussian(mean + 0.5, std * 1.5)
    assert float(jnp.min(L.kl(p, q))) > 0


def test_normalizer_update_matches_numpy():
    rng = np.random.default_rng(0)
    chunks = [
        rng.normal(loc=3.0, scale=s, size=(n, 4)) for n, s in ((17, 1.0), (5, 4.0), (40, 0.1))
    ]
    norm = networks.normalizer_init(4)
    for c in chunks:
        norm = networks.normalizer_update(norm, jnp.asarray(c, jnp.float32))
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(norm.mean, allx.mean(0), rtol=1e-4)
    np.testing.assert_allclose(norm.var, allx.var(0), rtol=1e-4)
    assert float(norm.count) == len(allx)


# --------------------------------------------------------------------------------------------
# Training on the pendulum: a population of 2 seeds vmapped as train.py does, one compiled chunk
# function shared by the tests below

LEARN_STEPS = 200_000
SEEDS = 2


@pytest.fixture(scope="module")
def setup(pendulum):
    agent = get_agent("ppo")
    cfg = agent.default_config("inverted_pendulum", "cpu")
    src = rollout.D0Source()
    init = jax.jit(jax.vmap(lambda k: agent.init(cfg, pendulum, src, k)))
    step = jax.jit(jax.vmap(lambda s: agent.train_chunk(cfg, pendulum, src, s)))
    return agent, cfg, src, init, step


def _keys(seed):
    return jnp.stack([jax.random.PRNGKey(seed + i) for i in range(SEEDS)])


def _seed(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


@pytest.fixture(scope="module")
def trained(setup):
    agent, cfg, _, init, step = setup
    state = init(_keys(1))
    history = []
    while int(agent.env_steps(cfg, _seed(state, 0))) < LEARN_STEPS:
        state, m = step(state)
        history.append(jax.device_get(m))
    return state, history


@pytest.fixture(scope="module")
def evaluate(pendulum):
    """Deterministic evaluation of exported PPO params (params are arguments: one compile)."""
    meta = ppo.export_meta(ppo.default_config("inverted_pendulum", "cpu"), pendulum, "ppo")
    act = checkpoint.act_fn(meta)
    ev = jax.jit(lambda p, n, k: rollout.evaluate(pendulum, lambda o: act(p, n, o), k, 16))
    return lambda parts: {
        k: float(v) for k, v in ev(parts.params, parts.normalizer, jax.random.PRNGKey(99)).items()
    }


@pytest.mark.slow
def test_population_seeds_differ(pendulum, setup, trained):
    agent, cfg, _, _, _ = setup
    state, _ = trained
    a, b = (agent.export(cfg, pendulum, _seed(state, i)).params for i in range(SEEDS))
    assert not np.allclose(a["params"]["Dense_0"]["kernel"], b["params"]["Dense_0"]["kernel"])


@pytest.mark.slow
def test_export_round_trip(tmp_path, pendulum, setup, trained):
    agent, cfg, _, _, _ = setup
    state = _seed(trained[0], 0)
    parts = agent.export(cfg, pendulum, state)
    assert parts.meta["kind"] == "tanh_gaussian" and parts.meta["critic_kind"] == "value"
    # every collected observation went into the normaliser
    assert float(parts.normalizer.count) == int(agent.env_steps(cfg, state)) >= LEARN_STEPS
    meta = dict(parts.meta, seed=1)
    path = checkpoint.save_policy(
        tmp_path / "p", checkpoint.Policy(meta, parts.params, parts.normalizer, parts.critic)
    )
    pol = checkpoint.load_policy(path)
    for a, b in zip(parts.normalizer, pol.normalizer, strict=True):
        np.testing.assert_array_equal(a, b)
    obs = jax.random.normal(jax.random.PRNGKey(0), (7, pendulum.obs_size)) * 2.0
    nets = ppo.make_nets(cfg, pendulum.action_size)
    x = networks.normalize(state.normalizer, obs)
    mine = jnp.tanh(ppo.policy_dist(cfg, nets, state.learner.params["policy"], x).mean)
    act = checkpoint.act_fn(pol.meta)(pol.params, pol.normalizer, obs)
    np.testing.assert_allclose(act, mine, atol=1e-6)
    v_loaded = checkpoint.value_fn(pol.meta)(pol.params, pol.critic, pol.normalizer, obs)
    np.testing.assert_allclose(v_loaded, agent.value_fn(cfg, state)(obs), atol=1e-5)


@pytest.mark.slow
def test_learns_inverted_pendulum(pendulum, setup, trained, evaluate):
    agent, cfg, _, _, _ = setup
    state, history = trained
    rand = random_policy(pendulum.action_size)
    rand_ret = float(
        jax.jit(lambda k: rollout.evaluate(pendulum, lambda o: rand(o, k), k, 16))(
            jax.random.PRNGKey(0)
        )["eval_return"]
    )
    rets = [
        evaluate(agent.export(cfg, pendulum, _seed(state, i)))["eval_return"] for i in range(SEEDS)
    ]
    # The late training return is read over enough trailing chunks that every env ended an
    # episode in them (one episode is at most episode_length steps): once the pole stays up, the
    # envs truncate in step at every 1,000th step and a single chunk (160 steps) may end none.
    tail = -(-pendulum.episode_length * cfg.num_envs // cfg.steps_per_chunk)

    def ep(ms):  # mean training return over the episodes that ended in chunks `ms`
        return sum(m["return_sum"] for m in ms) / np.maximum(sum(m["episodes"] for m in ms), 1)

    late = history[-tail:]
    first, last = ep(history[:1]), ep(late)
    assert np.all(sum(m["episodes"] for m in late) >= cfg.num_envs)
    print(f"random {rand_ret:.1f}; trained {rets}; training return {first} -> {last}")
    assert rand_ret < 20
    for r in rets:  # every seed clearly above random, and on average near the maximum
        assert r > 10 * rand_ret
    assert np.mean(rets) > 300
    assert np.all(last > 2 * first)


@pytest.mark.slow
@pytest.mark.parametrize("lean", [False, True])
def test_resume_equals_uninterrupted(tmp_path, setup, lean):
    agent, cfg, _, init, step = setup
    s0 = init(_keys(2))
    straight, _ = step(step(s0)[0])
    s1, _ = step(s0)
    # through train.py's payload (orbax refuses MJX's zero-size leaves; they come back as zeros;
    # lean: the envs' derived physics and d0 bank too, which the next chunk recomputes)
    from relayjax import train

    ckpt = checkpoint.TrainCheckpointer(tmp_path / "ckpt")
    ckpt.save(1, train.checkpoint_payload(s1, True, lean), {"config": "ppo"})
    ckpt.close()
    template = train.checkpoint_payload(s0, True, lean)
    payload, info = checkpoint.TrainCheckpointer(tmp_path / "ckpt").restore(template)
    assert info == {"config": "ppo"}
    restored = train.from_payload(s0, payload, None)
    resumed, _ = step(restored)
    leaves_a, tree_a = jax.tree.flatten(straight)
    leaves_b, tree_b = jax.tree.flatten(resumed)
    assert tree_a == tree_b
    for a, b in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(a, b)


def test_bad_config_names_the_value():
    cfg = ppo.default_config("hopper", "tiny")
    with pytest.raises(ValueError, match="multiple of num_envs"):
        ppo.validate(replace_config(cfg, {"num_envs": 3}))
    with pytest.raises(ValueError, match="discount"):
        ppo.validate(replace_config(cfg, {"discount": 1.5}))
    with pytest.raises(ValueError, match="unknown preset"):
        ppo.default_config("hopper", "huge")
    with pytest.raises(ValueError, match="unknown env"):
        ppo.default_config("cheetah")
