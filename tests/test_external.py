"""Relay evaluation of agents relayjax did not train (relayjax.external), against plain brax
loops written here, and the neutral state file (relayjax.statefile) written by plain brax
stepping."""

from __future__ import annotations

import csv
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen

from relayjax import checkpoint, evaluate, external, relay, relay_matrix, statefile

L = 40  # steps after take-over: long enough for a weak pendulum policy to fail on some states


def device_put_replicated(x, devices):
    """jax.device_put_replicated (gone in jax 0.10), which brax's trainers still call."""
    return jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)


@pytest.fixture(scope="module")
def plain(pendulum):
    """States of plain brax stepping (brax's own reset / step, random actions), the brax states
    themselves (for the plain loops) and a neutral state file of them."""
    benv = pendulum.brax_env
    keys = jax.random.split(jax.random.PRNGKey(3), 24)
    state = jax.jit(jax.vmap(benv.reset))(keys)
    step = jax.jit(jax.vmap(benv.step))
    kept = []
    for i in range(1, 9):
        a = jax.random.uniform(jax.random.PRNGKey(100 + i), (24, 1), minval=-1.0, maxval=1.0)
        state = step(state, a)
        if i in (3, 8):
            up = state.done == 0
            kept.append((jax.tree.map(lambda x, up=up: x[up], state), i))
    states = jax.tree.map(lambda *x: jnp.concatenate(x), *[s for s, _ in kept])
    t = np.concatenate([np.full(len(s.done), i, np.int32) for s, i in kept])
    return states, t


def neutral_file(path, states, t, env="inverted_pendulum", **drop):
    ps = states.pipeline_state
    fields = dict(
        qpos=ps.qpos,
        qvel=ps.qvel,
        ctrl=ps.ctrl,
        obs=states.obs,
        t=t,
        qacc_warmstart=ps.qacc_warmstart,
        xpos=ps.x.pos,
        xquat=ps.x.rot,
    )
    return statefile.save(path, env, **{k: v for k, v in fields.items() if k not in drop})


def plain_failures(benv, states, act):
    """[N] bool: a plain brax loop from the brax states, `act(obs)` per env, failed = any done
    within L steps (actions clipped to [-1, 1], as relay evaluation's env does)."""

    def run(state):
        def body(carry, _):
            s, failed = carry
            s = benv.step(s, jnp.clip(act(s.obs), -1.0, 1.0))
            return (s, failed | (s.done > 0)), None

        return jax.lax.scan(body, (state, jnp.array(False)), None, L)[0][1]

    return np.asarray(jax.jit(jax.vmap(run))(states))


def brax_trained(train, env, **kw):
    """(make_policy, params) of a brax trainer run on the env, with the shim it needs."""
    with pytest.MonkeyPatch.context() as mp:
        if not hasattr(jax, "device_put_replicated"):
            mp.setattr(jax, "device_put_replicated", device_put_replicated, raising=False)
        make_policy, params, _ = train(environment=env.brax_env, seed=0, **kw)
    return make_policy, params


@pytest.fixture(scope="module")
def brax_ppo(pendulum):
    """brax PPO trained a few thousand steps on inverted_pendulum: (make_policy, params)."""
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    factory = functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=(16, 16),
        value_hidden_layer_sizes=(16, 16),
    )
    return brax_trained(
        ppo.train, pendulum, num_timesteps=4000, episode_length=100, num_envs=8, batch_size=8,
        num_minibatches=4, unroll_length=10, num_updates_per_batch=2,
        normalize_observations=True, num_evals=0, network_factory=factory,
    )  # fmt: skip


@pytest.fixture(scope="module")
def brax_sac(pendulum):
    """brax SAC trained a couple of thousand steps on inverted_pendulum: (make_policy, params)."""
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac

    factory = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=(16, 16))
    # num_evals=1: SAC's trainer evaluates once at its end, on one env
    return brax_trained(
        sac.train, pendulum, num_timesteps=2000, episode_length=100, num_envs=8,
        num_eval_envs=1, batch_size=32, min_replay_size=64, normalize_observations=True,
        num_evals=1, network_factory=factory,
    )  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["brax-ppo", "brax-sac"])
def test_brax_relay_equals_plain_brax_loop(pendulum, plain, kind, request, tmp_path):
    from brax.io import model

    states, t = plain
    make_policy, params = request.getfixturevalue(kind.replace("-", "_"))
    snaps = statefile.load(neutral_file(tmp_path / "s.npz", states, t), pendulum)
    model.save_params(str(tmp_path / "params.pkl"), params)
    agents = [
        external.brax_agent(make_policy, params, pendulum, name="fn"),
        external.load_brax(kind, tmp_path / "params.pkl", pendulum),
    ]
    # rebuilt from the params' shapes, with brax's default activation of the kind
    assert agents[1].meta["hidden"] == [16, 16]
    assert agents[1].meta["activation"] == {"brax-ppo": "swish", "brax-sac": "relu"}[kind]
    res = relay.relay_evaluate(agents, snaps, L, env=pendulum, checkpoints=(L,))
    policy = make_policy(params, deterministic=True)
    want = plain_failures(pendulum.brax_env, states, lambda o: policy(o, jax.random.PRNGKey(0))[0])
    for i in range(2):
        assert int(res.failed()[i].sum()) == int(want.sum())
        np.testing.assert_array_equal(res.failed()[i], want)


