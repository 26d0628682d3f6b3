"""The relay failure-rate matrix of saved agents of one env (the paper's Table 1), as a CLI and
a Python API.

    python -m relayjax.relay_matrix runs/hopper/sac runs/hopper/td3 --out results/hopper

Every agent is a stranger (its controllable states are generated and replayed by itself: the
Reference column) and a test agent of every other stranger's states; `--test-only` agents are
only tested (e.g. STA agents against the original strangers, as in the paper's sec. 3.3).
Cell (B, A) = mean +- std over (stranger of group B, test agent of group A) pairs of the failure
rate, same-agent pairs excluded; the Reference column = mean +- std over the strangers of group B
of their own failure rate on their full sample. std is the population std (ddof = 0). Groups are
the policies' `algo` (or other meta keys, `--group-by`).

Output in --out:
  pairs.csv             one row per (stranger, test agent) pair, self pairs (the reference) too:
                        n_states, failure_rate, mean_return, failure_L<l>, return_L<l> for each L'
                        in --lengths, failure_ret_lt<thr> for each threshold (fractions, returns)
  strangers.csv         per stranger: states, reference failure, flagged and why, returns
  matrix_failure.{md,tex,csv}   failure rate (%), rows stranger group, columns Reference + test
  matrix_return.{md,tex,csv}    mean L-step return, same layout
  matrix_variants.{md,csv}      failure (%) for every L' and every return threshold
  heatmap_failure.png   the failure matrix as a heatmap
  summary.json          protocol, flagged strangers, timings, and "agents": each agent's label,
                        kind (relayjax policy, brax-ppo, brax-sac, module factory), file or
                        spec, sha256, and the file it came from with that file's sha256
  states/*.npz          state files (cache; `relayjax.relay.load_states`)
  pairs/*.npz           per-pair per-state results (cache)

Resumable: a state file is keyed by the stranger's file hash and the protocol; a pair result by
both agents' file hashes and the protocol. Both are written atomically as soon as they are done,
so a killed run continues where it stopped, losing at most the pairs of the chunk in flight.
A cached file that does not read back (damaged on disk, or not of this env) is moved aside, to
pairs.damaged/ or states.damaged/ beside its folder, with a one-line warning naming it, and
computed again.
A state file that ships with a policy (in `states/` beside it, named as in the cache: the zoo's
agents have theirs, `relayjax.zoo.add_states`) is taken instead of playing the stranger's
episodes; `--protocol zoo:ENV` (or an earlier run's --out) sets the protocol it was made with.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from relayjax import checkpoint
from relayjax.envs import Env
from relayjax.relay import evaluate
from relayjax.relay.matrix_agents import DEFAULT_GROUP_BY, Agent, load_agents
from relayjax.relay.matrix_cache import cached_pair_ok, pair_path, save_pair
from relayjax.relay.matrix_outputs import MatrixResult, collect
from relayjax.relay.matrix_states import ensure_states, pad_list
from relayjax.relay.protocol import Protocol
from relayjax.relay.results import RelayResult
from relayjax.relay.states import StateSet


def relay_matrix(
    paths: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    protocol: Protocol | None = None,
    *,
    test_only: Sequence[str | os.PathLike] = (),
    group_by: Sequence[str] = DEFAULT_GROUP_BY,
    keep_bad_strangers: bool = False,
    max_batch: int = 8192,
    agents_per_call: int | None = None,
    progress: bool = True,
    on_pair_done: Callable[[str, str], None] | None = None,
    write: bool = True,
    log: Callable[[str], None] | None = None,
    overlap_compile: bool = True,
    env_name: str | None = None,
) -> MatrixResult:
    """Compute (or continue) the relay matrix of the agents under `paths`, caching in `out`.

    protocol: the relay numbers (relayjax.relay.Protocol; default: the paper's).
    max_batch: envs per device call (agents x states); agents_per_call: test agents of one
      architecture run together (default: all of them).
    on_pair_done(stranger_label, test_label): called after each pair's result is on disk (a hook
      for progress reporting, or for tests that simulate a kill).
    overlap_compile: compile the relay program on a background thread while the strangers'
      episodes run (`relay.precompile_relay`); off, it compiles on first use.
    env_name: the env of external agents (`relayjax.external` specs) when no policy names it.
    Returns a MatrixResult and, with `write`, writes every output file into `out`.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    protocol = protocol or Protocol()
    t0 = time.perf_counter()
    env, agents = load_agents(paths, test_only, group_by, env_name)
    out = Path(out)
    strangers = [a for a in agents if a.stranger]
    if agents_per_call is not None and agents_per_call < 1:
        raise ValueError(f"agents_per_call = {agents_per_call}; allowed: None or an int >= 1")
    layout = stack_layout(agents, len(strangers), protocol, max_batch, agents_per_call)

    state_timings: dict[str, float] = {}
    sets = ensure_states(
        env,
        strangers,
        protocol,
        out,
        layout.stack_size,
        layout.chunk_of,
        max_batch,
        log,
        state_timings,
        overlap_compile,
    )
    t_states = time.perf_counter() - t0
    included = _included(strangers, sets, keep_bad_strangers, log)
    jobs, n_pending = pending_jobs(env, layout, included, sets, protocol, out, log)

    t1 = time.perf_counter()
    bar = _progress(n_pending, progress)
    done_runs = 0
    for job in jobs:
        done_runs = _run_job(
            env, job, layout, sets, protocol, out, bar, on_pair_done, t1, done_runs
        )
    bar.close()
    t_eval = time.perf_counter() - t1

    result = collect(env, agents, strangers, included, sets, protocol, out)
    result.timings.update(
        states_s=t_states,
        **state_timings,
        eval_s=t_eval,
        total_s=time.perf_counter() - t0,
        agent_state_runs=done_runs,
        env_steps=done_runs * protocol.length,
    )
    if write:
        result.write(out)
    return result


