"""The jitted relay program, its static arguments and input layouts, and compiling programs
ahead on a background thread.

How it runs
-----------
Relay runs go through one jitted kernel: P stacked policies x B states as ONE flat batch of
P * B envs (the physics program is that of plain vectorised stepping at that batch; only the
policy MLPs are vmapped over the P params), restored from snapshots, stepped L steps by
`rollout.unroll`. Host loops feed it fixed [P, chunk] shapes (padding the last chunk), so a run
of any size compiles once per (architecture, P, chunk, L), and dispatch the next chunk before
reading the previous one back. A row's floats can depend on its position in the batch (seen on
the CPU at float-rounding level: SIMD lanes vs remainder), so callers that need bit-identical
reruns (relay_matrix's resume) keep the row layout canonical. A program's XLA compile can run on a
background thread while other work runs (`precompile_relay`): relay_matrix compiles the relay
program while the device plays the strangers' episodes. Generation itself is two programs: the
episodes' d0 starts (brax resets, each a forward pass) as snapshots, and the episodes played from
those restored starts; the second, larger one compiles on a thread while the first compiles and
runs, and neither carries a second copy of the physics. Tracing is Python and holds the GIL, so
programs traced on several threads take turns: the generation program, on a cold matrix's
critical path, is traced and lowered first, and the other two are traced during its compile.

On several devices (`jax.devices()`, every host's after `jax.distributed.initialize()`), each
relay chunk's state axis and each generation call's episode axis are split over them
(`relayjax.sharding`): the chunk is padded to a multiple of the device count and the kernel is
one jitted `shard_map` in which every device runs the same program on its share of the rows,
with no communication. Each device then runs the program at a smaller batch, which XLA may
compile differently (see above): on the CPU, short runs give the same terminations and steps of
failure as one device, returns up to rounding (tests/test_sharding.py), but over hundreds of steps
a chaotic env amplifies the rounding: the zoo's Walker2d matrix (L = 500) on 2 CPU devices
differs from 1 device's in the failure rate of 5 of its 12 pairs, by 1-2 of 50 states, and in
every pair's mean return, by up to 6%. A matrix is reproducible at a fixed device count; with
one device the kernels run exactly as before.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from typing import Any

import jax
import jax.numpy as jnp

from relayjax import checkpoint, rollout, sharding
from relayjax.checkpoint import PolicyStack
from relayjax.envs import Env, Snapshot

# Jitted kernels. Static arguments (env, architecture, sizes) are hashable, so jax's own cache
# keeps one compiled program per shape; the host loops (relayjax.relay.evaluate) keep shapes
# fixed to reuse it.


def grouped_act(arch: tuple, params: Any, normalizer: Any, groups: int) -> Callable:
    """obs [G * B, O] -> actions [G * B, A], rows g * B .. (g + 1) * B - 1 acting with policy g.

    The physics runs on one flat batch of G * B envs, exactly the program of plain vectorised
    stepping at that batch; only the policy networks are vmapped over the G stacked params."""
    act = checkpoint.act_of_arch(arch)

    def f(obs: jax.Array) -> jax.Array:
        o = obs.reshape((groups, -1) + obs.shape[1:])
        return jax.vmap(act)(params, normalizer, o).reshape((obs.shape[0], -1))

    return f


def flatten_lead(tree: Any, lead: int = 2) -> Any:
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[lead:]), tree)


def _relay_rows(
    params: Any,
    normalizer: Any,
    snaps: Snapshot,
    *,
    env: Env,
    arch: tuple,
    num_steps: int,
    checkpoints: tuple[int, ...],
) -> rollout.Unroll:
    """The relay program on [P, B] states (all of them, or one device's share of them)."""
    p, b = snaps.t.shape
    start = jax.vmap(env.restore)(flatten_lead(snaps))
    act = grouped_act(arch, params, normalizer, p)
    u = rollout.unroll(env, act, start, num_steps, checkpoints)
    per = lambda x: x.reshape(x.shape[:-1] + (p, b))  # noqa: E731
    return rollout.Unroll(
        ret=per(u.ret),
        length=per(u.length),
        terminated=per(u.terminated),
        ret_at=jnp.moveaxis(per(u.ret_at), 0, 1),
        ret_through_at=jnp.moveaxis(per(u.ret_through_at), 0, 1),
    )


@functools.partial(jax.jit, static_argnames=("env", "arch", "num_steps", "checkpoints", "mesh"))
def relay_kernel(
    params: Any,
    normalizer: Any,
    snaps: Snapshot,
    *,
    env: Env,
    arch: tuple,
    num_steps: int,
    checkpoints: tuple[int, ...],
    mesh: jax.sharding.Mesh | None = None,
) -> rollout.Unroll:
    """params / normalizer stacked [P]; snaps [P, B] (agent p runs from its own row of states)
    -> Unroll with [P, B] fields ([P, C, B] for ret_at / ret_through_at).

    With a `mesh` (relayjax.sharding.state_mesh) the state axis B (a multiple of the mesh size)
    is split over its devices: each runs the same program on [P, B / D] states, params
    replicated, with no communication; the outputs stay split along B."""
    run = functools.partial(
        _relay_rows, env=env, arch=arch, num_steps=num_steps, checkpoints=checkpoints
    )
    if mesh is None:
        return run(params, normalizer, snaps)
    rows = jax.sharding.PartitionSpec(None, sharding.STATE_AXIS)
    at = jax.sharding.PartitionSpec(None, None, sharding.STATE_AXIS)
    whole = jax.sharding.PartitionSpec()
    out = rollout.Unroll(ret=rows, length=rows, terminated=rows, ret_at=at, ret_through_at=at)
    # check_vma=False: MJX's solver has lax.conds whose branches mix per-device and replicated
    # values; every value here is per device anyway (no collectives), so nothing is lost
    split = jax.shard_map(
        run, mesh=mesh, in_specs=(whole, whole, rows), out_specs=out, check_vma=False
    )
    return split(params, normalizer, snaps)


def relay_statics(
    env: Env, meta: dict[str, Any], length: int, checkpoints: Sequence[int], mesh: Any
) -> dict[str, Any]:
    """The static arguments of `relay_kernel` for a stack and an L: one place, so that a
    program compiled ahead (`precompile_relay`) is the one the host loop then calls."""
    cps = tuple(sorted(set(int(c) for c in checkpoints) | {int(length)}))
    return dict(
        env=env, arch=checkpoint.arch_of(meta), num_steps=int(length), checkpoints=cps, mesh=mesh
    )


def precompile_relay(
    env: Env,
    stack: PolicyStack,
    rows: int,
    length: int,
    checkpoints: Sequence[int] = (),
    devices: Sequence[Any] | None = None,
) -> Future:
    """Compile, on a background thread, the relay program that
    `iter_relay_chunks(env, stack, ..., length, checkpoints, chunk=rows)` will run, so that its
    XLA compile (tens of seconds for Humanoid) overlaps other work, such as the strangers'
    episodes running on the device. The compiled program lands in jax's in-memory cache and the
    first chunk then starts at once. Returns a Future: `.result()` waits, re-raises any error
    and gives the `time.perf_counter()` at which the compile finished; wait for it before the
    first chunk, or that call compiles the same program a second time.

    On several `devices` (default: `jax.devices()`) it is the sharded program, at the layout
    iter_relay_chunks gives its inputs: params replicated, states split along their rows.
    """
    mesh = sharding.state_mesh(devices)
    lead = (len(stack), sharding.padded_size(int(rows), sharding.num_devices(mesh)))
    statics = relay_statics(env, stack.meta, length, checkpoints, mesh)
    params, normalizer = stack.params, stack.normalizer
    split = None
    if mesh is not None:
        whole, split = relay_placements(mesh)
        params, normalizer = abstract((params, normalizer), (), 0, whole)
    snaps = abstract(env.snapshot_spec(), lead, 0, split)
    return compile_in_background(
        "relay-precompile", relay_kernel, params, normalizer, snaps, **statics
    )


def abstract(tree: Any, lead: tuple[int, ...], drop: int = 0, placed: Any = None) -> Any:
    """The leaves' shapes and dtypes with their first `drop` axes replaced by `lead` (and, with
    `placed`, that sharding: an input's layout as a call on a mesh will see it)."""
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(lead + x.shape[drop:], x.dtype, sharding=placed), tree
    )


