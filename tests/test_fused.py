"""The fused off-policy update (relayjax.agents.fused) against the plain one: the same math.

Tolerance: after 3 update calls of 4 updates each from identical init, batches and noise, every
parameter, optimiser moment and metric agrees to rtol 1e-5, atol 1e-6 (float32 rounding: a
batched or wider matmul may sum in another order; Adam then carries that rounding on).
"""

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from relayjax import networks
from relayjax.agents import fused, offpolicy, sac, td3
from relayjax.replay import Batch

OBS, ACT, B, U = 5, 3, 16, 4
PLAIN = {"ensemble_critic": False, "fused_optimizer": False, "fused_actor_pass": False}
LEVERS = {
    "all": {},
    "ensemble": {"fused_optimizer": False, "fused_actor_pass": False},
    "optimizer": {"ensemble_critic": False, "fused_actor_pass": False},
    "actor_pass": {"ensemble_critic": False, "fused_optimizer": False},
}


def _close(a, b, rtol=1e-5, atol=1e-6):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


def _batches(key, lead=(), u=U):
    ks = jax.random.split(key, 5)
    shape = lead + (u, B)
    return Batch(
        obs=jax.random.normal(ks[0], shape + (OBS,)),
        action=jax.random.uniform(ks[1], shape + (ACT,), minval=-1, maxval=1),
        reward=jax.random.normal(ks[2], shape),
        next_obs=jax.random.normal(ks[3], shape + (OBS,)),
        terminated=jax.random.bernoulli(ks[4], 0.3, shape),
    )


def _run(agent, cfg, learner, calls=3):
    update = jax.jit(partial(agent.learner.update, cfg))
    u, metrics = cfg.updates_per_step, None
    for i in range(calls):
        key, steps = jax.random.PRNGKey(20 + i), jnp.asarray(u * i, jnp.int32)
        batches = _batches(jax.random.PRNGKey(10 + i), u=u)
        learner, metrics = update(learner, batches, key, steps)
    return learner, metrics


def _cfg(agent, **kw):
    base = agent.default_config("hopper", "tiny")
    kw = {"updates_per_step": U, **kw}
    return dataclasses.replace(base, hidden=(16, 16), polyak=0.8, critic_lr=2e-3, **kw)


def test_ensemble_q_is_twin_q_on_stacked_params():
    critic = networks.critic_network("twin_q", (8, 8), "tanh")
    obs, act = jnp.ones((4, OBS)) * 0.3, jnp.linspace(-1, 1, 4 * ACT).reshape(4, ACT)
    params = critic.init(jax.random.PRNGKey(0), obs, act)
    stacked = fused.stack_heads(params)
    _close(fused.ensemble_q(stacked, obs, act, "tanh"), critic.apply(params, obs, act))
    _close(fused.unstack_heads(stacked), params, rtol=0, atol=0)


def test_flat_adam_is_optax_adam_per_network():
    trees = [{"w": jnp.ones((3, 2)), "b": jnp.zeros((2,))}, jnp.asarray(0.5)]
    lrs = [1e-2, 3e-3]
    states = [optax.adam(lr).init(t) for t, lr in zip(trees, lrs, strict=True)]
    # network 1 has taken fewer steps: each keeps its own count and bias correction
    states[1] = (states[1][0]._replace(count=jnp.asarray(3, jnp.int32)), *states[1][1:])
    flat_p, flat_s = fused.ravel_all(trees), fused.adam_to_flat(states)
    sizes = [fused.tree_size(t) for t in trees]
    for i in range(3):
        grads = jax.tree.map(lambda x, i=i: jnp.sin(x + 1.0 + i), trees)
        new = []
        for g, p, s, lr in zip(grads, trees, states, lrs, strict=True):
            upd, s = optax.adam(lr).update(g, s, p)
            new.append((optax.apply_updates(p, upd), s))
        trees, states = [n[0] for n in new], [n[1] for n in new]
        flat_p, flat_s = fused.flat_adam_step(fused.ravel_all(grads), flat_p, flat_s, sizes, lrs)
    _close(fused.unravel_all(flat_p, [fused.shapes(t) for t in trees]), trees)
    _close(fused.adam_from_flat(flat_s, states), tuple(states))


