"""Controllable states (paper sec. 2, steps 1-4 of the protocol): the strangers' episodes from
d0 (two jitted programs), the sampled states, and the strangers' reference replay of them."""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import checkpoint, rollout, sharding
from relayjax.checkpoint import Policy, PolicyStack
from relayjax.envs import Env, Snapshot, make_env, snapshot
from relayjax.relay import evaluate, kernels
from relayjax.relay.protocol import Protocol
from relayjax.relay.results import RelayResult
from relayjax.relay.shapes import check_fits
from relayjax.relay.states import StateSet


def episode_keys(key: jax.Array, episodes: int) -> tuple[jax.Array, jax.Array]:
    """A stranger's key -> (d0 reset keys [M], candidate-time keys [M]) of its M episodes."""
    k_reset, k_times = jax.random.split(key)
    return jax.random.split(k_reset, episodes), jax.random.split(k_times, episodes)


@functools.partial(jax.jit, static_argnames=("env", "episodes"))
def d0_kernel(keys: jax.Array, *, env: Env, episodes: int) -> tuple[Snapshot, jax.Array]:
    """S strangers' keys [S] -> the d0 starts of their M episodes as snapshots [S, M] (t = 0)
    and the episodes' candidate-time keys [S, M].

    A program of its own, not the first lines of the generation program: brax's reset runs a
    full MJX forward pass, which would otherwise be compiled into the generation program beside
    the step's own. Restoring a snapshot is exact (relayjax.envs), so the episodes are the same;
    this smaller program compiles alongside the generation program (`sample_states`)."""
    reset_keys, time_keys = jax.vmap(lambda k: episode_keys(k, episodes))(keys)  # [S, M, 2]
    snaps = jax.vmap(lambda k: snapshot(env.reset(k), 0))(kernels.flatten_lead(reset_keys))
    per = lambda x: x.reshape(reset_keys.shape[:2] + x.shape[1:])  # noqa: E731
    return jax.tree.map(per, snaps), time_keys


def _generate_rows(
    params: Any,
    normalizer: Any,
    starts: Snapshot,
    time_keys: jax.Array,
    *,
    env: Env,
    arch: tuple,
    horizon: int,
    candidates: int,
    length: int,
) -> dict[str, Any]:
    """The generation program on S strangers x m episodes (d0 snapshots and keys [S, m]: all M
    episodes, or one device's share of them), as one flat batch of S * m envs."""
    spec = env.snapshot_spec()
    s, m, c = time_keys.shape[0], time_keys.shape[1], candidates
    n = s * m
    start = jax.vmap(env.restore)(kernels.flatten_lead(starts))
    n_times = horizon - length

    def draw(k):
        return jax.random.choice(k, n_times, (c,), replace=False).astype(jnp.int32) + 1

    times = jax.vmap(draw)(kernels.flatten_lead(time_keys))  # [S * m, C]
    buf0 = jax.tree.map(lambda x: jnp.zeros((n, c) + x.shape, x.dtype), spec)
    rows = jnp.arange(n)

    def tap(buf, i, state, nxt, term):
        # candidate times of one episode are distinct, so at most one slot is hit per row:
        # a gather/scatter of S * m rows instead of a select over the whole [S * m, C] buffer
        hit = times == i
        slot = jnp.argmax(hit, 1)
        any_hit = jnp.any(hit, 1)
        snap = snapshot(state, jnp.full((n,), i, jnp.int32))

        def put(b, x):
            old = b[rows, slot]
            mask = any_hit.reshape((n,) + (1,) * (x.ndim - 1))
            return b.at[rows, slot].set(jnp.where(mask, x, old))

        return jax.tree.map(put, buf, snap), nxt.reward

    act = kernels.grouped_act(arch, params, normalizer, s)
    u, buf, rewards = rollout.unroll_tapped(env, act, start, horizon, (), tap, buf0)
    per = lambda x: x.reshape((s, m) + x.shape[1:])  # noqa: E731
    return {
        "returns": per(u.ret),
        "lengths": per(u.length),
        "terminated": per(u.terminated),
        "times": per(times),
        "snaps": jax.tree.map(per, buf),
        "rewards": jnp.moveaxis(rewards.reshape((horizon, s, m)), 1, 0),
    }


# The generation program runs once per batch of strangers (seconds of device time), and on a
# GPU its compile is on the critical path of a cold matrix: with XLA's GEMM autotuning off
# everywhere, the cold 10 x 10 Humanoid's generation took ~4 s less (H100, 2026-12-17) while
# the relay evaluation ran 4% slower. So only the generation goes without it; the relay
# program, which runs for most of a matrix's time, keeps it. (Ignored on the CPU.)
GENERATE_COMPILER_OPTIONS = {"xla_gpu_autotune_level": 0}
GENERATE_STATICS = ("env", "arch", "horizon", "candidates", "length", "mesh")


