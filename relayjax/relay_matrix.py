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

import argparse
import dataclasses
import json
import math
import os
import sys
import time
import zipfile
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import jax
import numpy as np

from relayjax import atomic, checkpoint, compile_cache, external, outputs, relay, sharding, suites
from relayjax.checkpoint import Policy
from relayjax.envs import Env, make_env
from relayjax.relay import Protocol, RelayResult, StateSet
from relayjax.tables import Table, write_csv
from relayjax.zoo import specs as zoo_specs

# `method` (written by relayjax.train) is the algorithm, or "sta" / "naive" for SAC trained with
# those reset sources: the columns of the paper's tables 1 and 4
DEFAULT_GROUP_BY = ("method",)
_ALGO_ORDER = (
    "sac",
    "naive",
    "sta",
    "td3",
    "ppo",
    "sappo",
    "sa_ppo",
    "sa-ppo",
    "atla",
    "atla_ppo",
    "atla-ppo",
)
PAIRS_FORMAT = "relayjax.pair/1"


@dataclasses.dataclass
class Agent:
    """One policy file taking part in the matrix."""

    path: Path
    sha256: str
    policy: Policy
    label: str  # unique display name
    group: str  # its row / column in the matrix
    stranger: bool  # False for test-only agents

    @property
    def key(self) -> str:
        return self.sha256[:16]

    def provenance(self) -> dict[str, Any]:
        """What summary.json's "agents" records of the agent: label, group, whether a stranger,
        file (or spec), sha256 (its identity in the caches), and `external.provenance`'s kind
        and source file with that file's own sha256."""
        return {
            "label": self.label,
            "group": self.group,
            "stranger": self.stranger,
            "file": str(self.path),
            "sha256": self.sha256,
            **external.provenance(self.policy.meta, self.path, self.sha256),
        }


def group_sort_key(group: str) -> tuple:
    """Tables list methods in the paper's order (SAC, naive, STA, TD3, PPO, ...), others after."""
    base = group.split("+")[0].lower()
    return (_ALGO_ORDER.index(base) if base in _ALGO_ORDER else len(_ALGO_ORDER), group)


def parse_group_by(text: str) -> tuple[str, ...]:
    """`--group-by method,seed` -> ("method", "seed"): the meta keys that name an agent's group."""
    return tuple(k.strip() for k in text.split(",") if k.strip())


def load_agents(
    paths: Sequence[str | os.PathLike],
    test_only: Sequence[str | os.PathLike] = (),
    group_by: Sequence[str] = DEFAULT_GROUP_BY,
    env_name: str | None = None,
) -> tuple[Env, list[Agent]]:
    """Policy files (or directories searched recursively), zoo specs and external agent specs
    (`relayjax.external`: brax-ppo:PATH, MODULE:FUNCTION, ...) -> the env and the agents.
    External agents play in the env of the others, or `env_name`'s.

    Raises ValueError / FileNotFoundError with a one-line message for unknown files, files that
    are not policies, policies of several envs, and policies whose sizes do not fit the env.
    """
    if not paths:
        raise ValueError("no agents given: pass run directories or .policy files")
    given = [(p, True) for p in paths] + [(p, False) for p in test_only]
    theirs = [(str(p), st) for p, st in given if external.is_spec(p)]
    entries = []
    for stranger in (True, False):
        ours = [p for p, st in given if st is stranger and not external.is_spec(p)]
        entries += [(f, stranger) for f in checkpoint.find_policies(ours)]
    agents: list[Agent] = []
    seen: dict[str, Agent] = {}

    def add(path: Any, sha: str, is_stranger: bool, load: Callable[[], Policy]) -> None:
        if sha in seen:  # the same file twice (e.g. a directory and a file in it): once
            seen[sha].stranger |= is_stranger
            return
        pol = load()
        parts = [str(pol.meta[k]) for k in group_by if pol.meta.get(k) not in (None, "")]
        if not parts and tuple(group_by) == DEFAULT_GROUP_BY and pol.meta.get("algo"):
            parts = [str(pol.meta["algo"])]  # policies exported before `method` existed
        if not parts:
            raise ValueError(f"{path}: meta has none of the --group-by keys {list(group_by)}")
        a = Agent(Path(path), sha, pol, pol.name, "+".join(parts), is_stranger)
        seen[sha] = a
        agents.append(a)

    for path, is_stranger in entries:
        add(path, relay.file_sha256(path), is_stranger, lambda p=path: checkpoint.load_policy(p))
    envs: dict[str, list[str]] = {}
    for a in agents:
        envs.setdefault(str(a.policy.meta.get("env")), []).append(a.path.name)
    if env_name is not None and theirs:
        envs.setdefault(env_name, []).append("--env")
    if len(envs) > 1:
        desc = "; ".join(
            f"{e} ({len(v)}: {', '.join(v[:3])}{', ...' if len(v) > 3 else ''})"
            for e, v in envs.items()
        )
        raise ValueError(f"policies are for different envs: {desc}; give one env at a time")
    if not envs:
        raise ValueError("only external agents: name their env (--env ENV)")
    env = make_env(next(iter(envs)))
    for spec, is_stranger in theirs:
        pol, sha = external.load_spec(spec, env)
        add(spec, sha, is_stranger, lambda pol=pol: pol)
    for a in agents:
        m = a.policy.meta
        sizes = (("obs_size", relay.env_obs_size(env)), ("action_size", env.action_size))
        for k, want in sizes:
            if m.get(k) != want:
                raise ValueError(
                    f"{a.path}: policy has {k} {m.get(k)!r} but env {env.name} has {want}"
                )
    # unique labels: a name seen twice gets its hash appended
    counts: dict[str, int] = {}
    for a in agents:
        counts[a.label] = counts.get(a.label, 0) + 1
    for a in agents:
        if counts[a.label] > 1:
            a.label = f"{a.label}@{a.sha256[:8]}"
    if not any(a.stranger for a in agents):
        raise ValueError("no stranger agents: every agent was given with --test-only")
    return env, agents


