"""Can an agent tell that it is going to fail? (paper sec. 2, Table 2)

For each test agent with a critic (SAC / TD3 / STA: Q(s, pi(s)), the min of its twin Q; PPO:
V(s)), the value it gives the relay start states of every stranger, split into states it then
failed on (terminated within L steps) and states it passed, next to the stranger's own L-step
return from the state (its reference replay: the paper's "Reference Return"), the test agent's
L-step return, and the value on the agent's *own* controllable states. The paper stops at means;
here the ROC-AUC of the value as a failure predictor is added (lower value => predicted failure,
so AUC = P(value of a failed state < value of a passed state); 0.5 is chance).

Two ways in:
- `detect_from_matrix(matrix_dir)`: reuse a finished `python -m relayjax.relay_matrix` run (its
  cached state files and per-pair per-state results); no relay run is repeated. Only the values
  are computed (and, for a test agent that was not a stranger, its own states are generated).
- `detect(tests, state_sets, protocol)`: from policies and state sets in Python (runs the relay
  evaluation itself).

    python -m relayjax.analysis.q_detection results/hopper --out results/hopper/q_detection
    python -m relayjax.analysis.q_detection results/hopper --test-groups sac sta --out DIR

Output (`DetectionResult.write`): detection.{md,tex,csv} (one row per test group x stranger
group), detection_pairs.csv (one row per pair, with its AUC), detection_states.csv (one row per
state), q_hist.png (value histograms: failed / passed / own states), summary.json.

Aggregation: a row pools the states of all (stranger, test agent) pairs of its two groups and
reports mean +- std over states (population std); "AUC" is the mean over pairs of the per-pair
AUC (a pair whose test agent failed on all or none of its states has none), "AUC pooled" the AUC
of the pooled states (values of different agents are on different scales, so the per-pair mean is
the better summary).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import checkpoint, compile_cache, relay
from relayjax.analysis.q_detection_report import (
    DetectionResult,
    DetectionTable,
    OwnRecord,
    PairRecord,
    detection_table,
    pair_rows,
    plot_value_histograms,
    pm,
    roc_auc,
    state_rows,
)
from relayjax.checkpoint import Policy
from relayjax.envs import Env, make_env
from relayjax.relay import Protocol, RelayResult, StateSet
from relayjax.tables import csv_bool, read_csv

# which reset source a policy was trained with -> the suffix of its group name
_SOURCE_TAGS = {"STASource": "sta", "NaiveSource": "naive"}


def agent_group(meta: Mapping[str, Any]) -> str:
    """A policy's group for tables: its `method` as exported by relayjax.train (the algorithm, or
    'sta' / 'naive' for SAC trained with those reset sources, 'td3+sta' etc. otherwise), so that
    SAC and STA test agents get rows of their own; for policies without one, the same name built
    from its algo and reset source."""
    if meta.get("method"):
        return str(meta["method"])
    tag = _SOURCE_TAGS.get(str(meta.get("source", "")))
    return checkpoint.method_name(str(meta.get("algo", "?")), tag)


def value_label(meta: Mapping[str, Any]) -> str:
    """What the critic's value is: Q(s, pi(s)) for a twin-Q critic, V(s) for a value critic."""
    return "Q(s, pi(s))" if meta.get("critic_kind") == "twin_q" else "V(s)"


def has_critic(policy: Policy) -> bool:
    return policy.critic is not None and policy.meta.get("critic_kind") is not None


def require_critic(policy: Policy) -> None:
    """Raises ValueError naming the policy if it was exported without a critic."""
    if not has_critic(policy):
        raise ValueError(
            f"policy {policy.name!r} has no critic (critic_kind = "
            f"{policy.meta.get('critic_kind')!r}); Q detection needs an agent exported with one"
        )


# meta keys that `checkpoint.value_fn` reads: the identity of a compiled value function
_VALUE_KEYS = (
    "kind",
    "hidden",
    "activation",
    "action_size",
    "critic_kind",
    "critic_hidden",
    "critic_activation",
    "critic_normalized",
)


@functools.lru_cache(maxsize=16)
def _jitted_value(key: tuple) -> Any:
    # one compiled value function per architecture, shared by every agent and state set of it
    meta = {k: list(v) if isinstance(v, tuple) else v for k, v in key if v is not None}
    return jax.jit(checkpoint.value_fn(meta))