@functools.partial(
    jax.jit, static_argnames=GENERATE_STATICS, compiler_options=GENERATE_COMPILER_OPTIONS
)
def generate_kernel(
    params: Any,
    normalizer: Any,
    starts: Snapshot,
    time_keys: jax.Array,
    *,
    env: Env,
    arch: tuple,
    horizon: int,
    candidates: int,
    length: int,
    mesh: jax.sharding.Mesh | None = None,
) -> dict[str, Any]:
    """S strangers (params [S]) each play M episodes of `horizon` steps from their d0 starts
    (`d0_kernel`: snapshots and candidate-time keys [S, M]), as one flat batch of S * M envs.
    Returns per stranger: returns / lengths / terminated [S, M], candidate times [S, M, C]
    (drawn in random order from 1 .. horizon - length), their snapshots [S, M, C, ...] and the
    per-step rewards [S, T, M].

    With a `mesh` (relayjax.sharding.state_mesh) the episode axis is split over its devices
    (padded with copies of episode 0 to a multiple of the device count, dropped afterwards);
    every episode keeps its own start and keys, so the episodes are the same as on one device."""
    run = functools.partial(
        _generate_rows, env=env, arch=arch, horizon=horizon, candidates=candidates, length=length
    )
    if mesh is None:
        return run(params, normalizer, starts, time_keys)
    episodes = time_keys.shape[1]
    padded = sharding.padded_size(episodes, sharding.num_devices(mesh))
    if padded > episodes:
        pad = jnp.concatenate([jnp.arange(episodes), jnp.zeros(padded - episodes, jnp.int32)])
        starts, time_keys = jax.tree.map(lambda x: x[:, pad], (starts, time_keys))
    eps = jax.sharding.PartitionSpec(None, sharding.STATE_AXIS)  # [S, M, ...] along M
    whole = jax.sharding.PartitionSpec()
    out_specs = dict.fromkeys(("returns", "lengths", "terminated", "times", "snaps"), eps)
    out_specs["rewards"] = jax.sharding.PartitionSpec(None, None, sharding.STATE_AXIS)  # [S, T, M]
    split = jax.shard_map(  # check_vma=False: see kernels.relay_kernel
        run, mesh=mesh, in_specs=(whole, whole, eps, eps), out_specs=out_specs, check_vma=False
    )
    res = split(params, normalizer, starts, time_keys)
    if padded > episodes:
        cut = lambda x: x[:, :episodes]  # noqa: E731
        res = {k: jax.tree.map(cut, v) for k, v in res.items() if k != "rewards"} | {
            "rewards": res["rewards"][:, :, :episodes]
        }
    return res


def stranger_key(protocol: Protocol, params_sha256: str) -> jax.Array:
    """The PRNG key of a stranger's episodes: the protocol's seed folded with the hash of its
    params (`checkpoint.params_sha256`), so that strangers draw independent d0 starts and the
    same network always gets the same states, wherever and however often it was exported."""
    return jax.random.fold_in(jax.random.PRNGKey(protocol.seed), int(params_sha256[:7], 16))