# --------------------------------------------------------------------------------------------
# Caches


def states_file_name(policy_name: str, policy_sha256: str, states_digest: str) -> str:
    """The cache's name of a stranger's state file (the zoo ships its files by it too)."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in policy_name)
    return f"{safe}.{policy_sha256[:16]}.{states_digest}.npz"


def states_path(out: Path, agent: Agent, env: Env, protocol: Protocol) -> Path:
    name = states_file_name(agent.policy.name, agent.sha256, protocol.states_digest(env.name))
    return out / "states" / name


def pair_path(out: Path, stranger: Agent, test: Agent, env: Env, protocol: Protocol) -> Path:
    return out / "pairs" / f"{stranger.key}-{test.key}-{protocol.pairs_digest(env.name)}.npz"


def _save_pair(
    path: Path, stranger: Agent, test: Agent, idx: np.ndarray, res: RelayResult, proto: Protocol
) -> None:
    meta = {
        "format": PAIRS_FORMAT,
        "stranger": stranger.label,
        "test": test.label,
        "stranger_sha256": stranger.sha256,
        "test_sha256": test.sha256,
        "checkpoints": list(res.checkpoints),
        "protocol": proto.to_dict(),
    }
    arrays = {"state_index": idx.astype(np.int32), **res.to_arrays()}
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.savez(path, arrays)


_PAIR_HINT = "; delete it and rerun to play the pair again"


def load_pair(path: Path) -> tuple[np.ndarray, RelayResult]:
    """A cached pair file: the stranger's state indices the test agent played [S] and its
    relay results on them; ValueError naming the file where it is damaged."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays["meta"]))
        return arrays["state_index"], RelayResult.from_arrays(arrays, meta["checkpoints"])
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        why = " ".join(str(e).split()) or type(e).__name__
        raise ValueError(f"{path}: damaged cached pair ({why}){_PAIR_HINT}") from None


def set_aside(path: Path, why: str, log: Callable[[str], None]) -> Path:
    """Moves a damaged cache file into `<its folder>.damaged/` beside its folder (kept for a
    look, out of the cache's way) and logs one line naming it; returns where it went."""
    dst = path.parent.with_name(path.parent.name + ".damaged") / path.name
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.replace(path, dst)
    log(f"warning: {' '.join(why.split())}; moved to {dst}, computing it again")
    return dst


def _cached_pair_ok(path: Path, log: Callable[[str], None]) -> bool:
    """Whether a readable pair result is cached at `path`; a damaged one is set aside."""
    if not path.is_file():
        return False
    try:
        load_pair(path)
    except ValueError as e:
        set_aside(path, str(e).removesuffix(_PAIR_HINT), log)
        return False
    return True