class Tiny(linen.Module):
    @linen.compact
    def __call__(self, x):
        return jnp.tanh(linen.Dense(1)(linen.tanh(linen.Dense(8)(x))))


@pytest.mark.slow
def test_flax_module_and_stacked_params_equal_plain_loop(pendulum, plain, tmp_path):
    states, t = plain
    module = Tiny()
    params = [module.init(jax.random.PRNGKey(s), jnp.zeros(4)) for s in range(3)]
    path = neutral_file(tmp_path / "s.npz", states, t)
    agents = [external.flax_agent(module, p, pendulum) for p in params]
    assert len(relay.group_by_arch(agents)) == 1  # one program, vmapped over the three
    res = relay.relay_evaluate(agents, statefile.load(path, pendulum), L, env=pendulum)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *params)
    res2 = external.relay_evaluate_act(
        lambda p, o: module.apply(p, o), path, L, env=pendulum, params=stacked, stacked=True
    )
    for i, p in enumerate(params):
        want = plain_failures(pendulum.brax_env, states, lambda o, p=p: module.apply(p, o))
        assert int(res.failed()[i].sum()) == int(want.sum())
        np.testing.assert_array_equal(res.failed()[i], want)
        np.testing.assert_array_equal(res2.failed()[i], want)


def test_brax_sac_params_act_as_brax_inference(pendulum, tmp_path):
    from brax.io import model
    from brax.training.acme import running_statistics
    from brax.training.agents.sac import networks as sac_networks

    nets = sac_networks.make_sac_networks(
        4, 1, running_statistics.normalize, hidden_layer_sizes=(8, 8)
    )
    norm = running_statistics.init_state(jax.ShapeDtypeStruct((4,), jnp.float32))
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 4))
    norm = running_statistics.update(norm, 3.0 * obs + 1.0)  # a normaliser that does something
    params = (norm, nets.policy_network.init(jax.random.PRNGKey(0)))
    model.save_params(str(tmp_path / "sac.pkl"), params)
    pol = external.load_brax("brax-sac", tmp_path / "sac.pkl", pendulum)
    got = checkpoint.act_fn(pol.meta)(pol.params, None, obs)
    make_policy = sac_networks.make_inference_fn(nets)
    want = make_policy(params, deterministic=True)(obs, jax.random.PRNGKey(0))[0]
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="observations \\[4\\] and 1 actions; env hopper"):
        external.brax_params_agent("brax-sac", params, "hopper")
    with pytest.raises(ValueError, match="not brax params"):
        external.brax_params_agent("brax-sac", ({"a": 1}, {}), pendulum)


FACTORY = """
import jax.numpy as jnp

def balance(env):  # a PD controller that keeps the pendulum up; gain p its params
    gains = jnp.array([0.1, 3.0, 0.1, 0.5])
    return lambda p, obs: jnp.clip(p * (obs @ gains)[None], -1, 1), jnp.float32(1.0)

def push(env):  # always pushes the cart: the pendulum falls
    return lambda obs: jnp.ones(1)

def wrong(env):
    return 3
"""


def test_specs(pendulum, tmp_path):
    f = tmp_path / "agents.py"
    f.write_text(FACTORY)
    assert external.is_spec(f"{f}:balance") and external.is_spec("brax-ppo:x.pkl")
    assert external.is_spec("mypkg.agents:make")
    assert not external.is_spec("zoo:hopper") and not external.is_spec(str(f))
    pol, sha = external.load_spec(f"{f}:balance", pendulum)
    assert pol.meta["source"] == f"{f}:balance" and pol.meta["file"] == str(f)
    assert pol.meta["source_kind"] == external.FACTORY_KIND
    assert pol.meta["source_sha256"] == relay.file_sha256(f) != sha
    assert external.provenance(pol.meta, f"{f}:balance", sha) == {
        "kind": external.FACTORY_KIND,
        "source_file": str(f),
        "source_sha256": relay.file_sha256(f),
    }
    assert external.load_spec(f"{f}:balance", pendulum)[1] == sha  # the same agent, the same id
    with pytest.raises(ValueError, match="returned int"):
        external.load_spec(f"{f}:wrong", pendulum)
    with pytest.raises(ValueError, match="no function nope"):
        external.load_spec(f"{f}:nope", pendulum)
    with pytest.raises(ValueError, match=r"actions of shape \(1,\).*env hopper needs \(3,\)"):
        external.act_agent(lambda o: jnp.ones(1), "hopper")


