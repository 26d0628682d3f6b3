"""SAC: the update math on hand-made batches, bootstrapping, and learning inverted_pendulum."""

import dataclasses
import functools
import math
import re
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from offpolicy_helpers import assert_learned

from relayjax import checkpoint, resets
from relayjax.agents import offpolicy, sac
from relayjax.replay import Batch

OBS, ACT, B = 3, 2, 6
CFG = dataclasses.replace(
    sac.AGENT.default_config("inverted_pendulum", "tiny"),
    hidden=(8, 8),
    gamma=0.9,
    polyak=0.8,
    reward_scale=2.0,
    actor_lr=1e-3,
    critic_lr=2e-3,
    alpha=0.5,
    alpha_lr=3e-3,
    learn_alpha=True,
)


def _batch(key, terminated=None) -> Batch:
    ks = jax.random.split(key, 5)
    return Batch(
        obs=jax.random.normal(ks[0], (B, OBS)),
        action=jax.random.uniform(ks[1], (B, ACT), minval=-1, maxval=1),
        reward=jax.random.normal(ks[2], (B,)),
        next_obs=jax.random.normal(ks[3], (B, OBS)),
        terminated=jax.random.bernoulli(ks[4], 0.5, (B,)) if terminated is None else terminated,
    )


@functools.cache
def _learner(cfg=CFG):
    return jax.jit(partial(sac.SACLearnerFns().init_learner, cfg, OBS, ACT))(jax.random.PRNGKey(1))


# shared by the tests below, so each shape compiles once
_STEP = jax.jit(partial(sac.update_step, CFG))


def _adam_first_step(p, g, lr):
    # Adam's first step from zero moments is -lr * g / (|g| + eps) (bias correction cancels)
    return jax.tree.map(lambda x, d: x - lr * d / (jnp.abs(d) + 1e-8), p, g)