def q_values(policy: Policy, obs: np.ndarray, batch_size: int = 8192) -> np.ndarray:
    """The agent's own value of observations obs [N, obs_size] -> [N] float32: min_i Q_i(s, pi(s))
    for a twin-Q critic, V(s) for a value critic (`relayjax.checkpoint.value_fn`).

    Rows are padded to a power of two (at most `batch_size`) so that sets of similar size share
    one compiled program. Raises ValueError if the policy has no critic or obs has the wrong width.
    """
    require_critic(policy)
    obs = np.asarray(obs, np.float32)
    want = int(policy.meta["obs_size"])
    if obs.ndim != 2 or obs.shape[1] != want:
        raise ValueError(f"obs must be [N, {want}] for {policy.name!r}; got {obs.shape}")
    n = obs.shape[0]
    if n == 0:
        return np.zeros(0, np.float32)
    key = tuple((k, _hashable(policy.meta.get(k))) for k in _VALUE_KEYS)
    value = _jitted_value(key)
    size = min(batch_size, 1 << max(0, (n - 1).bit_length()))
    out = []
    for lo in range(0, n, size):
        part = obs[lo : lo + size]
        pad = np.concatenate([part, np.repeat(part[:1], size - len(part), 0)])
        v = value(policy.params, policy.critic, policy.normalizer, jnp.asarray(pad))
        out.append(np.asarray(v)[: len(part)])
    return np.concatenate(out).astype(np.float32)


def _hashable(v: Any) -> Any:
    return tuple(v) if isinstance(v, list) else v


def _pair_record(
    stranger: str,
    stranger_group: str,
    test: Policy,
    test_label: str,
    test_group: str,
    states: StateSet,
    idx: np.ndarray,
    res: RelayResult,
    values: np.ndarray,
) -> PairRecord:
    if states.reference is None:
        raise ValueError(f"stranger {stranger}: its state set has no reference replay")
    idx = np.asarray(idx, np.int64)
    if res.terminated.shape != idx.shape:
        raise ValueError(
            f"pair ({stranger}, {test_label}): {res.terminated.shape[0]} results for "
            f"{idx.shape[0]} states"
        )
    return PairRecord(
        stranger=stranger,
        stranger_group=stranger_group,
        test=test_label,
        test_group=test_group,
        state_index=idx,
        value=np.asarray(values, np.float32),
        failed=np.asarray(res.failed(), bool),
        test_return=np.asarray(res.returns(), np.float32),
        ref_return=np.asarray(states.reference.ret, np.float32)[idx],
    )


def detect(
    tests: Sequence[Policy],
    state_sets: Sequence[StateSet],
    protocol: Protocol | None = None,
    *,
    env: Env | None = None,
    test_groups: Sequence[str] | None = None,
    stranger_groups: Sequence[str] | None = None,
    own_states: Sequence[StateSet | None] | None = None,
    generate_own: bool = True,
    max_batch: int = 8192,
    chunk: int | None = None,
) -> DetectionResult:
    """Q detection from policies and strangers' state sets (with reference replays, e.g. from
    `relay.controllable_states` or `relay.load_states`).

    Every test agent takes over from each stranger's test states (`StateSet.test_indices`: the
    states the stranger passed itself, by default) and plays L = protocol.length steps. A state set
    whose meta 'agent' is the test agent's name is its own: not a relay pair, but the states of
    "Q on own states" (names must be unique). `own_states[i]` overrides that for test i; with
    neither and `generate_own`, the agent's own states are generated under `protocol`.
    Groups default to `agent_group` (tests) and the state set's meta 'method' or 'algo'
    (strangers).
    All test agents run from each stranger's states in one vmapped call (the test agent that owns
    the states too, its row dropped: one compiled shape for every stranger); `chunk` and
    `max_batch` are relay_evaluate's.
    """
    protocol = protocol or Protocol()
    if not tests:
        raise ValueError("no test agents given")
    if not state_sets:
        raise ValueError("no stranger state sets given")
    for t in tests:
        require_critic(t)
    env = env or make_env(tests[0].meta["env"])
    t_groups = (
        list(test_groups) if test_groups is not None else [agent_group(t.meta) for t in tests]
    )
    s_groups = (
        list(stranger_groups)
        if stranger_groups is not None
        else [str(s.meta.get("method") or s.meta.get("algo", "?")) for s in state_sets]
    )
    if len(t_groups) != len(tests) or len(s_groups) != len(state_sets):
        raise ValueError("test_groups / stranger_groups need one entry per test / state set")
    names = [t.name for t in tests]
    pairs: list[PairRecord] = []
    for s, sg in zip(state_sets, s_groups, strict=True):
        label = str(s.meta.get("agent", "?"))
        idx = s.test_indices(protocol)
        others = [i for i, n in enumerate(names) if n != label]
        if not len(idx) or not others:
            continue
        res = relay.relay_evaluate(
            list(tests),
            s.snapshots.take(idx),
            protocol.length,
            env=env,
            checkpoints=protocol.checkpoints,
            max_batch=max_batch,
            chunk=chunk,
        )
        obs = np.asarray(s.snapshots.obs)[idx]
        for i in others:
            t = tests[i]
            pairs.append(
                _pair_record(label, sg, t, names[i], t_groups[i], s, idx, res[i], q_values(t, obs))
            )
    own: list[OwnRecord] = []
    by_name = {str(s.meta.get("agent")): s for s in state_sets}
    for i, t in enumerate(tests):
        mine = own_states[i] if own_states is not None else None
        mine = mine if mine is not None else by_name.get(names[i])
        if mine is None and generate_own:
            mine = relay.controllable_states([t], protocol, env=env, max_batch=max_batch)[0]
        if mine is not None:
            own.append(
                OwnRecord(names[i], t_groups[i], q_values(t, np.asarray(mine.snapshots.obs)))
            )
    return DetectionResult(env.name, protocol.length, value_label(tests[0].meta), pairs, own)


