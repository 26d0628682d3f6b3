"""TD3: target smoothing, clipped double Q, delayed policy updates, bootstrapping, learning."""

import dataclasses
import functools
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from offpolicy_helpers import assert_learned

from relayjax import networks
from relayjax.agents import offpolicy, td3
from relayjax.replay import Batch

OBS, ACT, B = 3, 2, 6
CFG = dataclasses.replace(
    td3.AGENT.default_config("inverted_pendulum", "tiny"),
    hidden=(8, 8),
    gamma=0.9,
    polyak=0.8,
    reward_scale=2.0,
    actor_lr=1e-3,
    critic_lr=2e-3,
    target_noise=0.3,
    noise_clip=0.4,
    policy_delay=2,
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
def _learner():
    return jax.jit(partial(td3.TD3LearnerFns().init_learner, CFG, OBS, ACT))(jax.random.PRNGKey(1))


# shared by the tests below, so each shape compiles once
_CRITIC = jax.jit(partial(td3.critic_step, CFG))
_ACTOR = jax.jit(partial(td3.actor_step, CFG, action_size=ACT))


@jax.jit
def _perturbed(lr, key):
    # make the target networks differ from the online ones, so using the wrong one shows
    leaves, tree = jax.tree.flatten(lr)
    keys = jax.random.split(key, len(leaves))
    noisy = [x + 0.1 * jax.random.normal(k, x.shape) if x.dtype == jnp.float32 else x
             for x, k in zip(leaves, keys, strict=True)]  # fmt: skip
    noisy = jax.tree.unflatten(tree, noisy)
    return lr._replace(target_actor=noisy.target_actor, target_critic=noisy.target_critic)


def _adam_first_step(p, g, lr):
    return jax.tree.map(lambda x, d: x - lr * d / (jnp.abs(d) + 1e-8), p, g)


def _close(a, b, atol=1e-6):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=atol)


def _same(a, b) -> bool:
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    return all(bool(jnp.all(x == y)) for x, y in pairs)


def test_smoothed_action_clips_noise_then_action():
    target_out = jnp.array([[0.0, 10.0], [-10.0, 0.0]])  # tanh: [0, ~1], [~-1, 0]
    noise = jnp.array([[3.0, 1.0], [-1.0, -0.5]])
    got = td3.smoothed_action(target_out, noise, target_noise=0.2, noise_clip=0.5)
    # noise * 0.2 = [0.6 -> 0.5, 0.2], [-0.2, -0.1]; then the action is clipped to [-1, 1]
    np.testing.assert_allclose(got, [[0.5, 1.0], [-1.0, -0.1]], atol=1e-6)


def test_td3_target_clipped_double_q_and_termination():
    reward = jnp.array([1.0, 1.0])
    terminated = jnp.array([True, False])  # a termination and a truncation
    next_q = jnp.array([[4.0, 2.0], [4.0, 2.0]])
    got = td3.td3_target(reward, terminated, next_q, gamma=0.5, reward_scale=3.0)
    np.testing.assert_allclose(got, [3.0, 3.0 + 0.5 * 2.0])


def _reference_critic(lr0, batch, noise):
    actor = offpolicy.actor_network("deterministic", CFG, ACT)
    critic = offpolicy.critic_network(CFG)
    eps = jnp.clip(0.3 * noise, -0.4, 0.4)
    a2 = jnp.clip(jnp.tanh(actor.apply(lr0.target_actor, batch.next_obs)) + eps, -1.0, 1.0)
    q2 = critic.apply(lr0.target_critic, batch.next_obs, a2)
    y = 2.0 * batch.reward + 0.9 * (1.0 - batch.terminated) * jnp.minimum(q2[:, 0], q2[:, 1])

    def lq(p):
        q = critic.apply(p, batch.obs, batch.action)
        return jnp.mean((q[:, 0] - y) ** 2) + jnp.mean((q[:, 1] - y) ** 2)

    return _adam_first_step(lr0.critic, jax.grad(lq)(lr0.critic), 2e-3)


def _reference_actor(lr0, batch):
    actor = offpolicy.actor_network("deterministic", CFG, ACT)
    critic = offpolicy.critic_network(CFG)

    def lpi(p):  # maximise the FIRST head only
        a = networks.deterministic_action(actor.apply(p, batch.obs), ACT)
        return -jnp.mean(critic.apply(lr0.critic, batch.obs, a)[:, 0])

    actor_new = _adam_first_step(lr0.actor, jax.grad(lpi)(lr0.actor), 1e-3)
    polyak = lambda t, o: jax.tree.map(lambda x, y: 0.8 * x + 0.2 * y, t, o)  # noqa: E731
    return actor_new, polyak(lr0.target_actor, actor_new), polyak(lr0.target_critic, lr0.critic)