def _close(a, b, atol=1e-6):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=atol)


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    key = jax.random.PRNGKey(0)
    out = jax.random.normal(key, (50, 2 * ACT)) * jnp.array([1.0, 1.0, 0.5, 0.5])
    eps = jax.random.normal(jax.random.PRNGKey(1), (50, ACT))
    a, logp = sac.tanh_gaussian(out, ACT, eps)
    mean, log_std = np.asarray(out[:, :ACT], np.float64), np.asarray(out[:, ACT:], np.float64)
    u = mean + np.exp(log_std) * np.asarray(eps, np.float64)
    normal = -0.5 * ((u - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    want = np.sum(normal - np.log(1 - np.tanh(u) ** 2), -1)
    np.testing.assert_allclose(logp, want, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(a, np.tanh(u), atol=1e-6)
    # log-std is clipped to [-20, 2]: a huge log-std behaves as 2
    big = out.at[:, ACT:].set(50.0)
    capped = out.at[:, ACT:].set(2.0)
    np.testing.assert_allclose(
        sac.tanh_gaussian(big, ACT, eps)[1], sac.tanh_gaussian(capped, ACT, eps)[1]
    )


def test_soft_target_termination_stops_bootstrap_truncation_does_not():
    reward = jnp.array([1.0, 1.0, 1.0])
    terminated = jnp.array([True, False, False])  # a termination, a truncation, a plain step
    next_q = jnp.array([[5.0, 3.0], [5.0, 3.0], [-1.0, 4.0]])
    next_logp = jnp.array([0.5, 0.5, -2.0])
    got = sac.soft_target(reward, terminated, next_q, next_logp, 0.2, 0.9, reward_scale=2.0)
    # 2 * r + 0.9 * (1 - term) * (min q - 0.2 logp)
    np.testing.assert_allclose(got, [2.0, 2.0 + 0.9 * (3.0 - 0.1), 2.0 + 0.9 * (-1.0 + 0.4)])


def test_replay_rows_keep_termination_not_done():
    # a truncated step must be stored as not terminated, with the true next observation
    tr = resets.Transition(
        obs=jnp.zeros((2, OBS)),
        action=jnp.zeros((2, ACT)),
        reward=jnp.ones((2,)),
        next_obs=jnp.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]),
        terminated=jnp.array([False, True]),
        truncated=jnp.array([True, False]),
        ep_return=jnp.zeros((2,)),
        ep_length=jnp.zeros((2,), jnp.int32),
        from_pool=jnp.zeros((2,), bool),
        t=jnp.zeros((2,), jnp.int32),
    )
    rows = offpolicy.transition_rows(tr)
    np.testing.assert_array_equal(rows.terminated, [False, True])
    np.testing.assert_array_equal(rows.next_obs, tr.next_obs)


def _reference_update(lr0, batch, eps_next, eps_pi):
    """One SAC update written out from the formulas (Spinning Up's order), for CFG."""
    actor = offpolicy.actor_network("tanh_gaussian", CFG, ACT)
    critic = offpolicy.critic_network(CFG)
    alpha = 0.5  # the temperature before this update is the one used in the losses
    # critic: bootstrap through the *target* critic at a' ~ pi(s')
    a2, logp2 = sac.tanh_gaussian(actor.apply(lr0.actor, batch.next_obs), ACT, eps_next)
    q2 = critic.apply(lr0.target_critic, batch.next_obs, a2)
    y = 2.0 * batch.reward + 0.9 * (1.0 - batch.terminated) * (jnp.min(q2, -1) - alpha * logp2)

    def lq(p):
        q = critic.apply(p, batch.obs, batch.action)
        return jnp.mean((q[:, 0] - y) ** 2) + jnp.mean((q[:, 1] - y) ** 2)

    critic_new = _adam_first_step(lr0.critic, jax.grad(lq)(lr0.critic), 2e-3)

    # policy: against the *updated* critic
    def lpi(p):
        a, logp = sac.tanh_gaussian(actor.apply(p, batch.obs), ACT, eps_pi)
        return jnp.mean(alpha * logp - jnp.min(critic.apply(critic_new, batch.obs, a), -1))

    actor_new = _adam_first_step(lr0.actor, jax.grad(lpi)(lr0.actor), 1e-3)
    _, logp = sac.tanh_gaussian(actor.apply(lr0.actor, batch.obs), ACT, eps_pi)
    # temperature: d/d(log a) of mean(-a (logp + H)), H = -A
    g_alpha = -alpha * jnp.mean(logp - ACT)
    la_new = math.log(0.5) - 3e-3 * jnp.sign(g_alpha)
    target_new = jax.tree.map(lambda t, c: 0.8 * t + 0.2 * c, lr0.critic, critic_new)
    return critic_new, actor_new, la_new, target_new, lq(lr0.critic)


def test_update_step_matches_a_hand_written_reference():
    lr0 = _learner()
    batch = _batch(jax.random.PRNGKey(2))
    eps_next = jax.random.normal(jax.random.PRNGKey(3), (B, ACT))
    eps_pi = jax.random.normal(jax.random.PRNGKey(4), (B, ACT))
    new, m = _STEP(lr0, batch, eps_next, eps_pi)
    critic, actor, log_alpha, target, loss = jax.jit(_reference_update)(
        lr0, batch, eps_next, eps_pi
    )
    _close(new.critic, critic)
    _close(new.actor, actor)
    np.testing.assert_allclose(new.log_alpha, log_alpha, rtol=1e-6)
    _close(new.target_critic, target)
    np.testing.assert_allclose(m["critic_loss"], loss, rtol=1e-5)
    np.testing.assert_allclose(m["alpha"], 0.5, rtol=1e-6)


def test_fixed_temperature_stays_fixed():
    cfg = dataclasses.replace(CFG, learn_alpha=False, alpha=0.2)
    lr0 = _learner(cfg)
    eps = jnp.ones((B, ACT))
    new, _ = jax.jit(partial(sac.update_step, cfg))(lr0, _batch(jax.random.PRNGKey(0)), eps, eps)
    np.testing.assert_allclose(jnp.exp(new.log_alpha), 0.2, rtol=1e-6)


@pytest.mark.parametrize("terminated", [True, False])
def test_next_obs_matters_exactly_when_not_terminated(terminated):
    lr0 = _learner()
    base = _batch(jax.random.PRNGKey(5), terminated=jnp.full((B,), terminated))
    other = base._replace(next_obs=base.next_obs + 3.0)
    eps = jax.random.normal(jax.random.PRNGKey(6), (B, ACT))
    a, _ = _STEP(lr0, base, eps, eps)
    b, _ = _STEP(lr0, other, eps, eps)
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    diff = max(float(jnp.max(jnp.abs(x - y))) for x, y in pairs)
    if terminated:
        assert diff == 0.0  # a termination ignores s' entirely
    else:
        assert diff > 1e-6  # a truncation bootstraps from s'


def test_many_updates_scan_equals_single_steps():
    lr0 = _learner()
    batches = jax.tree.map(
        lambda *x: jnp.stack(x), *[_batch(jax.random.PRNGKey(i)) for i in range(3)]
    )
    key = jax.random.PRNGKey(9)
    update = jax.jit(partial(sac.SACLearnerFns().update, CFG))
    got, _ = update(lr0, batches, key, jnp.zeros((), jnp.int32))
    eps = jax.random.normal(key, (3, 2, B, ACT))
    want = lr0
    for i in range(3):
        want, _ = _STEP(want, jax.tree.map(lambda x, i=i: x[i], batches), *eps[i])
    _close(got, want, atol=1e-5)


def test_bad_config_values_are_named():
    with pytest.raises(ValueError, match="batch_size"):
        sac.AGENT.check(dataclasses.replace(CFG, batch_size=0))
    with pytest.raises(ValueError, match="alpha"):
        sac.AGENT.check(dataclasses.replace(CFG, alpha=-1.0))
    with pytest.raises(ValueError, match="activation"):
        sac.AGENT.check(dataclasses.replace(CFG, activation="sigmoidish"))
    with pytest.raises(ValueError, match="preset"):
        sac.AGENT.default_config("hopper", "huge")


# --------------------------------------------------------------------------------------------
# Learning (the whole loop through relayjax.train, 2 seeds in one program)


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    from relayjax.train import train

    # The tiny preset, but 20k steps, not its 12k: at 12k one of six seeds (0-5) was still
    # below 5x its untrained return, and seed 0 was too under jax 0.11; at 20k all six learned.
    out = tmp_path_factory.mktemp("sac") / "run"
    return train(
        "inverted_pendulum",
        "sac",
        seeds=2,
        steps=20_000,
        out=out,
        preset="tiny",
        evals=2,
        eval_steps=200,
        progress=False,
        tensorboard=False,
    )


@pytest.mark.slow
def test_sac_learns_inverted_pendulum(sac_run):
    assert_learned(sac_run, sac.AGENT.default_config("inverted_pendulum", "tiny").random_steps)


@pytest.mark.slow
def test_population_seeds_are_different_agents(sac_run):
    p0, p1 = (checkpoint.load_policy(sac_run / "policies" / f"sac_s{s}.policy") for s in (0, 1))
    assert (p0.meta["seed"], p1.meta["seed"]) == (0, 1)
    pairs = zip(jax.tree.leaves(p0.params), jax.tree.leaves(p1.params), strict=True)
    d = [float(jnp.max(jnp.abs(a - b))) for a, b in pairs]
    assert min(d) > 0.0  # every parameter array differs
    act = checkpoint.act_fn(p0.meta)
    obs = jax.random.normal(jax.random.PRNGKey(0), (8, p0.meta["obs_size"]))
    assert not np.allclose(act(p0.params, p0.normalizer, obs), act(p1.params, p1.normalizer, obs))


def test_paper_preset_is_spinning_up_point_by_point():
    """The 'paper' preset is Spinning Up's SAC (the authors' base), number by number."""
    cfg = sac.AGENT.default_config("walker2d", "paper")
    spinning_up = {
        "num_envs": 1,
        "updates_per_step": 1,
        "batch_size": 100,
        "actor_lr": 1e-3,
        "critic_lr": 1e-3,
        "gamma": 0.99,
        "polyak": 0.995,
        "buffer_size": 1_000_000,
        "random_steps": 10_000,
        "learning_starts": 1000,
        "hidden": (256, 256),
        "activation": "relu",
        "normalize_obs": False,
        "learn_alpha": False,
        "alpha": 0.2,
        "total_steps": 3_000_000,
    }
    assert {k: getattr(cfg, k) for k in spinning_up} == spinning_up


@pytest.mark.slow
def test_a_one_env_chunk_writes_the_replay_in_place():
    """With one env per seed (the paper preset) the chunk's program must not copy the replay
    buffer: XLA used to copy it every iteration (replay.Staged says why), which made a 1M-row
    buffer about 3x slower per iteration than a 10k-row one. An odd capacity makes the buffer's
    arrays the only ones of that length."""
    from relayjax.train.population import build_population
    from relayjax.train.spec import make_spec

    cap = 54_321
    spec = make_spec(
        "inverted_pendulum",
        "sac",
        preset="paper",
        overrides={"buffer_size": cap, "chunk_iters": 10, "hidden": (8, 8)},
    )
    pop = build_population(spec)
    text = pop.chunk.lower(pop.init(pop.keys)).compile().as_text()
    buffer_copies = re.findall(rf"\[1,{cap}[,\]][^=]*\}} copy\(", text)
    assert len(re.findall(rf"\[1,{cap}[,\]]", text)) > 0  # the pattern sees the buffer at all
    assert buffer_copies == []
