"""The strangers' state sets of a relay matrix: from its cache, from the state files shipped
beside their policies, or generated (episodes, then the reference replay) and saved."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path

import jax
import numpy as np

from relayjax import checkpoint
from relayjax.envs import Env
from relayjax.relay import generate, kernels
from relayjax.relay.matrix_agents import Agent
from relayjax.relay.matrix_cache import cached_states, copy_shipped_states, states_path
from relayjax.relay.protocol import Protocol
from relayjax.relay.states import StateSet, save_states


def pad_list(items: list, size: int) -> list:
    return items + [items[0]] * (size - len(items))


def ensure_states(
    env: Env,
    strangers: list[Agent],
    protocol: Protocol,
    out: Path,
    stack_size: dict[tuple, int],
    chunk_of: dict[tuple, int],
    max_batch: int,
    log: Callable[[str], None],
    timings: dict[str, float],
    overlap_compile: bool = True,
) -> dict[str, StateSet]:
    """State files of every stranger: loaded from the cache, or generated (grouped by
    architecture, padded to the matrix's stack size so the reference replay reuses the relay
    kernel's compiled shape) and saved. With `overlap_compile` the relay program compiles on a
    background thread during the generation, started once the generation program is lowered
    (`relay.sample_states(on_lowered=...)`). Adds to `timings` the seconds spent in the
    episodes' generation, waiting for that compile after it, and in the reference replay
    (compile included where not overlapped; each ends on the host); and, for the first
    generation, when its program was lowered / compiled / started and when the relay program
    was compiled (`generate_lowered_s`, ..., `relay_compiled_s`: seconds from its start)."""
    sets: dict[str, StateSet] = {}
    by_arch: dict[tuple, list[Agent]] = {}
    for a in strangers:
        by_arch.setdefault(checkpoint.arch_of(a.policy.meta), []).append(a)
    for arch, group in by_arch.items():
        size = stack_size[arch]
        compile_ahead = overlap_compile  # once per architecture: later parts hit jax's cache
        # canonical parts of the architecture's strangers (not of the missing ones): a resumed
        # run regenerates a part exactly as a fresh run would (row position changes floats)
        for lo in range(0, len(group), size):
            part = group[lo : lo + size]
            paths = [states_path(out, a, env, protocol) for a in part]
            shipped = copy_shipped_states(part, paths, env, protocol)
            if shipped:
                log(f"states of {shipped} stranger(s) from state files beside their policies")
            cached = [cached_states(p, env, log) for p in paths]
            if all(c is not None for c in cached):
                sets.update((a.sha256, c) for a, c in zip(part, cached, strict=True))
                continue
            log(f"generating controllable states for {len(part)} stranger(s)")
            made = _generate_part(
                env, part, protocol, size, chunk_of[arch], max_batch, timings, compile_ahead
            )
            compile_ahead = False
            for a, s, p, c in zip(part, made, paths, cached, strict=True):
                if c is not None:  # the part's other strangers are kept as they were cached
                    sets[a.sha256] = c
                    continue
                save_states(p, s)
                sets[a.sha256] = s
    return sets


def _generate_part(
    env: Env,
    part: list[Agent],
    protocol: Protocol,
    size: int,
    chunk: int,
    max_batch: int,
    timings: dict[str, float],
    compile_ahead: bool,
) -> list[StateSet]:
    """The state sets of one part of an architecture's strangers (at most `size` of them):
    their episodes, then their reference replay on a stack padded to `size`; each stamped with
    its stranger's provenance. `compile_ahead`: the relay program compiles on a background
    thread while the episodes run. Adds to `timings` as `ensure_states` says."""
    digests = [checkpoint.params_sha256(a.policy) for a in part]
    keys = jax.numpy.stack([generate.stranger_key(protocol, d) for d in digests])
    stack = checkpoint.stack_policies([a.policy for a in part])
    # the replay stack is padded to the matrix's stack size (padding strangers get no
    # states): the same compiled program as the test runs of this architecture, whose
    # compile runs on a background thread while the device plays the episodes
    padded = checkpoint.stack_policies(pad_list([a.policy for a in part], size))
    compiling: list[Future] = []  # started once the generation program is lowered

    def precompile() -> None:
        compiling.append(
            kernels.precompile_relay(env, padded, chunk, protocol.length, protocol.checkpoints)
        )

    t = time.perf_counter()
    sampled = generate.sample_states(
        env,
        stack,
        keys,
        protocol,
        max_batch,
        on_lowered=precompile if compile_ahead else None,
        # the first generation's compile timeline (the cold critical path)
        timings=None if "generate_lowered_s" in timings else timings,
    )
    timings["generate_s"] = timings.get("generate_s", 0.0) + time.perf_counter() - t
    if compiling:
        wait_from = time.perf_counter()
        compiled_at = compiling[0].result()
        wait = time.perf_counter() - wait_from
        timings["compile_wait_s"] = timings.get("compile_wait_s", 0.0) + wait
        timings["relay_compiled_s"] = compiled_at - t
    sets_in = sampled + [_empty_set(sampled[0])] * (size - len(part))
    t = time.perf_counter()
    replayed = generate.reference_replay(env, padded, sets_in, protocol, chunk)
    timings["replay_s"] = timings.get("replay_s", 0.0) + time.perf_counter() - t
    for a, s, d in zip(part, replayed[: len(part)], digests, strict=True):
        generate.stamp_provenance(
            s,
            env,
            a.policy.meta,
            agent=a.label,
            policy_file=str(a.path),
            policy_sha256=a.sha256,
            params_sha256=d,
        )
    return replayed[: len(part)]


def _empty_set(s: StateSet) -> StateSet:
    none = np.zeros(0, np.int64)
    return dataclasses.replace(
        s,
        snapshots=jax.tree.map(lambda x: np.asarray(x)[none], s.snapshots),
        episode=s.episode[none],
        time=s.time[none],
        rewards_after=s.rewards_after[none],
    )