@pytest.mark.parametrize("learn_alpha,levers", [(True, k) for k in LEVERS] + [(False, "all")])
def test_sac_fused_update_equals_plain(learn_alpha, levers):
    plain = _cfg(sac.AGENT, learn_alpha=learn_alpha, alpha_lr=3e-3, **PLAIN)
    cfg = dataclasses.replace(plain, **{**dict.fromkeys(PLAIN, True), **LEVERS[levers]})
    assert offpolicy.fused_update(cfg) and not offpolicy.fused_update(plain)
    lr0 = sac.SACLearnerFns().init_learner(plain, OBS, ACT, jax.random.PRNGKey(1))
    want, m_want = _run(sac.AGENT, plain, lr0)
    got, m_got = _run(sac.AGENT, cfg, lr0)
    _close(got, want)
    _close(m_got, m_want)
    if not learn_alpha:
        np.testing.assert_array_equal(got.log_alpha, lr0.log_alpha)


@pytest.mark.parametrize("updates,delay", [(4, 2), (3, 2)])  # grouped, and the cond path
@pytest.mark.parametrize("levers", ["all", "ensemble", "optimizer"])
def test_td3_fused_update_equals_plain(updates, delay, levers):
    plain = _cfg(td3.AGENT, updates_per_step=updates, policy_delay=delay, **PLAIN)
    cfg = dataclasses.replace(plain, **{**dict.fromkeys(PLAIN, True), **LEVERS[levers]})
    lr0 = td3.TD3LearnerFns().init_learner(plain, OBS, ACT, jax.random.PRNGKey(1))
    want, m_want = _run(td3.AGENT, plain, lr0)
    got, m_got = _run(td3.AGENT, cfg, lr0)
    _close(got, want)
    _close(m_got, m_want)


def test_population_of_fused_updates_equals_per_seed_runs():
    cfg = _cfg(sac.AGENT)
    plain = dataclasses.replace(cfg, **PLAIN)
    fns, seeds = sac.SACLearnerFns(), 3
    keys = jax.random.split(jax.random.PRNGKey(3), seeds)
    learners = jax.vmap(lambda k: fns.init_learner(cfg, OBS, ACT, k))(keys)
    batches = _batches(jax.random.PRNGKey(4), (seeds,))
    upd_keys = jax.random.split(jax.random.PRNGKey(5), seeds)
    steps = jnp.zeros((seeds,), jnp.int32)
    pop = jax.jit(jax.vmap(partial(fns.update, cfg)))(learners, batches, upd_keys, steps)
    one = jax.jit(partial(fns.update, plain))
    for s in range(seeds):
        pick = partial(jax.tree.map, lambda x, s=s: x[s])
        _close(pick(pop), one(pick(learners), pick(batches), upd_keys[s], steps[s]))


def test_matmul_precision_reaches_the_update_and_bad_names_are_refused():
    cfg = _cfg(sac.AGENT, matmul_precision="highest")
    lr0 = sac.SACLearnerFns().init_learner(cfg, OBS, ACT, jax.random.PRNGKey(1))
    args = (lr0, _batches(jax.random.PRNGKey(0)), jax.random.PRNGKey(1), jnp.zeros((), jnp.int32))

    def text(c):
        return jax.jit(partial(sac.SACLearnerFns().update, c)).lower(*args).as_text()

    assert "HIGHEST" in text(cfg)
    assert "HIGHEST" not in text(dataclasses.replace(cfg, matmul_precision="default"))
    with pytest.raises(ValueError, match="matmul_precision"):
        sac.AGENT.check(dataclasses.replace(cfg, matmul_precision="fp8"))
