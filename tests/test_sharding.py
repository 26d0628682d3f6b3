"""Sharding over several devices (relayjax.sharding): sharded results equal unsharded ones (ints
and bools exactly, floats up to rounding: ROUNDING below).

XLA's device count is fixed when jax starts, so the multi-device checks run in a child process
(this file run as a script) that splits the CPU into 4 devices with `sharding.use_cpu_cores`. The
child computes each result sharded over the 4 devices and again on one device, and prints a json
summary that the tests check. Sizes are the smallest that exercise the code (inverted_pendulum,
tiny networks), since compiling dominates on a CPU.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

# compile-bound: see conftest.cheap_compiles
pytestmark = pytest.mark.cheap_compile

ROOT = Path(__file__).resolve().parent.parent
CACHE = os.environ.get("RELAYJAX_JAX_CACHE", str(ROOT / ".jax_cache"))  # as tests/conftest.py
NDEV = 4


def _child(what: str) -> tuple[dict, str]:
    import jax

    env = dict(os.environ)
    env.update(
        RELAYJAX_JAX_CACHE=CACHE,
        JAX_PLATFORMS="cpu",
        XLA_PYTHON_CLIENT_PREALLOCATE="false",
        # the cheap compiles of this module's mark (conftest) in the child too
        JAX_DISABLE_MOST_OPTIMIZATIONS=str(
            int(jax.config.values["jax_disable_most_optimizations"])
        ),
    )
    env.pop("XLA_FLAGS", None)  # ours (cheap compiles, say) are not the child's
    proc = subprocess.run(
        [sys.executable, __file__, what], env=env, cwd=ROOT, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :]), proc.stderr


# --------------------------------------------------------------------------------------------
# Pure helpers (this process, one device or whatever it has)


def test_helpers():
    import jax

    from relayjax import sharding

    assert sharding.padded_size(10, 4) == 12
    assert sharding.padded_size(12, 4) == 12
    assert sharding.padded_size(3, 1) == 3
    assert sharding.padded_size(0, 4) == 0
    assert sharding.divides(8, 4) and not sharding.divides(6, 4)
    with pytest.raises(ValueError, match="seeds = 6 does not split over 4 devices"):
        sharding.check_divides(6, 4, "seeds")
    m = sharding.mesh("seed")
    assert m.axis_names == ("seed",) and m.size == len(jax.devices())
    s = sharding.leading_axis_sharding(m, ndim_before=1)
    assert tuple(s.spec) == (None, "seed")
    one = sharding.seed_sharding(3, jax.devices()[:1])
    assert isinstance(one, jax.sharding.SingleDeviceSharding) and not sharding.is_sharded(one)
    assert sharding.state_mesh(jax.devices()[:1]) is None
    # the CPU's device count is fixed once jax has started (it has, above): nothing changes
    with pytest.raises(ValueError, match="CPU device count 0; allowed: an int >= 1"):
        sharding.use_cpu_cores(0)
    before = len(jax.devices())
    assert sharding.use_cpu_cores(before + 1) is False and len(jax.devices()) == before


# --------------------------------------------------------------------------------------------
# Child processes on 4 CPU devices


@pytest.fixture(scope="module")
def relay_child():
    return _child("relay")


@pytest.fixture(scope="module")
def train_child():
    return _child("train")


# Floats of a sharded run against the same run on one device, |x - y| / (1 + |y|). A device
# runs its share of the batch (here 2 or 3 rows against 6 or 12), and XLA's CPU dot can round
# such a batch differently: on an AMD EPYC host (AVX2) the policy's actions at 2 rows differ from
# those at 6 by 1.5e-8, which 30 steps of a feedback policy grow to 3.3e-6 in the generated
# states' qvel (an Intel host of earlier runs gave 0). The physics alone is exact at any batch.
# A sharding bug (wrong episode, key or padding row) would differ by O(1), and the ints and
# bools (which states, which times, failures, lengths) must match exactly.
ROUNDING = 1e-5


def test_relay_sharded_equals_unsharded(relay_child):
    res, _ = relay_child
    assert res["devices"] == NDEV
    # state generation, its 6 episodes split over the 4 devices (padded to 8)
    gen = res["generation"]
    assert gen["bool_equal"] and gen["int_equal"] and gen["max_scaled_diff"] <= ROUNDING, gen
    assert res["generation_devices"] == [NDEV, 1]  # sharded, then on one device
    # the sharded programs compiled ahead (on a thread) are the ones that ran: the generation
    # compiled once; the first relay case (12 states) found its program, the second (chunks of
    # 6 rows padded to 8) compiled its own after the first case's plain run
    assert res["generate_compiles"] == 1
    assert res["relay_compiles"] == [1, 1, 3]
    assert [(c["n"], c["chunk"]) for c in res["cases"]] == [(12, None), (10, 6)]
    for case in res["cases"]:
        assert 0 < case["failures"] < 3 * case["n"], case  # some agents fail, not all
        assert case["bool_equal"] and case["int_equal"], case
        assert case["max_scaled_diff"] <= ROUNDING, case
    # every relay kernel call of the sharded runs returned arrays split over the 4 devices along
    # the state axis; the unsharded runs stayed on one device
    assert res["sharded_calls"] == 3  # one chunk, then two
    assert all(d == NDEV for d in res["sharded_devices"])
    assert all(s == [None, "state"] for s in res["sharded_specs"])
    assert all(s == [None, None, "state"] for s in res["sharded_at_specs"])
    assert all(d == 1 for d in res["unsharded_devices"])


@pytest.mark.slow  # a child process trains a population twice: minutes on a CPU
def test_population_sharded_equals_unsharded(train_child):
    res, err = train_child
    assert res["devices"] == NDEV
    assert res["state_devices"] == NDEV and res["state_spec"] == ["seed"]
    assert res["after_chunk_devices"] == NDEV and res["resharded_leaves"] == 0
    assert res["int_equal"]
    # Not bit-exact on the CPU (ROUNDING above): a device's share of the vmapped program (1 seed)
    # is vectorised differently from the 4-seed batch (seen: <= 3.3e-7 after 2 chunks)
    assert res["max_scaled_diff"] <= ROUNDING, res
    assert res["params"]["count"] > 0 and res["params"]["max_scaled_diff"] <= ROUNDING, res
    assert res["param_changed"] > 0  # the chunks did train
    # an evaluation on another device than the training's (host_eval) plays the same episodes
    he = res["host_eval"]
    assert he["own_program"] and he["int_equal"] and he["bool_equal"], he
    assert he["max_scaled_diff"] <= ROUNDING, he
    # 3 seeds do not split over 4 devices: one device, and a note that says so, once
    assert res["fallback_devices"] == 1
    assert err.count("--seeds 3 does not split over the 4 devices") == 1


# --------------------------------------------------------------------------------------------
# What the child process runs


def _setup_jax():
    import conftest  # noqa: F401  (the tests' compilation cache, from RELAYJAX_JAX_CACHE)
    import jax

    assert len(jax.devices()) == NDEV, jax.devices()
    return jax


def _compare(a, b) -> dict:
    import jax
    import numpy as np

    out = {"bool_equal": True, "int_equal": True, "max_float_diff": 0.0, "max_scaled_diff": 0.0}
    out["worst"] = ""
    flat_b = jax.tree.leaves(b)
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), flat_b, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape, (x.shape, y.shape)
        if x.dtype == bool:
            out["bool_equal"] &= bool(np.array_equal(x, y))
        elif np.issubdtype(x.dtype, np.floating):
            if x.size:
                d = np.abs(x.astype(np.float64) - y.astype(np.float64))
                out["max_float_diff"] = max(out["max_float_diff"], float(np.nanmax(d)))
                scaled = float(np.nanmax(d / (1.0 + np.abs(y.astype(np.float64)))))
                if scaled > out["max_scaled_diff"]:
                    out["max_scaled_diff"] = scaled
                    out["worst"] = f"{jax.tree_util.keystr(path)} {float(np.nanmax(d)):.3g}"
                out["bool_equal"] &= bool(np.array_equal(np.isnan(x), np.isnan(y)))
        else:
            out["int_equal"] &= bool(np.array_equal(x, y))
    return out


def _run_relay() -> dict:
    jax = _setup_jax()
    import jax.numpy as jnp
    import numpy as np
    import relay_helpers as H  # the child runs this file as a script: tests/ is on sys.path

    from relayjax import networks, relay
    from relayjax.checkpoint import Policy, stack_policies
    from relayjax.envs import make_env
    from relayjax.relay import generate, kernels

    env = make_env("inverted_pendulum")
    obs, act = relay.env_obs_size(env), env.action_size

    def policy(seed: int, scale: float) -> Policy:
        net = networks.policy_network("deterministic", act, (4,), "relu")
        params = net.init(jax.random.PRNGKey(seed), jnp.zeros((obs,)))
        params = jax.tree.map(lambda x: x * scale, params)
        return Policy(H.meta("ppo", seed, f"rand{seed}", (4,), env.name, obs, act), params)

    agents = [policy(0, 30.0), policy(1, 10.0), policy(2, 3.0)]
    # 6 episodes (not a multiple of 4: padded to 8 over the devices) x 2 states, no survival
    # condition: exactly 12 states
    proto = relay.Protocol(
        episodes=6,
        horizon=30,
        eta=1.0,
        states_per_episode=2,
        length=10,
        lengths=(5, 10),
        require_survival=False,
    )
    stack = stack_policies(agents[:1])
    keys = jnp.stack([jax.random.PRNGKey(7)])
    one = jax.devices()[:1]
    generate_kernel = generate.generate_kernel
    gen_devices: list = []

    def gen_spy(*args, **kwargs):
        res = generate_kernel(*args, **kwargs)
        gen_devices.append(len(res["returns"].sharding.device_set))
        return res

    gen_spy.lower = generate_kernel.lower  # sample_states compiles the program ahead through it
    generate.generate_kernel = gen_spy
    # XLA compiles (or persistent-cache loads) per program: a program compiled ahead on a
    # background thread must be the one the call then runs, or it compiles twice
    compiles: dict[str, int] = {}

    def listen(event, secs, fun_name="", **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles[fun_name] = compiles.get(fun_name, 0) + 1

    jax.monitoring.register_event_duration_secs_listener(listen)
    (states,) = relay.sample_states(env, stack, keys, proto)
    gen_compiles = compiles.get("jit(generate_kernel)", 0)
    (states1,) = relay.sample_states(env, stack, keys, proto, devices=one)
    snaps = states.snapshots
    assert len(states) == 12, len(states)
    fields = ("snapshots", "episode", "time", "rewards_after", "episode_returns", "kept")
    generate.generate_kernel = generate_kernel
    generation = _compare(*([getattr(x, f) for f in fields] for x in (states, states1)))

    calls: list = []
    kernel = kernels.relay_kernel

    def spy(*args, **kwargs):
        u = kernel(*args, **kwargs)
        calls.append((kwargs.get("mesh") is not None, u.terminated.sharding, u.ret_at.sharding))
        return u

    spy.lower = kernel.lower  # precompile_relay compiles the program ahead through it
    kernels.relay_kernel = spy
    # the first case's sharded program, compiled ahead as relay_matrix does during generation
    relay.precompile_relay(env, stack_policies(agents), 12, 10, (5, 10)).result()
    relay_compiles = [compiles.get("jit(relay_kernel)", 0)]
    cases = []
    # 12 states in one chunk (3 a device); 10 states in chunks of 6, each padded to 8 (2 a
    # device), the second with 4 real rows
    for n, chunk in ((12, None), (10, 6)):
        sub = jax.tree.map(lambda x, n=n: x[:n], snaps)
        kw = dict(env=env, checkpoints=(5, 10), chunk=chunk)
        sharded = relay.relay_evaluate(agents, sub, 10, **kw)
        relay_compiles.append(compiles.get("jit(relay_kernel)", 0))
        plain = relay.relay_evaluate(agents, sub, 10, devices=one, **kw)
        assert sharded.terminated.shape == (3, n)
        case = _compare(
            [
                sharded.terminated,
                sharded.length,
                sharded.ret,
                sharded.ret_at,
                sharded.ret_through_at,
            ],
            [plain.terminated, plain.length, plain.ret, plain.ret_at, plain.ret_through_at],
        )
        failures = int(np.sum(plain.terminated))
        cases.append({"n": n, "chunk": chunk, "failures": failures, **case})
    kernels.relay_kernel = kernel
    jax.monitoring.unregister_event_duration_listener(listen)
    sharded_calls = [c for c in calls if c[0]]
    return {
        "devices": len(jax.devices()),
        "generate_compiles": gen_compiles,
        "relay_compiles": relay_compiles,
        "generation": generation,
        "generation_devices": gen_devices,
        "cases": cases,
        "sharded_calls": len(sharded_calls),
        "sharded_devices": [len(c[1].device_set) for c in sharded_calls],
        "sharded_specs": [list(c[1].spec) for c in sharded_calls],
        "sharded_at_specs": [list(c[2].spec) for c in sharded_calls],
        "unsharded_devices": [len(c[1].device_set) for c in calls if not c[0]],
    }


def _run_train() -> dict:
    jax = _setup_jax()
    import numpy as np

    from relayjax import train

    # PPO's tiny preset updates every iteration: 8 envs x 4 steps x 2 iterations a chunk
    spec = train.make_spec("inverted_pendulum", "ppo", seeds=4, preset="tiny", evals=0)
    pop = train.build_population(spec)
    state = pop.init(pop.keys)
    leaf = jax.tree.leaves(state)[0]
    first = jax.device_get(state)
    single = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    state1 = jax.device_put(first, single)
    # the reference: the same vmapped chunk, jitted without train.py's placement (pop.chunk
    # would hand its output back sharded over the 4 devices)
    from functools import partial

    chunk1 = jax.jit(jax.vmap(partial(pop.agent.train_chunk, pop.cfg, pop.env, pop.source)))
    before = [x.sharding for x in jax.tree.leaves(state)]
    for _ in range(2):
        state, _ = pop.chunk(state)
        state1, _ = chunk1(state1)
    assert len(jax.tree.leaves(state1)[0].sharding.device_set) == 1
    # a chunk hands the state back placed as it came, so the next chunk does not recompile
    resharded = sum(a != x.sharding for a, x in zip(before, jax.tree.leaves(state), strict=True))
    after_devices = len(jax.tree.leaves(state)[0].sharding.device_set)
    out = _compare(jax.device_get(state), jax.device_get(state1))
    params = {k: v for k, v in jax.tree_util.tree_leaves_with_path(jax.device_get(state))}
    params1 = {k: v for k, v in jax.tree_util.tree_leaves_with_path(jax.device_get(state1))}
    is_param = [k for k in params if "params" in jax.tree_util.keystr(k)]
    out["params"] = _compare([params[k] for k in is_param], [params1[k] for k in is_param])
    out["params"]["count"] = len(is_param)
    changed = sum(
        int(np.any(np.asarray(a) != np.asarray(b)))
        for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(jax.device_get(state)), strict=True)
        if np.issubdtype(np.asarray(a).dtype, np.floating)
    )
    # relayjax.host_eval on a device that is not the training's first (as the host CPU is not
    # on a GPU machine): its program is built around an env made there, takes the policies
    # sharded over all 4 devices off them, and plays what the device's program plays
    from relayjax import host_eval

    arch, p_eval, norm = pop.eval_inputs(state)
    keys, host = pop.eval_keys, jax.devices()[NDEV - 1]
    on_host = train.host_eval_program(host, pop.env, arch, 4, 50)
    here = train.eval_program(pop.env, arch, 4, 50)
    ev = host_eval.HostEval(host)
    ev.submit(on_host, p_eval, norm, keys, {"n": 1})
    got, tag = ev.collect(wait=True)
    ev.close()
    want = jax.device_get(here(p_eval, norm, keys))
    host_cmp = _compare(dict(got), dict(want))
    host_cmp["own_program"] = on_host is not here and tag == {"n": 1}
    # 3 seeds on 4 devices: the fallback (twice, to see that the note is printed once)
    spec3 = train.make_spec("inverted_pendulum", "ppo", seeds=3, preset="tiny", evals=0)
    pop3 = train.build_population(spec3)
    train.build_population(spec3)
    return {
        "devices": len(jax.devices()),
        "state_devices": len(leaf.sharding.device_set),
        "state_spec": list(leaf.sharding.spec),
        "after_chunk_devices": after_devices,
        "resharded_leaves": resharded,
        "param_changed": changed,
        "fallback_devices": len(pop3.sharding.device_set),
        "host_eval": host_cmp,
        **{k: v for k, v in out.items() if k != "bool_equal"},
        "bools_equal": out["bool_equal"],
    }


if __name__ == "__main__":
    from relayjax import sharding

    # as the CLIs do it, PJRT_NPROC (the pool's spare thread) included
    assert sharding.use_cpu_cores(NDEV), "jax's backends started before the child split the CPU"
    result = {"relay": _run_relay, "train": _run_train}[sys.argv[1]]()
    print("RESULT " + json.dumps(result), flush=True)