def sample_states(
    env: Env,
    stack: PolicyStack,
    keys: jax.Array,
    protocol: Protocol = Protocol(),
    max_batch: int = 8192,
    devices: Sequence[Any] | None = None,
    on_lowered: Callable[[], Any] | None = None,
    timings: dict[str, float] | None = None,
) -> list[StateSet]:
    """Steps 1-3 of the protocol for every stranger of a stack (keys [S], one per stranger).

    Strangers are run `max(1, max_batch // M)` at a time (padded to that many, so every call is
    one compiled shape). Returns one StateSet per stranger, without a reference replay yet; its
    meta holds the protocol and the episode statistics. On several `devices` (default: all of
    them) each stranger's episodes are split over the devices.

    The generation program is traced and lowered first, on this thread, and XLA-compiled on a
    background thread while the d0 program is traced, compiled and run here. `on_lowered` is
    called once both are lowered: relay_matrix starts the relay program's compile there, so
    that its tracing (Python, holding the GIL) does not delay theirs, which are on a cold
    matrix's critical path. `timings`, if given, gets the seconds from entry until the
    generation program was lowered (`generate_lowered_s`), compiled (`generate_compiled_s`)
    and first called (`generate_started_s`: after the d0 starts and the compile).
    """
    mesh = sharding.state_mesh(devices)
    check_fits(env, stack.meta, ", ".join(stack.names))
    s_total = len(stack)
    keys = jnp.asarray(keys)
    if keys.shape[0] != s_total:
        raise ValueError(f"{keys.shape[0]} keys for {s_total} strangers; need one per stranger")
    per_call = max(1, min(s_total, max_batch // protocol.episodes))
    m = protocol.episodes
    statics = dict(
        env=env,
        arch=checkpoint.arch_of(stack.meta),
        horizon=protocol.horizon,
        candidates=protocol.candidates,
        length=protocol.length,
        mesh=mesh,
    )
    # lowered here, then compiled on a thread while this one compiles and runs the d0 program;
    # on a mesh every input is replicated (the program splits the episodes itself)
    t0 = time.perf_counter()
    placed = None if mesh is None else kernels.replicated(mesh)
    abstract = (
        kernels.abstract(stack.params, (per_call,), 1, placed),
        kernels.abstract(stack.normalizer, (per_call,), 1, placed),
        kernels.abstract(env.snapshot_spec(), (per_call, m), 0, placed),
        # the episodes' keys: one stranger key each
        kernels.abstract(keys, (per_call, m), 1, placed),
    )
    compiling = kernels.compile_in_background(
        "generate-precompile", generate_kernel, *abstract, lower_here=True, **statics
    )
    lowered_at = time.perf_counter()
    # the d0 program is traced next, still before whatever `on_lowered` starts, then compiled
    # here while the generation program compiles on its thread
    d0_lowered = d0_kernel.lower(keys[_part_rows(0, per_call, s_total)], env=env, episodes=m)
    if on_lowered is not None:
        on_lowered()
    d0 = d0_lowered.compile()
    out: list[StateSet] = []
    for lo in range(0, s_total, per_call):
        pad = _part_rows(lo, per_call, s_total)
        idx = pad[: min(per_call, s_total - lo)]  # the part's own strangers
        take = lambda t, pad=pad: jax.tree.map(lambda x: x[pad], t)  # noqa: E731
        starts, time_keys = d0(keys[pad])
        inputs = (take(stack.params), take(stack.normalizer), starts, time_keys)
        if mesh is not None:  # replicated on every device (from wherever they were)
            inputs = jax.device_put(inputs, kernels.replicated(mesh))
        compiled_at = compiling.result()  # before the first call, or it compiles again
        if timings is not None and lo == 0:
            timings["generate_lowered_s"] = lowered_at - t0
            timings["generate_compiled_s"] = compiled_at - t0
            timings["generate_started_s"] = time.perf_counter() - t0
        res = generate_kernel(*inputs, **statics)
        res = jax.tree.map(sharding.to_host, res)
        for j in range(len(idx)):
            one = jax.tree.map(lambda x, j=j: x[j], res)
            out.append(_select_states(one, protocol, stack.names[idx[j]], env.physics))
    return out


def _part_rows(lo: int, per_call: int, total: int) -> np.ndarray:
    """The strangers of the call starting at `lo`, padded with its first to `per_call` rows."""
    idx = np.arange(lo, min(lo + per_call, total))
    return np.concatenate([idx, np.full(per_call - len(idx), idx[0])])


def _select_states(res: dict[str, Any], protocol: Protocol, name: str, physics: str) -> StateSet:
    """Top-eta episodes, then the first K valid candidate times of each (host-side numpy)."""
    returns, lengths, term = res["returns"], res["lengths"], res["terminated"]
    times, rewards = res["times"], res["rewards"]  # [M, C], [T, M]
    big_l, k = protocol.length, protocol.states_per_episode
    order = np.argsort(-returns, kind="stable")
    kept_idx = np.sort(order[: protocol.episodes_kept])
    kept = np.zeros(returns.shape, bool)
    kept[kept_idx] = True
    ep, slot = [], []
    dropped = 0
    for m in kept_idx:
        # valid: the stranger did not terminate on steps t .. t+L-1, i.e. first termination
        # step (1-based) > t + L
        valid = ~term[m] | (lengths[m] > times[m] + big_l)
        if not protocol.require_survival:
            valid = np.ones_like(valid)
        good = np.flatnonzero(valid)[:k]
        dropped += k - len(good)
        ep += [m] * len(good)
        slot += list(good)
    ep_a, slot_a = np.asarray(ep, np.int64), np.asarray(slot, np.int64)
    snaps = jax.tree.map(lambda x: x[ep_a, slot_a], res["snaps"])
    t = times[ep_a, slot_a].astype(np.int32)
    # rewards r_t .. r_{t+L-1} of the same episode: index [t + j, m]
    rows = t[:, None] + np.arange(big_l)[None, :]
    rewards_after = rewards[rows, ep_a[:, None]].astype(np.float32)
    meta = {
        "agent": name,
        # the physics the states were generated on: a replay on the other one differs
        "physics": physics,
        "protocol": protocol.to_dict(),
        "n_states": int(len(t)),
        "n_candidates_dropped": int(dropped),
        "episodes_kept": int(len(kept_idx)),
        "mean_episode_return": float(np.mean(returns)),
        "mean_kept_return": float(np.mean(returns[kept_idx])),
        "episode_failure_rate": float(np.mean(term)),
    }
    return StateSet(
        snapshots=snaps,
        episode=ep_a.astype(np.int32),
        time=t,
        rewards_after=rewards_after.reshape(len(t), big_l),
        episode_returns=returns.astype(np.float32),
        episode_lengths=lengths.astype(np.int32),
        kept=kept,
        meta=meta,
    )


def reference_replay(
    env: Env,
    stack: PolicyStack,
    state_sets: Sequence[StateSet],
    protocol: Protocol = Protocol(),
    chunk: int | None = None,
    max_batch: int = 8192,
) -> list[StateSet]:
    """Step 4: each stranger of the stack replays its own states for L steps (all strangers in
    one vmapped program). Returns the state sets with `reference` filled in and `flagged` set in
    their meta (reference failure rate > max_reference_failure, or no states at all)."""
    if len(state_sets) != len(stack):
        raise ValueError(f"{len(state_sets)} state sets for {len(stack)} strangers")
    n = [len(s) for s in state_sets]
    cps = protocol.checkpoints
    parts: list[list[RelayResult]] = [[] for _ in state_sets]
    if max(n) > 0:
        snaps = [s.snapshots for s in state_sets]
        chunk = chunk or evaluate.default_chunk(len(stack), max(n), max_batch)
        for lo, _, r in evaluate.iter_relay_chunks(env, stack, snaps, protocol.length, cps, chunk):
            for p in range(len(stack)):
                keep = max(0, min(n[p] - lo, r.terminated.shape[-1]))
                parts[p].append(r[p].select(slice(0, keep)))
    out = []
    for s, ps in zip(state_sets, parts, strict=True):
        if ps:
            ref = RelayResult.concatenate(ps, axis="states")
        else:
            c = len(cps)
            ref = RelayResult(
                np.zeros(0, bool),
                np.zeros(0, np.int32),
                np.zeros(0, np.float32),
                np.zeros((c, 0), np.float32),
                np.zeros((c, 0), np.float32),
                cps,
            )
        s = dataclasses.replace(s, reference=ref, meta=dict(s.meta))
        rate = s.reference_failure_rate
        if len(s) == 0:
            reason = "no controllable states (no kept episode lasted L steps past a sample time)"
        elif rate > protocol.max_reference_failure:
            reason = (
                f"fails {100 * rate:.1f}% of its own states "
                f"(> {100 * protocol.max_reference_failure:.0f}%)"
            )
        else:
            reason = ""
        s.meta.update(reference_failure_rate=rate, flagged=bool(reason), flag_reason=reason)
        out.append(s)
    return out


def controllable_states(
    policies: Sequence[Policy],
    protocol: Protocol = Protocol(),
    *,
    env: Env | None = None,
    keys: jax.Array | None = None,
    max_batch: int = 8192,
    chunk: int | None = None,
    provenance: Sequence[dict[str, Any]] | None = None,
) -> list[StateSet]:
    """Steps 1-4 for strangers of any architectures: their state sets with reference replays,
    in the input order. `keys` [S] default to `stranger_key` of each policy's params hash;
    `provenance[i]` is merged into the state set's meta (e.g. policy_file, policy_sha256, the
    file's hash; without it policy_sha256 is the params hash)."""
    if not policies:
        raise ValueError("no stranger policies given")
    env = env or make_env(policies[0].meta["env"])
    for p in policies:
        check_fits(env, p.meta, p.name)
    prov = [dict(pv) for pv in provenance] if provenance is not None else [{} for _ in policies]
    for pol, pv in zip(policies, prov, strict=True):
        pv["params_sha256"] = checkpoint.params_sha256(pol)
        pv.setdefault("policy_sha256", pv["params_sha256"])
    if keys is None:
        keys = jnp.stack([stranger_key(protocol, pv["params_sha256"]) for pv in prov])
    out: list[StateSet | None] = [None] * len(policies)
    for g in evaluate.group_by_arch(policies):
        stack = checkpoint.stack_policies([policies[i] for i in g])
        sets = sample_states(env, stack, keys[np.asarray(g)], protocol, max_batch)
        sets = reference_replay(env, stack, sets, protocol, chunk, max_batch)
        for i, s in zip(g, sets, strict=True):
            stamp_provenance(s, env, policies[i].meta, **prov[i])
            out[i] = s
    return out  # type: ignore[return-value]


def stamp_provenance(states: StateSet, env: Env, policy_meta: dict[str, Any], **extra: Any) -> None:
    """Records in `states.meta` (in place) where the states came from: the env, the stranger's
    algo and seed (from its policy meta) and `extra` (policy_file, policy_sha256, params_sha256,
    label...), so that a state file names its stranger without the policy beside it."""
    m = policy_meta
    states.meta.update(env=env.name, algo=m.get("algo"), seed=m.get("seed"), **extra)