def _cached_states(path: Path, env: Env, log: Callable[[str], None]) -> StateSet | None:
    """The cached state file at `path`, None where there is none; a damaged one (unreadable, or
    not of this env) is set aside, to be generated again."""
    if not path.is_file():
        return None
    try:
        return relay.load_states(path, env)
    except ValueError as e:
        set_aside(path, f"damaged cached states: {e}", log)
        return None


def _pad_list(items: list, size: int) -> list:
    return items + [items[0]] * (size - len(items))


def _ensure_states(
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
            shipped = _copy_shipped_states(part, paths, env, protocol)
            if shipped:
                log(f"states of {shipped} stranger(s) from state files beside their policies")
            cached = [_cached_states(p, env, log) for p in paths]
            if all(c is not None for c in cached):
                sets.update((a.sha256, c) for a, c in zip(part, cached, strict=True))
                continue
            log(f"generating controllable states for {len(part)} stranger(s)")
            digests = [checkpoint.params_sha256(a.policy) for a in part]
            keys = jax.numpy.stack([relay.stranger_key(protocol, d) for d in digests])
            stack = checkpoint.stack_policies([a.policy for a in part])
            # the replay stack is padded to the matrix's stack size (padding strangers get no
            # states): the same compiled program as the test runs of this architecture, whose
            # compile runs on a background thread while the device plays the episodes
            padded = checkpoint.stack_policies(_pad_list([a.policy for a in part], size))
            compiling: list[Future] = []  # started once the generation program is lowered

            def precompile(padded=padded, arch=arch, into=compiling) -> None:
                into.append(
                    relay.precompile_relay(
                        env, padded, chunk_of[arch], protocol.length, protocol.checkpoints
                    )
                )

            t = time.perf_counter()
            sampled = relay.sample_states(
                env,
                stack,
                keys,
                protocol,
                max_batch,
                on_lowered=precompile if compile_ahead else None,
                # the first generation's compile timeline (the cold critical path)
                timings=None if "generate_lowered_s" in timings else timings,
            )
            compile_ahead = False
            timings["generate_s"] = timings.get("generate_s", 0.0) + time.perf_counter() - t
            if compiling:
                wait_from = time.perf_counter()
                compiled_at = compiling[0].result()
                wait = time.perf_counter() - wait_from
                timings["compile_wait_s"] = timings.get("compile_wait_s", 0.0) + wait
                timings["relay_compiled_s"] = compiled_at - t
            sets_in = sampled + [_empty_set(sampled[0])] * (size - len(part))
            t = time.perf_counter()
            replayed = relay.reference_replay(env, padded, sets_in, protocol, chunk_of[arch])
            timings["replay_s"] = timings.get("replay_s", 0.0) + time.perf_counter() - t
            for a, s, p, d, c in zip(
                part, replayed[: len(part)], paths, digests, cached, strict=True
            ):
                if c is not None:  # the part's other strangers are kept as they were cached
                    sets[a.sha256] = c
                    continue
                relay.stamp_provenance(
                    s,
                    env,
                    a.policy.meta,
                    agent=a.label,
                    policy_file=str(a.path),
                    policy_sha256=a.sha256,
                    params_sha256=d,
                )
                relay.save_states(p, s)
                sets[a.sha256] = s
    return sets


def shipped_states_path(agent: Agent, env: Env, protocol: Protocol) -> Path:
    """Where a state file shipped with a policy lies: in `states/` beside the policy file, named
    as in a matrix's cache (the zoo ships its agents' states so; `relayjax.zoo.add_states`)."""
    return states_path(agent.path.parent, agent, env, protocol)


def _copy_shipped_states(part: list[Agent], paths: list[Path], env: Env, protocol: Protocol) -> int:
    """Copies into the cache (`paths`) the shipped state files of the part's strangers that have
    one for this protocol and no cached file yet; returns how many."""
    n = 0
    for a, p in zip(part, paths, strict=True):
        src = shipped_states_path(a, env, protocol)
        if p.is_file() or not src.is_file():
            continue
        s = relay.load_states(src, env)
        if s.meta.get("policy_sha256") != a.sha256:
            raise ValueError(f"{src}: a state file of another policy than {a.path}")
        s.meta["policy_file"] = str(a.path)
        relay.save_states(p, s)
        n += 1
    return n


def _empty_set(s: StateSet) -> StateSet:
    none = np.zeros(0, np.int64)
    return dataclasses.replace(
        s,
        snapshots=jax.tree.map(lambda x: np.asarray(x)[none], s.snapshots),
        episode=s.episode[none],
        time=s.time[none],
        rewards_after=s.rewards_after[none],
    )


# --------------------------------------------------------------------------------------------
# Metrics and tables


def pair_metrics(res: RelayResult | None, protocol: Protocol) -> dict[str, float]:
    """The per-pair numbers of pairs.csv (failure rates as fractions) from per-state results."""
    n = 0 if res is None else int(res.terminated.shape[-1])
    out: dict[str, float] = {"n_states": n}
    nan = float("nan")
    mean = lambda x: float(np.mean(x)) if n else nan  # noqa: E731
    out["failure_rate"] = mean(res.failed()) if n else nan
    out["mean_return"] = mean(res.returns()) if n else nan
    out["mean_return_through"] = mean(res.returns_through()) if n else nan
    for ell in protocol.lengths:
        out[f"failure_L{ell}"] = mean(res.failed(ell)) if n else nan
        out[f"return_L{ell}"] = mean(res.returns(ell)) if n else nan
    for thr in protocol.thresholds:
        out[f"failure_ret_lt{_num(thr)}"] = mean(res.failed_by_return(thr)) if n else nan
    return out


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else str(x)


def aggregate(
    pairs: list[dict[str, Any]],
    strangers: list[dict[str, Any]],
    metric: str,
    title: str,
    scale: float = 1.0,
    test_groups: Sequence[str] | None = None,
) -> Table:
    """Mean +- std of `metric` over pairs by (stranger group, test group); the Reference column
    from the included strangers' self pairs."""
    rows = sorted({s["group"] for s in strangers if s["included"]}, key=group_sort_key)
    groups = test_groups or sorted({p["test_group"] for p in pairs}, key=group_sort_key)
    cols = ["Reference", *groups]
    vals: dict[tuple[int, int], list[float]] = {}
    for p in pairs:
        if p["stranger_group"] not in rows:
            continue
        i = rows.index(p["stranger_group"])
        j = 0 if p["self"] else 1 + groups.index(p["test_group"])
        v = p[metric]
        if v is not None and math.isfinite(v):
            vals.setdefault((i, j), []).append(float(v))
    shape = (len(rows), len(cols))
    mean, std, n = np.full(shape, np.nan), np.full(shape, np.nan), np.zeros(shape, int)
    for (i, j), v in vals.items():
        mean[i, j], std[i, j], n[i, j] = np.mean(v), np.std(v), len(v)
    return Table(title, metric, rows, cols, mean, std, n, scale)


@dataclasses.dataclass
class MatrixResult:
    """Everything relay_matrix computed: per-pair rows, per-stranger rows, aggregated tables."""

    protocol: Protocol
    env: str
    pairs: list[dict[str, Any]]
    strangers: list[dict[str, Any]]
    failure: Table
    returns: Table
    variants: list[Table]
    timings: dict[str, float]
    agents: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # Agent.provenance

    def pair(self, stranger: str, test: str) -> dict[str, Any]:
        for p in self.pairs:
            if p["stranger"] == stranger and p["test"] == test:
                return p
        raise KeyError(f"no pair ({stranger!r}, {test!r})")

    def write(self, out: str | os.PathLike, heatmap: bool = True) -> None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_csv(out / "pairs.csv", self.pairs)
        write_csv(out / "strangers.csv", self.strangers)
        for name, t in (("failure", self.failure), ("return", self.returns)):
            (out / f"matrix_{name}.md").write_text(t.markdown())
            (out / f"matrix_{name}.tex").write_text(t.latex())
            write_csv(out / f"matrix_{name}.csv", t.csv_rows())
        (out / "matrix_variants.md").write_text("\n".join(t.markdown() for t in self.variants))
        long = []
        for t in self.variants:
            for r in t.csv_rows():
                for c in t.cols:
                    long.append(
                        {
                            "metric": t.metric,
                            "stranger": r["stranger"],
                            "test": c,
                            "mean": r[c],
                            "std": r[f"{c}_std"],
                            "n": r[f"{c}_n"],
                        }
                    )
        write_csv(out / "matrix_variants.csv", long)
        summary = {
            "env": self.env,
            "protocol": self.protocol.to_dict(),
            "flagged": [s["stranger"] for s in self.strangers if s["flagged"]],
            "excluded": [s["stranger"] for s in self.strangers if not s["included"]],
            "n_pairs": sum(not p["self"] for p in self.pairs),
            "agents": self.agents,
            "timings_s": self.timings,
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True))
        if heatmap:
            plot_heatmap(self.failure, out / "heatmap_failure.png")


