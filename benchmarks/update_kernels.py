"""How many kernels one compiled off-policy update launches, and how long an update takes, for
the plain and the fused update (relayjax.agents.fused) of one seed and of a vmapped population.

Counting rule (on the optimised HLO, `jax.jit(f).lower(...).compile().as_text()`): the
computations that run as a sequence of launches are ENTRY and, recursively, the bodies and
conditions of `while` loops, the branches of `conditional`s and the targets of `call`s (on a GPU,
XLA's command buffers are such calls); fusion computations and reducers are parts of one kernel
and are not entered. In those, every instruction is one kernel (a fusion, a custom call such as
a cuBLAS matmul, an unfused dot, copy, dynamic-update-slice, ...), except the ones that launch
nothing: parameter, constant, tuple, get-tuple-element, bitcast and the control ops themselves.
A loop's kernels count once per iteration (its known trip count), a conditional's largest
branch once. `launches` is the same count with each command buffer as one launch; `per_update`
divides by the updates the call makes. CPU and GPU counts differ (other fusion passes, matmuls
as library calls or as loops), so compare the plain and fused counts on the same platform.
"""

from __future__ import annotations

import collections
import re
import statistics
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

FREE = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast", "after-all"}
FREE |= {"add-dependency", "opt-barrier", "partition-id", "replica-id"}
CONTROL = {"while", "conditional", "call"}

_COMP = re.compile(r"^(?:ENTRY )?%(?P<name>[\w.\-]+) \(.*\{\s*$")
_INSTR = re.compile(r"^\s*(?:ROOT )?%[\w.\-]+ = .*? (?P<op>[a-z][a-z0-9\-]*)\((?P<rest>.*)$")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')


def parse_hlo(text: str) -> tuple[str, dict[str, list[tuple[str, str]]]]:
    """Optimised HLO text -> (entry name, {computation: [(opcode, rest of line)]})."""
    comps: dict[str, list[tuple[str, str]]] = {}
    entry, current = None, None
    for line in text.splitlines():
        m = _COMP.match(line)
        if m:
            current = m["name"]
            comps[current] = []
            if line.startswith("ENTRY"):
                entry = current
            continue
        if line.startswith("}"):
            current = None
            continue
        if current is not None:
            mi = _INSTR.match(line)
            if mi:
                comps[current].append((mi["op"], mi["rest"]))
    if entry is None:
        raise ValueError("no ENTRY computation in the HLO text")
    return entry, comps


def _callee(rest: str, attr: str) -> list[str]:
    m = re.search(attr + r"=\{?([^}\s,]+(?:, %[^}\s,]+)*)\}?", rest)
    return [n.strip().lstrip("%") for n in m.group(1).split(",")] if m else []


def count_kernels(text: str) -> dict[str, Any]:
    """Kernels launched by one call of the compiled program (the rule in the module docstring):
    {"kernels": n, "launches": n, "by_op": {opcode: n},
     "loops": [{"trip", "body_kernels", "cond_kernels"}]}."""
    entry, comps = parse_hlo(text)
    loops: list[dict[str, int]] = []

    def walk(name: str, in_buffer: bool) -> tuple[collections.Counter, int]:
        ops: collections.Counter = collections.Counter()
        launches = 0
        for op, rest in comps[name]:
            if op in FREE:
                continue
            if op == "while":
                trip = int(m.group(1)) if (m := _TRIP.search(rest)) else 1
                body_ops, body_l = walk(_callee(rest, "body")[0], in_buffer)
                cond_ops, cond_l = walk(_callee(rest, "condition")[0], in_buffer)
                loops.append(
                    {
                        "trip": trip,
                        "body_kernels": sum(body_ops.values()),
                        "cond_kernels": sum(cond_ops.values()),
                    }
                )
                for k, v in (body_ops + cond_ops).items():
                    ops[k] += trip * v
                launches += trip * (body_l + cond_l)
            elif op == "conditional":
                names = _callee(rest, "branch_computations")
                names = names or _callee(rest, "true_computation")
                names += _callee(rest, "false_computation")
                branches = [walk(n, in_buffer) for n in names]
                big_ops, big_l = max(branches, key=lambda b: sum(b[0].values()))
                ops += big_ops
                launches += big_l
            elif op == "call":
                target = _callee(rest, "to_apply")[0]
                buffer = "command_buffer" in target
                sub_ops, sub_l = walk(target, in_buffer or buffer)
                ops += sub_ops
                launches += 1 if buffer and not in_buffer else sub_l
            else:
                ops[op] += 1
                launches += 0 if in_buffer else 1
        return ops, launches

    ops, launches = walk(entry, False)
    return {
        "kernels": sum(ops.values()),
        "launches": launches,
        "by_op": dict(ops.most_common()),
        "loops": loops,
    }


def time_calls(step: Callable[[Any], Any], state: Any, calls: int, repeats: int) -> list[float]:
    """Seconds of `calls` chained calls state -> step(state), `repeats` times after a warm-up
    call; block_until_ready at the end of each timed loop only, as a training loop would."""
    state = jax.block_until_ready(step(state))
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(calls):
            state = step(state)
        jax.block_until_ready(state)
        out.append(time.perf_counter() - t)
    return out


def profile_update(
    agent: Any,
    cfg: Any,
    obs_size: int,
    action_size: int,
    seeds: int,
    calls: int,
    repeats: int,
) -> dict[str, Any]:
    """Compile one `agent.learner.update` call (cfg.updates_per_step updates on random batches)
    for `seeds` vmapped seeds; count its kernels and time chained calls of it."""
    from relayjax.replay import Batch

    fns = agent.learner
    u, b = cfg.updates_per_step, cfg.batch_size
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    learner = jax.vmap(lambda k: fns.init_learner(cfg, obs_size, action_size, k))(keys)
    ks = jax.random.split(jax.random.PRNGKey(1), 5)
    shape = (seeds, u, b)
    batches = Batch(
        obs=jax.random.normal(ks[0], shape + (obs_size,)),
        action=jax.random.uniform(ks[1], shape + (action_size,), minval=-1, maxval=1),
        reward=jax.random.normal(ks[2], shape),
        next_obs=jax.random.normal(ks[3], shape + (obs_size,)),
        terminated=jax.random.bernoulli(ks[4], 0.05, shape),
    )
    grad_steps = jnp.zeros((seeds,), jnp.int32)

    def step(carry):
        lr, key = carry
        key, k = jax.random.split(key)
        lr, _ = jax.vmap(lambda l_, bt, kk, g: fns.update(cfg, l_, bt, kk, g))(
            lr, batches, jax.random.split(k, seeds), grad_steps
        )
        return lr, key

    jitted = jax.jit(step)
    state = (learner, jax.random.PRNGKey(2))
    t = time.perf_counter()
    compiled = jitted.lower(state).compile()
    compile_s = time.perf_counter() - t
    counts = count_kernels(compiled.as_text())
    times = time_calls(compiled, state, calls, repeats)
    per_update = [x / (calls * u) for x in times]
    return {
        "seeds": seeds,
        "updates_per_call": u,
        "kernels_per_call": counts["kernels"],
        "kernels_per_update": counts["kernels"] / u,
        "launches_per_update": counts["launches"] / u,
        "by_op": counts["by_op"],
        "loops": counts["loops"],
        "compile_s": compile_s,
        "update_ms": 1e3 * statistics.median(per_update),
        "update_ms_all": [1e3 * x for x in per_update],
    }