@pytest.mark.slow
def test_relay_matrix_and_evaluate_take_external_agents(pendulum, brax_ppo, tmp_path, capsys):
    from brax.io import model

    f = tmp_path / "agents.py"
    f.write_text(FACTORY)
    model.save_params(str(tmp_path / "ppo.pkl"), brax_ppo[1])
    ppo, bal, push = f"brax-ppo:{tmp_path / 'ppo.pkl'}", f"{f}:balance", f"{f}:push"
    out = tmp_path / "m"
    args = [bal, "--test-only", ppo, push, "--env", "inverted_pendulum", "--out", str(out)]
    args += ["--episodes", "4", "--horizon", "60", "--length", "20", "--lengths", "10", "20"]
    args += ["--states-per-episode", "2", "--thresholds", "10", "--no-progress"]
    assert relay_matrix.main(args) == 0
    with open(out / "pairs.csv") as fh:
        rows = {r["test"]: r for r in csv.DictReader(fh)}
    assert rows["push"]["test_file"] == push and float(rows["push"]["failure_rate"]) == 1.0
    assert rows["ppo"]["test_file"] == ppo
    metas = [json.loads(str(np.load(p)["meta"])) for p in (out / "pairs").glob("*.npz")]
    assert {m["test"] for m in metas} == {"ppo", "push"}  # (no self pair: one agent a stack)
    assert all(len(m["test_sha256"]) == 64 for m in metas)
    agents = {a["label"]: a for a in json.loads((out / "summary.json").read_text())["agents"]}
    assert {k: (a["kind"], a["file"], a["stranger"]) for k, a in agents.items()} == {
        "balance": (external.FACTORY_KIND, bal, True),
        "ppo": ("brax-ppo", ppo, False),
        "push": (external.FACTORY_KIND, push, False),
    }
    assert agents["ppo"]["source_sha256"] == relay.file_sha256(tmp_path / "ppo.pkl")
    assert agents["balance"]["source_sha256"] == relay.file_sha256(f)
    assert {m["test_sha256"] for m in metas} == {agents[k]["sha256"] for k in ("ppo", "push")}
    ev = evaluate.evaluate([push, bal], episodes=3, steps=30, env_name="inverted_pendulum")
    fails = {r.label: r.terminated.mean() for r in ev.results}
    assert fails == {"push": 1.0, "balance": 0.0}
    assert relay_matrix.main([push, "--out", str(out)]) == 2  # no env for external agents
    assert "--env" in capsys.readouterr().err


@pytest.mark.slow
def test_relay_matrix_and_evaluate_record_a_brax_sac_agent(brax_sac, tmp_path):
    from brax.io import model

    f = tmp_path / "agents.py"
    f.write_text(FACTORY)
    params_file = tmp_path / "sac.pkl"
    model.save_params(str(params_file), brax_sac[1])
    sac, file_sha = f"brax-sac:{params_file}", relay.file_sha256(params_file)
    out = tmp_path / "m"
    args = [f"{f}:balance", "--test-only", sac, "--env", "inverted_pendulum"]
    args += ["--out", str(out), "--episodes", "4", "--horizon", "60", "--length", "20"]
    args += ["--lengths", "10", "20", "--states-per-episode", "2", "--no-progress"]
    assert relay_matrix.main(args) == 0
    with open(out / "pairs.csv") as fh:
        (row,) = [r for r in csv.DictReader(fh) if r["test"] == "sac"]
    assert row["test_file"] == sac and row["stranger"] == "balance"
    agents = {a["label"]: a for a in json.loads((out / "summary.json").read_text())["agents"]}
    a = agents["sac"]
    assert (a["kind"], a["file"], a["stranger"]) == ("brax-sac", sac, False)
    assert a["source_file"] == str(params_file) and a["source_sha256"] == file_sha
    (meta,) = [json.loads(str(np.load(p)["meta"])) for p in (out / "pairs").glob("*.npz")]
    assert meta["test"] == "sac" and meta["test_sha256"] == a["sha256"] != file_sha
    ev_out = tmp_path / "ev"
    args = [sac, "--env", "inverted_pendulum", "--episodes", "3", "--steps", "30"]
    assert evaluate.main([*args, "--out", str(ev_out), "--no-progress"]) == 0
    with open(ev_out / "evaluation.csv") as fh:
        (ev,) = list(csv.DictReader(fh))
    assert (ev["agent"], ev["path"], ev["sha256"]) == ("sac", sac, a["sha256"])
    assert (ev["kind"], ev["source_sha256"]) == ("brax-sac", file_sha)


HOPPER = """
import jax.numpy as jnp

def still(env):  # no torque: hopper collapses slowly
    return lambda obs: jnp.zeros(3)
"""


@pytest.mark.slow
def test_stranger_suite_leaderboard(tmp_path, capsys):
    f = tmp_path / "hop.py"
    f.write_text(HOPPER)
    out = tmp_path / "suite"
    args = ["--test-only", f"{f}:still", "--protocol", "zoo:hopper", "--max-states", "2"]
    assert relay_matrix.main([*args, "--out", str(out), "--no-progress"]) == 0
    from relayjax import suites

    text = (out / "leaderboard.md").read_text()
    assert f"zoo:hopper@{suites.version('hopper')}" in text and "| still |" in text
    with open(out / "leaderboard.csv") as fh:
        (row,) = list(csv.DictReader(fh))
    info = json.loads((out / "suite.json").read_text())
    assert int(row["strangers"]) == len(info["strangers"]) and int(row["states"]) > 0
    assert text in capsys.readouterr().out