def test_critic_and_actor_steps_match_hand_written_references():
    lr0 = _perturbed(_learner(), jax.random.PRNGKey(7))
    batch = _batch(jax.random.PRNGKey(2))
    noise = jax.random.normal(jax.random.PRNGKey(3), (B, ACT)) * 3.0  # some beyond the clip
    new, _ = _CRITIC(lr0, batch, noise)
    _close(new.critic, jax.jit(_reference_critic)(lr0, batch, noise))
    assert _same(new.actor, lr0.actor) and _same(new.target_critic, lr0.target_critic)

    new2, _ = _ACTOR(lr0, batch)
    actor, target_actor, target_critic = jax.jit(_reference_actor)(lr0, batch)
    _close(new2.actor, actor)
    _close(new2.target_actor, target_actor)
    _close(new2.target_critic, target_critic)
    assert _same(new2.critic, lr0.critic)


@pytest.mark.parametrize("terminated", [True, False])
def test_next_obs_matters_exactly_when_not_terminated(terminated):
    lr0 = _perturbed(_learner(), jax.random.PRNGKey(8))
    base = _batch(jax.random.PRNGKey(5), terminated=jnp.full((B,), terminated))
    other = base._replace(next_obs=base.next_obs + 3.0)
    noise = jax.random.normal(jax.random.PRNGKey(6), (B, ACT))
    a, _ = _CRITIC(lr0, base, noise)
    b, _ = _CRITIC(lr0, other, noise)
    assert _same(a.critic, b.critic) == terminated


def test_delayed_policy_updates_grouped_and_cond_paths_agree():
    lr0 = _perturbed(_learner(), jax.random.PRNGKey(9))
    batches = jax.tree.map(
        lambda *x: jnp.stack(x), *[_batch(jax.random.PRNGKey(i)) for i in range(4)]
    )
    noise = jax.random.normal(jax.random.PRNGKey(10), (4, B, ACT))
    run = jax.jit(partial(td3.run_updates, CFG), static_argnames="grouped")
    zero = jnp.zeros((), jnp.int32)
    grouped, mg = run(lr0, batches, noise, zero, grouped=True)
    cond, mc = run(lr0, batches, noise, zero, grouped=False)
    _close(grouped, cond, atol=1e-6)
    np.testing.assert_allclose(mg["actor_loss"], mc["actor_loss"], rtol=1e-5)

    # the schedule by hand: critic, critic + actor, critic, critic + actor
    want = lr0
    for i in range(4):
        one = jax.tree.map(lambda x, i=i: x[i], batches)
        want, _ = _CRITIC(want, one, noise[i])
        if i % 2 == 1:
            want, _ = _ACTOR(want, one)
    _close(grouped, want, atol=1e-6)

    # across vectorised steps the cond path keeps the global schedule: after one update the
    # policy has not moved; after a second (grad_steps = 1) it has
    one = jax.tree.map(lambda x: x[:1], batches)
    first, _ = run(lr0, one, noise[:1], zero, grouped=False)
    assert _same(first.actor, lr0.actor) and _same(first.target_critic, lr0.target_critic)
    second, _ = run(first, one, noise[:1], zero + 1, grouped=False)
    assert not _same(second.actor, first.actor)


def test_exploration_noise_and_bounds():
    lr0 = _learner()
    obs = jax.random.normal(jax.random.PRNGKey(0), (1000, OBS))
    cfg = dataclasses.replace(CFG, act_noise=0.3)
    a = td3.TD3LearnerFns().explore(cfg, lr0, obs, jax.random.PRNGKey(1), ACT)
    mu = networks.deterministic_action(
        offpolicy.actor_network("deterministic", CFG, ACT).apply(lr0.actor, obs), ACT
    )
    assert float(jnp.max(jnp.abs(a))) <= 1.0
    inside = jnp.abs(a) < 1.0  # unclipped entries: a - mu ~ N(0, 0.3^2)
    np.testing.assert_allclose(jnp.std((a - mu)[inside]), 0.3, rtol=0.1)


def test_bad_td3_config_values_are_named():
    with pytest.raises(ValueError, match="policy_delay"):
        td3.AGENT.check(dataclasses.replace(CFG, policy_delay=0))
    with pytest.raises(ValueError, match="target_noise"):
        td3.AGENT.check(dataclasses.replace(CFG, target_noise=-0.1))


# --------------------------------------------------------------------------------------------
# Learning (the whole loop through relayjax.train, 2 seeds in one program)


@pytest.mark.slow
def test_td3_learns_inverted_pendulum(tmp_path):
    from relayjax.train import train

    run = train(
        "inverted_pendulum",
        "td3",
        seeds=2,
        steps=16_000,
        out=tmp_path / "run",
        preset="tiny",
        # a deterministic policy needs more updates per env step here than SAC: UTD 2, not 0.5
        overrides={"updates_per_step": 16},
        evals=2,
        eval_steps=200,
        progress=False,
        tensorboard=False,
    )
    assert_learned(run, td3.AGENT.default_config("inverted_pendulum", "tiny").random_steps)
