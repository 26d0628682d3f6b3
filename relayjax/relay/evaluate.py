"""Relay runs on the host: chunks of states fed to the relay kernel at fixed shapes, and
`relay_evaluate`, every test policy from every state."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import checkpoint, rollout, sharding
from relayjax.checkpoint import Policy, PolicyStack
from relayjax.envs import Env, Snapshot, make_env
from relayjax.relay import kernels
from relayjax.relay.results import RelayResult
from relayjax.relay.shapes import check_fits, check_states
from relayjax.relay.states import snap_numpy


def _pad_rows(arrays: dict[str, np.ndarray], idx: np.ndarray, size: int) -> dict[str, np.ndarray]:
    # pad a chunk by repeating its first row: keeps one compiled shape; padded rows are dropped
    if len(idx) < size:
        idx = np.concatenate([idx, np.full(size - len(idx), idx[0] if len(idx) else 0)])
    return {k: v[idx] for k, v in arrays.items()}


def default_chunk(num_agents: int, num_rows: int, max_batch: int) -> int:
    return max(1, min(max_batch // max(num_agents, 1), max(num_rows, 1)))


def iter_relay_chunks(
    env: Env,
    stack: PolicyStack,
    states: Snapshot | Sequence[Snapshot],
    length: int,
    checkpoints: Sequence[int] = (),
    chunk: int | None = None,
    max_batch: int = 8192,
    starts: Sequence[int] | None = None,
    devices: Sequence[Any] | None = None,
) -> Iterator[tuple[int, int, RelayResult]]:
    """Relay runs in chunks: yields (start, stop, RelayResult [P, stop - start]) in order.

    `states` is one batched Snapshot [N] that every agent of the stack starts from (a grid), or a
    list of P Snapshots, agent p starting from its own states (the reference replay of several
    strangers at once; rows past an agent's own count are padding, sliced off by the caller).
    Every call of the kernel sees [P, chunk] states, so a run of any size is one compiled
    program; the next chunk is dispatched before the previous one is read back so that the
    device never waits on the host. `starts` (default: every chunk) runs only the chunks that
    begin at those rows, in the order given.

    On several `devices` (default: `jax.devices()`) each chunk's state axis is split over them
    (relayjax.sharding): the kernel sees [P, chunk'] states, chunk' = chunk rounded up to a
    multiple of the device count (the extra rows are padding, dropped). On one device the
    kernel runs as it always did.
    """
    check_fits(env, stack.meta, ", ".join(stack.names))
    p = len(stack)
    per_agent = not isinstance(states, Snapshot)
    if per_agent:
        if len(states) != p:
            raise ValueError(f"{len(states)} state sets for {p} agents; need one per agent")
        for s in states:
            check_states(env, s)
        sizes = [len(s) for s in states]
        n = max(sizes)
        # an agent with no states of its own runs padding rows (another agent's), sliced off
        filler = next((s for s in states if len(s)), states[0])
        arrays = [snap_numpy(s if len(s) else filler) for s in states]
    else:
        check_states(env, states)
        arrays = [snap_numpy(states)]
        n = len(states)
    if n == 0:
        return
    chunk = chunk or default_chunk(p, n, max_batch)
    mesh = sharding.state_mesh(devices)
    statics = kernels.relay_statics(env, stack.meta, length, checkpoints, mesh)
    cps = statics["checkpoints"]
    rows_per_call = sharding.padded_size(chunk, sharding.num_devices(mesh))
    params, normalizer = stack.params, stack.normalizer
    if mesh is not None:
        whole, split = kernels.relay_placements(mesh)
        params, normalizer = jax.device_put((params, normalizer), whole)

    def launch(lo: int) -> rollout.Unroll:
        hi = min(lo + chunk, n)
        if per_agent:
            pairs = zip(arrays, sizes, strict=True)
            rows = [_pad_rows(a, np.arange(lo, min(hi, na)), rows_per_call) for a, na in pairs]
            batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
        else:
            one = _pad_rows(arrays[0], np.arange(lo, hi), rows_per_call)
            batch = {k: np.broadcast_to(v, (p,) + v.shape) for k, v in one.items()}
        if mesh is None:
            snaps = Snapshot(**{k: jnp.asarray(v) for k, v in batch.items()})
        else:  # straight from the host to each device's share of the rows
            snaps = Snapshot(**jax.device_put(batch, split))
        return kernels.relay_kernel(params, normalizer, snaps, **statics)

    starts = list(range(0, n, chunk)) if starts is None else [int(x) for x in starts]
    if not starts:
        return
    pending = launch(starts[0])
    for j, lo in enumerate(starts):
        current = pending
        if j + 1 < len(starts):
            pending = launch(starts[j + 1])
        hi = min(lo + chunk, n)
        u = jax.tree.map(lambda x, w=hi - lo: sharding.to_host(x)[..., :w], current)
        yield lo, hi, RelayResult(u.terminated, u.length, u.ret, u.ret_at, u.ret_through_at, cps)


def relay_evaluate(
    policies: PolicyStack | Sequence[Policy],
    states: Snapshot,
    L: int = 500,
    *,
    env: Env | None = None,
    checkpoints: Sequence[int] = (50, 100, 200, 500),
    max_batch: int = 8192,
    chunk: int | None = None,
    devices: Sequence[Any] | None = None,
) -> RelayResult:
    """Every test policy takes over from every state and plays L steps.

    policies: a PolicyStack, or a list of policies (grouped into stacks by architecture
      automatically; results come back in the list's order).
    states: a batched Snapshot [N] (e.g. `load_states(f).snapshots`).
    Returns a RelayResult with [P, N] fields ([P, C, N] for returns at the checkpoints, the
    checkpoints being those <= L, and L). States are run in chunks of `chunk` (default: as many
    as fit `max_batch` envs with the P agents), so any N fits in memory. On several `devices`
    (default: all of them) each chunk's states are split over the devices.
    """
    cps = tuple(c for c in checkpoints if c <= L)
    if isinstance(policies, PolicyStack):
        stacks, order = [policies], None
    else:
        groups = group_by_arch(list(policies))
        stacks = [checkpoint.stack_policies([policies[i] for i in g]) for g in groups]
        order = np.argsort(np.concatenate([np.asarray(g) for g in groups]), kind="stable")
    if env is None:
        env = make_env(stacks[0].meta["env"])
    parts = []
    for st in stacks:
        chunks = [
            r
            for _, _, r in iter_relay_chunks(
                env, st, states, L, cps, chunk, max_batch, devices=devices
            )
        ]
        if not chunks:
            raise ValueError("no states to evaluate")
        parts.append(RelayResult.concatenate(chunks, axis="states"))
    result = RelayResult.concatenate(parts, axis="agents")
    return result if order is None else result[order]


def group_by_arch(policies: Sequence[Policy]) -> list[list[int]]:
    """Indices of `policies` grouped by architecture (first-appearance order)."""
    groups: dict[tuple, list[int]] = {}
    for i, p in enumerate(policies):
        groups.setdefault(checkpoint.arch_of(p.meta), []).append(i)
    return list(groups.values())