def detect_from_matrix(
    matrix_dir: str | os.PathLike,
    tests: Sequence[str] | None = None,
    test_groups: Sequence[str] | None = None,
    *,
    generate_own: bool = True,
    own_cache: str | os.PathLike | None = None,
    max_batch: int = 8192,
) -> DetectionResult:
    """Q detection from a finished relay_matrix output directory (its summary.json, pairs.csv,
    strangers.csv and caches). No relay run is repeated.

    tests: labels (as in pairs.csv) or policy file paths of the test agents to analyse; default:
      every test agent with a critic. test_groups: keep only these `agent_group`s ('sac',
      'sta', ...). A test agent that was no stranger has no state file of its own; its own
      states are then generated (`generate_own`) and cached under `own_cache` if given.
    """
    from relayjax import relay_matrix as rm

    d = Path(matrix_dir)
    for f in ("summary.json", "pairs.csv", "strangers.csv"):
        if not (d / f).is_file():
            raise FileNotFoundError(
                f"{d} is not a relay_matrix output directory (no {f}); run "
                "`python -m relayjax.relay_matrix ... --out DIR` first"
            )
    summary = json.loads((d / "summary.json").read_text())
    protocol = Protocol(**summary["protocol"])
    env = make_env(summary["env"])
    agents = _MatrixAgents(d)
    strangers, all_strangers = agents.strangers(read_csv(d / "strangers.csv"))
    chosen = agents.chosen(read_csv(d / "pairs.csv"), all_strangers, tests, test_groups)

    sets: dict[str, StateSet] = {}

    def states_of(a: rm.Agent) -> StateSet | None:
        if a.label not in sets:
            p = rm.states_path(d, a, env, protocol)
            if not p.is_file():
                return None
            sets[a.label] = relay.load_states(p, env)
        return sets[a.label]

    pairs: list[PairRecord] = []
    own: list[OwnRecord] = []
    for t in chosen:
        tg = agent_group(t.policy.meta)
        for s in strangers.values():
            if s.label == t.label:
                continue
            p = rm.pair_path(d, s, t, env, protocol)
            st = states_of(s)
            if not p.is_file() or st is None:
                continue
            idx, res = rm.load_pair(p)
            values = q_values(t.policy, np.asarray(st.snapshots.obs)[idx], max_batch)
            pairs.append(
                _pair_record(s.label, s.group, t.policy, t.label, tg, st, idx, res, values)
            )
        mine = states_of(t) if t.label in all_strangers else None
        if mine is None and generate_own:
            mine = _own_states(t, env, protocol, own_cache, max_batch)
        if mine is not None:
            v = q_values(t.policy, np.asarray(mine.snapshots.obs), max_batch)
            own.append(OwnRecord(t.label, tg, v))
    if not pairs:
        raise ValueError(f"{d}: no cached pair results for the chosen test agents")
    return DetectionResult(
        env.name, protocol.length, value_label(chosen[0].policy.meta), pairs, own
    )