def plot_heatmap(table: Table, path: str | os.PathLike) -> None:
    """The failure matrix as an annotated heatmap (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r, c = table.mean.shape
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * c, 1.0 + 0.6 * r))
    im = ax.imshow(table.scale * table.mean, cmap="Reds", vmin=0, vmax=100, aspect="auto")
    ax.set_xticks(range(c), table.cols)
    ax.set_yticks(range(r), table.rows)
    ax.set_xlabel("test agent")
    ax.set_ylabel("stranger")
    ax.axvline(0.5, color="k", lw=1)
    for i in range(r):
        for j in range(c):
            ax.text(
                j, i, table.cell(i, j).replace(" ± ", "\n± "), ha="center", va="center", fontsize=8
            )
    fig.colorbar(im, ax=ax, label="failure rate (%)")
    ax.set_title(table.title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# The run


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

    # Test stacks per architecture, each padded to one size: one compiled relay program per
    # architecture, shared with the reference replay of that architecture's strangers.
    by_arch: dict[tuple, list[Agent]] = {}
    for a in agents:
        by_arch.setdefault(checkpoint.arch_of(a.policy.meta), []).append(a)
    stack_size = {k: min(agents_per_call or len(v), len(v)) for k, v in by_arch.items()}
    per_stranger = protocol.episodes_kept * protocol.states_per_episode
    if protocol.max_states is not None:
        per_stranger = min(per_stranger, protocol.max_states)
    # chunk: as many states as fit max_batch envs with the stack, evened out over the pooled
    # rows (5000 rows at most 819 a chunk -> 7 chunks of 715, not 6 of 819 and a padded one)
    total = max(1, len(strangers) * per_stranger)
    chunk_of = {}
    for k in by_arch:
        most = max(1, max_batch // stack_size[k])
        chunk_of[k] = -(-total // -(-total // most))

    state_timings: dict[str, float] = {}
    sets = _ensure_states(
        env,
        strangers,
        protocol,
        out,
        stack_size,
        chunk_of,
        max_batch,
        log,
        state_timings,
        overlap_compile,
    )
    t_states = time.perf_counter() - t0
    included = [a for a in strangers if keep_bad_strangers or not sets[a.sha256].flagged]
    for a in strangers:
        if sets[a.sha256].flagged:
            verb = "kept (--keep-bad-strangers)" if keep_bad_strangers else "left out"
            log(f"stranger {a.label} flagged, {verb}: {sets[a.sha256].meta.get('flag_reason')}")

    # Pending pairs, per test stack. The test rows of all included strangers are pooled in one
    # canonical layout, whatever is cached, and a run computes only the chunks that hold a missing
    # pair: a row's floats depend on its position in the batch (even on a CPU, at float-rounding
    # level), so this is what makes a resumed matrix bit-identical to an uninterrupted one.
    jobs = []
    n_pending = 0
    for arch, group in by_arch.items():
        size = stack_size[arch]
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
                    if (t is not s or path.is_file()) and not _cached_pair_ok(path, log):
                        m.append(t)
                if m:
                    missing[s.sha256] = m
                    n_pending += sum(t is not s for t in m)
            if missing:
                jobs.append((arch, stack_agents, pool, missing))

    t1 = time.perf_counter()
    bar = _progress(n_pending, progress)
    done_runs = 0
    for arch, stack_agents, pool, missing in jobs:
        chunk = chunk_of[arch]
        stack = checkpoint.stack_policies(
            _pad_list([a.policy for a in stack_agents], stack_size[arch])
        )
        idx = [sets[s.sha256].test_indices(protocol) for s in pool]
        bounds = np.cumsum([0] + [len(i) for i in idx])
        pooled = jax.tree.map(
            lambda *xs: np.concatenate(xs),
            *[sets[s.sha256].snapshots.take(i) for s, i in zip(pool, idx, strict=True)],
        )
        parts: dict[int, list[RelayResult]] = {
            k: [] for k, s in enumerate(pool) if s.sha256 in missing
        }
        # the chunks that overlap a pending stranger's rows [bounds[k], bounds[k + 1])
        starts = sorted(
            {c for k in parts for c in range(bounds[k] // chunk * chunk, bounds[k + 1], chunk)}
        )
        chunks = relay.iter_relay_chunks(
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
                        _save_pair(
                            pair_path(out, s, t, env, protocol), s, t, idx[k], mine[j], protocol
                        )
                    if t is not s and t in missing[s.sha256]:
                        bar.update(1)
                        if on_pair_done is not None:
                            on_pair_done(s.label, t.label)
            rate = done_runs / max(time.perf_counter() - t1, 1e-9)
            bar.set_postfix_str(f"{rate:,.0f} states/s, {rate * protocol.length:,.0f} steps/s")
    bar.close()
    t_eval = time.perf_counter() - t1

    result = _collect(env, agents, strangers, included, sets, protocol, out)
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


def _progress(total: int, enabled: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="pair", desc="relay pairs", disable=not enabled)


def _collect(
    env: Env,
    agents: list[Agent],
    strangers: list[Agent],
    included: list[Agent],
    sets: dict[str, StateSet],
    protocol: Protocol,
    out: Path,
) -> MatrixResult:
    pairs: list[dict[str, Any]] = []
    stranger_rows: list[dict[str, Any]] = []
    for s in strangers:
        st = sets[s.sha256]
        inc = s in included
        ref = pair_metrics(st.reference, protocol)
        selfp = pair_path(out, s, s, env, protocol)
        recheck = pair_metrics(load_pair(selfp)[1], protocol) if selfp.is_file() else None
        stranger_rows.append(
            {
                "stranger": s.label,
                "group": s.group,
                "included": inc,
                "flagged": st.flagged,
                "flag_reason": st.meta.get("flag_reason", ""),
                "n_states": len(st),
                "n_test_states": int(len(st.test_indices(protocol))) if len(st) else 0,
                "reference_failure_rate": ref["failure_rate"],
                "reference_return": ref["mean_return"],
                # the stranger again on its passed states, inside the matrix batch: > 0 only where
                # replays are not bit-exact (GPU batch shapes); a measure of that noise
                "self_recheck_failure_rate": recheck["failure_rate"] if recheck else float("nan"),
                "mean_episode_return": st.meta.get("mean_episode_return"),
                "mean_kept_return": st.meta.get("mean_kept_return"),
                "file": str(s.path),
            }
        )
        if not inc:
            continue
        pairs.append(_pair_row(s, s, True, ref))
        for t in agents:
            if t is s:
                continue
            path = pair_path(out, s, t, env, protocol)
            res = load_pair(path)[1] if path.is_file() else None
            pairs.append(_pair_row(s, t, False, pair_metrics(res, protocol)))
    groups = sorted({a.group for a in agents}, key=group_sort_key)
    tab = lambda metric, title, scale=1.0: aggregate(  # noqa: E731
        pairs, stranger_rows, metric, title, scale, groups
    )
    lf = f"L = {protocol.length}"
    failure = tab("failure_rate", f"{env.name}: relay failure rate (%), {lf}", 100.0)
    returns = tab("mean_return", f"{env.name}: mean {protocol.length}-step return")
    variants = [
        tab(f"failure_L{ell}", f"{env.name}: failure rate (%) within L = {ell}", 100.0)
        for ell in protocol.lengths
    ]
    variants += [
        tab(
            f"failure_ret_lt{_num(thr)}",
            f"{env.name}: failure = {protocol.length}-step return < {_num(thr)} (%)",
            100.0,
        )
        for thr in protocol.thresholds
    ]
    provenance = [a.provenance() for a in agents]
    return MatrixResult(
        protocol, env.name, pairs, stranger_rows, failure, returns, variants, {}, provenance
    )


def _pair_row(s: Agent, t: Agent, is_self: bool, metrics: dict[str, float]) -> dict[str, Any]:
    return {
        "stranger": s.label,
        "stranger_group": s.group,
        "test": t.label,
        "test_group": t.group,
        "self": is_self,
        **metrics,
        "stranger_file": str(s.path),
        "test_file": str(t.path),
    }


# --------------------------------------------------------------------------------------------
# CLI


def load_protocol(source: str | os.PathLike) -> Protocol:
    """A protocol from `zoo:ENV` (the one the zoo's state files were made with), a matrix's
    output directory or its summary.json, or a JSON file of Protocol's fields."""
    if zoo_specs.is_spec(source):
        env = str(source)[len(zoo_specs.PREFIX) :]
        return Protocol(**zoo_specs.protocol_fields(env))
    path = Path(source)
    if path.is_dir():
        path = path / "summary.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"--protocol {source}: no such file; allowed: zoo:ENV, a relay_matrix output "
            "directory, its summary.json, or a JSON file of protocol fields"
        )
    try:
        d = json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"--protocol {path}: not valid json ({e})") from None
    d = d.get("protocol", d) if isinstance(d, dict) else d
    if not isinstance(d, dict):
        raise ValueError(f"--protocol {path}: not a json object of protocol fields")
    fields = {f.name for f in dataclasses.fields(Protocol)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(f"{path}: unknown protocol fields {unknown}; allowed: {sorted(fields)}")
    return Protocol(**d)


# the protocol fields that have a flag (require_survival has none: it changes what a state is)
PROTOCOL_FLAGS = (
    "episodes",
    "horizon",
    "eta",
    "states_per_episode",
    "length",
    "lengths",
    "thresholds",
    "max_reference_failure",
    "keep_all_states",
    "max_states",
    "oversample",
    "seed",
)


def add_protocol_arguments(g: Any, d: Protocol) -> None:
    """The protocol's flags (defaults from `d`) on a parser or argument group."""
    g.add_argument("--episodes", type=int, default=d.episodes, help="M, stranger episodes")
    g.add_argument("--horizon", type=int, default=d.horizon, help="T, steps per episode")
    g.add_argument("--eta", type=float, default=d.eta, help="fraction of episodes kept")
    g.add_argument("--states-per-episode", type=int, default=d.states_per_episode, help="K")
    g.add_argument("--length", type=int, default=d.length, help="L, steps after take-over")
    g.add_argument(
        "--lengths",
        type=int,
        nargs="+",
        default=list(d.lengths),
        help="shorter L' reported from the same run",
    )
    g.add_argument(
        "--thresholds",
        type=float,
        nargs="+",
        default=list(d.thresholds),
        help="failure = L-step return (played through terminations) below these",
    )
    g.add_argument(
        "--max-reference-failure",
        type=float,
        default=d.max_reference_failure,
        help="strangers failing more of their own states are flagged",
    )
    g.add_argument(
        "--keep-all-states",
        action=argparse.BooleanOptionalAction,
        default=d.keep_all_states,
        help="test agents also get states the stranger failed itself",
    )
    g.add_argument(
        "--max-states",
        type=int,
        default=d.max_states,
        help="at most this many states per stranger for test agents",
    )
    g.add_argument(
        "--oversample",
        type=int,
        default=d.oversample,
        help="candidate times drawn per state (to find states the stranger survived)",
    )
    g.add_argument("--seed", type=int, default=d.seed)


def protocol_from_args(args: argparse.Namespace, base: Protocol) -> Protocol:
    """`base` with the values of the protocol flags (`add_protocol_arguments`)."""
    values = {k: getattr(args, k) for k in PROTOCOL_FLAGS}
    values["lengths"], values["thresholds"] = tuple(args.lengths), tuple(args.thresholds)
    return dataclasses.replace(base, **values)


def _protocol_base(argv: Sequence[str] | None) -> Protocol:
    """The protocol named by --protocol in argv (the flags' defaults), else the paper's."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--protocol")
    known, _ = pre.parse_known_args(argv)
    return load_protocol(known.protocol) if known.protocol else Protocol()


def build_parser(defaults: Protocol | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m relayjax.relay_matrix",
        description="Relay evaluation matrix (paper Table 1) of saved agents of one env.",
    )
    p.add_argument(
        "agents",
        nargs="*",
        help="run directories, .policy files, zoo:ENV[/METHOD] or external agents (brax-ppo:PATH, "
        "brax-sac:PATH, MODULE:FUNCTION; relayjax.external) (strangers + tests); none with "
        "--protocol zoo:ENV: the stranger suite zoo:ENV (relayjax.suites)",
    )
    p.add_argument(
        "--out", help="output and cache directory (required, except for a stranger suite: "
        "relay-zoo-ENV)"
    )  # fmt: skip
    p.add_argument("--env", help="the env of external agents when no policy file names it")
    p.add_argument(
        "--test-only",
        nargs="+",
        default=[],
        metavar="AGENT",
        help="agents that are only tested, never strangers (e.g. STA agents, or external ones)",
    )
    g = p.add_argument_group("protocol (defaults: the paper, or --protocol's)")
    g.add_argument(
        "--protocol",
        metavar="SRC",
        help="start from this protocol, the flags below overriding it: zoo:ENV (the one the "
        "zoo's state files were made with: no stranger episodes to play), an earlier "
        "matrix's --out directory or summary.json, or a JSON file of protocol fields",
    )
    add_protocol_arguments(g, defaults or Protocol())
    g.add_argument(
        "--keep-bad-strangers", action="store_true", help="keep flagged strangers in the matrix"
    )
    r = p.add_argument_group("execution")
    r.add_argument("--max-batch", type=int, default=8192, help="envs per device call")
    sharding.cpu_devices_argument(r)
    r.add_argument(
        "--agents-per-call",
        type=int,
        default=None,
        help="test agents evaluated together (default: all of one architecture)",
    )
    r.add_argument(
        "--group-by",
        default=",".join(DEFAULT_GROUP_BY),
        help="comma-separated meta keys that name a row/column (default: method, i.e. the "
        "algorithm, or sta / naive for SAC with those resets; falls back to algo)",
    )
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    compile_cache.add_argument(r)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    try:
        base = _protocol_base(argv)
    except (ValueError, FileNotFoundError, TypeError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    parser = build_parser(base)
    args = parser.parse_args(argv)
    # a stranger suite: `--test-only AGENT --protocol zoo:ENV`, the zoo's agents the strangers
    suite = None
    if not args.agents and zoo_specs.is_spec(args.protocol or ""):
        suite = str(args.protocol)[len(zoo_specs.PREFIX) :]
        args.agents = [f"{zoo_specs.PREFIX}{suite}"]
        args.out = args.out or f"relay-zoo-{suite}"
    if not args.agents:
        parser.error("give agents, or --test-only AGENT --protocol zoo:ENV (a stranger suite)")
    if not args.out:
        parser.error("--out is required (except for a stranger suite)")
    compile_cache.enable(args.compile_cache)
    try:
        sharding.use_cpu_cores(args.cpu_devices)  # before anything starts jax's backends
        protocol = protocol_from_args(args, base)
        if args.max_batch < 1:
            raise ValueError(f"--max-batch {args.max_batch}; allowed: an int >= 1")
        outputs.check_writable(args.out)
        with compile_cache.counting() as cache_use:
            result = relay_matrix(
                args.agents,
                args.out,
                protocol,
                env_name=args.env,
                test_only=args.test_only,
                group_by=parse_group_by(args.group_by),
                keep_bad_strangers=args.keep_bad_strangers,
                max_batch=args.max_batch,
                agents_per_call=args.agents_per_call,
                progress=not args.no_progress,
            )
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except OSError as e:  # not writable, a full disk: one line naming the path
        print(f"error: {outputs.os_error_line(e)}", file=sys.stderr)
        return 2
    if compile_cache.current_dir() is not None:
        print(cache_use.summary())
    print(result.failure.markdown())
    print(f"wrote {args.out}/pairs.csv, matrix_*.md/.tex/.csv, heatmap_failure.png")
    if suite is not None and args.test_only:
        strangers = {s["stranger"] for s in result.strangers}
        tests = [p["test"] for p in result.pairs if p["test"] not in strangers]
        groups = sorted({p["stranger_group"] for p in result.pairs}, key=group_sort_key)
        rows = suites.leaderboard(result.pairs, list(dict.fromkeys(tests)), groups)
        print(suites.write(args.out, rows, suite, protocol.length))
        print(f"wrote {args.out}/leaderboard.md, leaderboard.csv, suite.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