def replicated(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    """Whole on every device of the mesh (the relay programs' params and generation inputs)."""
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def relay_placements(mesh: jax.sharding.Mesh) -> tuple[Any, Any]:
    """The relay program's input layout on a mesh, for the host loop and the compile ahead
    alike: (params / normalizer replicated, states [P, B, ...] split along B)."""
    return replicated(mesh), sharding.leading_axis_sharding(mesh, ndim_before=1)


def compile_in_background(
    name: str, jitted: Any, *args: Any, lower_here: bool = False, **statics: Any
) -> Future:
    """XLA-compile `jitted` at these (abstract or concrete) arguments on a thread; the program
    lands in jax's in-memory cache, so a later call with the same signature runs at once.
    The XLA compile releases the GIL, so it overlaps the caller's own compiles and device work;
    the trace and lowering before it are Python and hold the GIL, so programs traced on several
    threads at once take turns. `lower_here` traces and lowers on the calling thread before the
    thread starts: a program on the critical path then reaches its XLA compile first. The
    Future's result is the `time.perf_counter()` at which the compile finished. The thread is
    not a daemon: a process that exits (an error, a budget stop) first lets the compile end,
    since a daemon thread killed inside XLA at the interpreter's exit aborts the process."""
    fut: Future = Future()
    lowered = None
    if lower_here:
        try:
            lowered = jitted.lower(*args, **statics)
        except BaseException as e:  # reported through the Future, as from the thread
            fut.set_exception(e)
            return fut

    def work() -> None:
        try:
            (lowered if lowered is not None else jitted.lower(*args, **statics)).compile()
            fut.set_result(time.perf_counter())
        except BaseException as e:  # handed to the waiting caller
            fut.set_exception(e)

    threading.Thread(target=work, name=name, daemon=False).start()
    return fut