class _MatrixAgents:
    """The agents of a relay_matrix output directory `d`, by label, each policy loaded once."""

    def __init__(self, d: Path) -> None:
        self.d = d
        self.by_label: dict[str, Any] = {}  # label -> relay_matrix.Agent

    def agent(self, label: str, file: str, group: str, is_stranger: bool) -> Any:
        from relayjax import relay_matrix as rm

        if label not in self.by_label:
            path = Path(file)
            if not path.is_file():
                raise FileNotFoundError(f"{label}: policy file {path} (from {self.d}) is gone")
            pol = checkpoint.load_policy(path)
            a = rm.Agent(path, relay.file_sha256(path), pol, label, group, is_stranger)
            self.by_label[label] = a
        return self.by_label[label]

    def strangers(
        self, stranger_csv: list[dict[str, Any]]
    ) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
        """(the included strangers' agents, every stranger's strangers.csv row), by label."""
        included = {
            r["stranger"]: self.agent(r["stranger"], r["file"], r["group"], True)
            for r in stranger_csv
            if csv_bool(r["included"])
        }
        return included, {r["stranger"]: r for r in stranger_csv}

    def chosen(
        self,
        pair_csv: list[dict[str, Any]],
        all_strangers: dict[str, dict[str, Any]],
        tests: Sequence[str] | None,
        test_groups: Sequence[str] | None,
    ) -> list[Any]:
        """The test agents of pairs.csv to analyse: those `tests` names (default: every one with
        a critic) of `test_groups` (default: any)."""
        test_rows = {r["test"]: r for r in pair_csv if not csv_bool(r["self"])}
        chosen = []
        wanted = set(tests or ())
        for label, r in test_rows.items():
            if wanted and not _wanted(wanted, label, r["test_file"]):
                continue
            a = self.agent(label, r["test_file"], r["test_group"], label in all_strangers)
            if not has_critic(a.policy):
                if wanted:
                    raise ValueError(f"test agent {label} has no critic; Q detection needs one")
                continue
            if test_groups and agent_group(a.policy.meta) not in test_groups:
                continue
            chosen.append(a)
        if not chosen:
            found = sorted({agent_group(a.policy.meta) for a in self.by_label.values()})
            raise ValueError(
                f"no test agent with a critic matches tests={list(tests or [])} "
                f"test_groups={list(test_groups or [])} in {self.d} (groups with agents: {found})"
            )
        return chosen


def _own_states(
    a: Any, env: Env, protocol: Protocol, cache: str | os.PathLike | None, max_batch: int
) -> StateSet:
    path = None
    if cache is not None:
        path = Path(cache) / f"{a.sha256[:16]}.{protocol.states_digest(env.name)}.npz"
        if path.is_file():
            return relay.load_states(path, env)
    prov = [{"policy_file": str(a.path), "policy_sha256": a.sha256}]
    st = relay.controllable_states(
        [a.policy], protocol, env=env, provenance=prov, max_batch=max_batch
    )
    st[0].meta["agent"] = a.label
    if path is not None:
        relay.save_states(path, st[0])
    return st[0]


def _wanted(wanted: set[str], label: str, file: str) -> bool:
    return label in wanted or file in wanted or any(_same_file(w, file) for w in wanted)


def _same_file(a: str, b: str) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False


# --------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m relayjax.analysis.q_detection",
        description="Q(s, pi(s)) of test agents on failed vs passed relay states (paper Table 2), "
        "with ROC-AUC, from a relay_matrix output directory.",
    )
    p.add_argument("matrix_dir", help="output directory of python -m relayjax.relay_matrix")
    p.add_argument("--out", default=None, help="output directory (default: MATRIX_DIR/q_detection)")
    p.add_argument(
        "--tests",
        nargs="+",
        default=None,
        metavar="LABEL_OR_FILE",
        help="test agents to analyse (labels of pairs.csv or .policy files; default: all with a "
        "critic)",
    )
    p.add_argument(
        "--test-groups",
        nargs="+",
        default=None,
        metavar="GROUP",
        help="only test agents of these groups (their method: sac, sta, naive, td3, ...), "
        "e.g. sac sta",
    )
    p.add_argument(
        "--no-own",
        action="store_true",
        help="do not generate own states for test agents that were no stranger (own value = -)",
    )
    compile_cache.add_argument(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    compile_cache.enable(args.compile_cache)
    out = Path(args.out) if args.out else Path(args.matrix_dir) / "q_detection"
    try:
        data = detect_from_matrix(
            args.matrix_dir,
            args.tests,
            args.test_groups,
            generate_own=not args.no_own,
            own_cache=out / "own_states",
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    paths = data.write(out)
    print(data.table().markdown())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


__all__ = [
    "DetectionResult",
    "DetectionTable",
    "OwnRecord",
    "PairRecord",
    "agent_group",
    "build_parser",
    "detect",
    "detect_from_matrix",
    "detection_table",
    "has_critic",
    "main",
    "pair_rows",
    "plot_value_histograms",
    "pm",
    "q_values",
    "require_critic",
    "roc_auc",
    "state_rows",
    "value_label",
]

if __name__ == "__main__":
    sys.exit(main())