class StackLayout(NamedTuple):
    """The matrix's test stacks, per architecture: its agents, the stacks' size (every stack of
    an architecture padded to it) and the states per relay call."""

    by_arch: dict[tuple, list[Agent]]
    stack_size: dict[tuple, int]
    chunk_of: dict[tuple, int]


def stack_layout(
    agents: list[Agent],
    n_strangers: int,
    protocol: Protocol,
    max_batch: int,
    agents_per_call: int | None,
) -> StackLayout:
    """Test stacks per architecture, each padded to one size: one compiled relay program per
    architecture, shared with the reference replay of that architecture's strangers."""
    by_arch: dict[tuple, list[Agent]] = {}
    for a in agents:
        by_arch.setdefault(checkpoint.arch_of(a.policy.meta), []).append(a)
    stack_size = {k: min(agents_per_call or len(v), len(v)) for k, v in by_arch.items()}
    per_stranger = protocol.episodes_kept * protocol.states_per_episode
    if protocol.max_states is not None:
        per_stranger = min(per_stranger, protocol.max_states)
    # chunk: as many states as fit max_batch envs with the stack, evened out over the pooled
    # rows (5000 rows at most 819 a chunk -> 7 chunks of 715, not 6 of 819 and a padded one)
    total = max(1, n_strangers * per_stranger)
    chunk_of = {}
    for k in by_arch:
        most = max(1, max_batch // stack_size[k])
        chunk_of[k] = -(-total // -(-total // most))
    return StackLayout(by_arch, stack_size, chunk_of)


def _included(
    strangers: list[Agent],
    sets: dict[str, StateSet],
    keep_bad_strangers: bool,
    log: Callable[[str], None],
) -> list[Agent]:
    """The strangers whose states test agents get: all unflagged ones (all, with
    `keep_bad_strangers`); each flagged one is logged."""
    included = [a for a in strangers if keep_bad_strangers or not sets[a.sha256].flagged]
    for a in strangers:
        if sets[a.sha256].flagged:
            verb = "kept (--keep-bad-strangers)" if keep_bad_strangers else "left out"
            log(f"stranger {a.label} flagged, {verb}: {sets[a.sha256].meta.get('flag_reason')}")
    return included


class PairJob(NamedTuple):
    """One test stack's pending work: the strangers whose test rows it runs (`pool`, in the
    canonical layout) and, per stranger's sha256, the stack's agents whose pair is missing."""

    arch: tuple
    stack_agents: list[Agent]
    pool: list[Agent]
    missing: dict[str, list[Agent]]


def pending_jobs(
    env: Env,
    layout: StackLayout,
    included: list[Agent],
    sets: dict[str, StateSet],
    protocol: Protocol,
    out: Path,
    log: Callable[[str], None],
) -> tuple[list[PairJob], int]:
    """Pending pairs, per test stack, and how many (self pairs not counted).

    The test rows of all included strangers are pooled in one canonical layout, whatever is
    cached, and a run computes only the chunks that hold a missing pair: a row's floats depend
    on its position in the batch (even on a CPU, at float-rounding level), so this is what makes
    a resumed matrix bit-identical to an uninterrupted one."""
    jobs = []
    n_pending = 0
    for arch, group in layout.by_arch.items():
        size = layout.stack_size[arch]
        pool = [s for s in included if len(sets[s.sha256].test_indices(protocol))]
        for lo in range(0, len(group), size):
            stack_agents = group[lo : lo + size]
            missing: dict[str, list[Agent]] = {}
            for s in pool:
                m = []
                for t in stack_agents:
                    path = pair_path(out, s, t, env, protocol)
                    # a damaged cached pair is set aside and played again; a missing self pair
                    # is not (it is only a check of replay noise, written with the others)
                    if (t is not s or path.is_file()) and not cached_pair_ok(path, log):
                        m.append(t)
                if m:
                    missing[s.sha256] = m
                    n_pending += sum(t is not s for t in m)
            if missing:
                jobs.append(PairJob(arch, stack_agents, pool, missing))
    return jobs, n_pending


def _run_job(
    env: Env,
    job: PairJob,
    layout: StackLayout,
    sets: dict[str, StateSet],
    protocol: Protocol,
    out: Path,
    bar: Any,
    on_pair_done: Callable[[str, str], None] | None,
    t1: float,
    done_runs: int,
) -> int:
    """Runs the chunks of one test stack that hold a missing pair, writing each stranger's
    pairs as soon as its rows are done; returns `done_runs` (agent x state runs since `t1`, for
    the progress bar's rate) with this job's added."""
    arch, stack_agents, pool, missing = job
    chunk = layout.chunk_of[arch]
    stack = checkpoint.stack_policies(
        pad_list([a.policy for a in stack_agents], layout.stack_size[arch])
    )
    idx = [sets[s.sha256].test_indices(protocol) for s in pool]
    bounds = np.cumsum([0] + [len(i) for i in idx])
    pooled = jax.tree.map(
        lambda *xs: np.concatenate(xs),
        *[sets[s.sha256].snapshots.take(i) for s, i in zip(pool, idx, strict=True)],
    )
    parts: dict[int, list[RelayResult]] = {k: [] for k, s in enumerate(pool) if s.sha256 in missing}
    # the chunks that overlap a pending stranger's rows [bounds[k], bounds[k + 1])
    starts = sorted(
        {c for k in parts for c in range(bounds[k] // chunk * chunk, bounds[k + 1], chunk)}
    )
    chunks = evaluate.iter_relay_chunks(
        env, stack, pooled, protocol.length, protocol.checkpoints, chunk, starts=starts
    )
    for lo, hi, res in chunks:
        done_runs += len(stack_agents) * (hi - lo)
        for k in list(parts):
            a, b = max(lo, bounds[k]), min(hi, bounds[k + 1])
            if a >= b:
                continue
            parts[k].append(res.select(slice(a - lo, b - lo)))
            if b < bounds[k + 1]:
                continue
            # stranger k complete (chunks come in order): write its pairs
            s = pool[k]
            mine = RelayResult.concatenate(parts.pop(k), axis="states")
            for j, t in enumerate(stack_agents):
                # the self pair is not the reference (that is on the full sample): kept as
                # a check of replay noise inside the matrix batch
                if t is s or t in missing[s.sha256]:
                    save_pair(pair_path(out, s, t, env, protocol), s, t, idx[k], mine[j], protocol)
                if t is not s and t in missing[s.sha256]:
                    bar.update(1)
                    if on_pair_done is not None:
                        on_pair_done(s.label, t.label)
        rate = done_runs / max(time.perf_counter() - t1, 1e-9)
        bar.set_postfix_str(f"{rate:,.0f} states/s, {rate * protocol.length:,.0f} steps/s")
    return done_runs


def _progress(total: int, enabled: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="pair", desc="relay pairs", disable=not enabled)
