"""Where a training run's episodes restart: its reset-source flags, the frozen `SourceSpec`
they make, and the reset source that `build_source` builds from one.

The CLI calls `add_source_args(parser)` and `SourceSpec.from_args(args)`; the run keeps the
spec (run.json's `source_args`) and calls `build_source(env, spec)`; nothing else in
relayjax.train knows which source it holds (ordinary d0 resets, the STA pool, or the naive
method's pool, or STA with a share of its restarts from state files, `relayjax.sta_mix`). Every
constant of STA and of the naive method is a flag; defaults are the paper's.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Mapping, Sequence
from typing import Any

from relayjax import zoo
from relayjax.envs import Env
from relayjax.naive import NaiveSource
from relayjax.rollout import D0Source, ResetSource
from relayjax.sta import CHOICES, EVICTIONS, SCORES, STASource
from relayjax.sta_mix import STAMixSource

# gamma (candidates need score * gamma >= omega_max): the paper's 1.0 for Humanoid and 1.6 for
# Walker2d / Hopper (appendix A, Table C). Ant was not tried by the paper; ours is 1.6: Ant
# terminates only when its torso leaves a height band, so most of its states are controllable and
# its score mostly measures speed, and a narrow band (1.0) would keep only its fastest states.
DEFAULT_GAMMA = {"humanoid": 1.0, "walker2d": 1.6, "hopper": 1.6, "ant": 1.6}

# flag -> (default, keyword of STASource.for_env); None defaults are resolved in build_source
_STA_FLAGS: dict[str, tuple[Any, str]] = {
    "sta_capacity": (100_000, "capacity"),
    "sta_lambda": (50, "lam"),
    "sta_eta": (0.75, "eta"),
    "sta_candidates": (5, "num_candidates"),
    "sta_gamma": (None, "gamma"),
    "sta_min_pool": (2000, "min_pool"),
    "sta_choice": ("q_rate", "choice"),
    "sta_score": ("sum", "score"),
    "sta_epoch_env_steps": (4000, "epoch_env_steps"),
    "sta_history": (65536, "history"),
    "sta_stride": (1, "stride"),
    "sta_avg_horizon": (None, "avg_horizon"),
    "sta_sample_prob": (None, "sample_prob"),
    "sta_skip_first": (10, "skip_first"),
    "sta_evict": ("reservoir", "evict"),
    "sta_rescore": (None, "rescore"),
}
# STA constants scaled down for the 'tiny' / 'cpu' presets: with the paper's (2000 eligible rows,
# 4000-step epochs, about one state in 50 kept) a run of a few thousand steps would never
# restart from the pool.
SMALL_STA_ARGS = {
    "sta_min_pool": 32,
    "sta_epoch_env_steps": 200,
    "sta_capacity": 8192,
    "sta_sample_prob": 1.0,
}
_POOL_FLAGS = {"pool_p0": 0.9, "pool_steps": 100}
_NAIVE_FLAGS = {"naive_eta": 0.75}
_MIX_FLAGS = {"init_states_frac": None}


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """The reset-source settings of a run, one field per flag of `add_source_args` (its dest
    name, in its order). None: not given, the method's default applies (`build_source`), so a
    flag given for the wrong method can be told apart and refused."""

    sta: bool = False
    init_states: tuple[str, ...] | None = None  # state files / zoo specs (naive method)
    init_states_frac: float | None = None  # with sta: share of restarts from the files
    pool_p0: float | None = None
    pool_steps: int | None = None
    sta_capacity: int | None = None
    sta_lambda: int | None = None
    sta_eta: float | None = None
    sta_candidates: int | None = None
    sta_gamma: float | None = None
    sta_min_pool: int | None = None
    sta_choice: str | None = None
    sta_score: str | None = None
    sta_epoch_env_steps: int | None = None
    sta_history: int | None = None
    sta_stride: int | None = None
    sta_avg_horizon: int | None = None
    sta_sample_prob: float | None = None
    sta_skip_first: int | None = None
    sta_evict: str | None = None
    sta_rescore: bool | None = None
    naive_eta: float | None = None

    def __post_init__(self) -> None:
        if self.init_states is not None and not isinstance(self.init_states, tuple):
            files = self.init_states
            if isinstance(files, str) or not isinstance(files, Sequence):
                raise ValueError(f"init_states takes a list of state files, got {files!r}")
            object.__setattr__(self, "init_states", tuple(str(f) for f in files))

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The field (flag dest) names, in flag order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> SourceSpec:
        """The spec of parsed flags (`args` may hold other flags too)."""
        return cls(**{k: getattr(args, k) for k in cls.names() if hasattr(args, k)})

    @classmethod
    def from_dict(cls, given: Mapping[str, Any] | None) -> SourceSpec:
        """The spec of {dest: value} (run.json's `source_args`, or a caller's e.g. {"sta":
        True}); the fields left out keep their defaults. ValueError names an unknown key."""
        given = dict(given or {})
        bad = sorted(set(given) - set(cls.names()))
        if bad:
            raise ValueError(
                f"unknown reset-source option {bad[0]!r}; allowed: {', '.join(sorted(cls.names()))}"
            )
        return cls(**given)

    def to_dict(self) -> dict[str, Any]:
        """{dest: value} of every field, as run.json's `source_args` holds it."""
        out = {k: getattr(self, k) for k in self.names()}
        if self.init_states is not None:
            out["init_states"] = list(self.init_states)
        return out

    def given(self) -> dict[str, Any]:
        """The fields that differ from their defaults."""
        default = SourceSpec()
        return {k: v for k, v in self.to_dict().items() if v != getattr(default, k)}


def add_source_args(parser: argparse.ArgumentParser) -> None:
    """Adds the reset-source flags. Flags default to None so that build_source can tell a flag
    given for the wrong method; the effective defaults are in the help texts."""
    g = parser.add_argument_group(
        "reset source: STA (paper sec. 3.2) or the naive method (sec. 3.1)",
        "Without --sta / --init-states every episode starts from d0.",
    )
    g.add_argument(
        "--sta",
        action="store_true",
        help="Self-Trajectory Augmentation: restart from the agent's own earlier states",
    )
    g.add_argument(
        "--init-states",
        nargs="+",
        metavar="FILE",
        default=None,
        help="naive method: relay state files (.npz) of N_a pretrained agents to restart from, "
        "or zoo:ENV[/METHOD] (the zoo's shipped ones); with --sta, states to mix into STA's "
        "restarts (e.g. relayjax.search's), see --init-states-frac",
    )
    g.add_argument(
        "--init-states-frac",
        type=float,
        default=None,
        metavar="P",
        help="with --sta and --init-states (required there): the share of ended segments that "
        "restart from a uniformly random state of the files (every state of them) for L_r "
        "steps; the others restart as STA plans",
    )
    g.add_argument(
        "--pool-p0",
        type=float,
        default=None,
        metavar="P",
        help="probability that an ended episode restarts from the pool (default 0.9)",
    )
    g.add_argument(
        "--pool-steps",
        type=int,
        default=None,
        metavar="L_R",
        help="steps played from a pool state; the cut is a truncation, bootstrapped (default 100)",
    )
    _add_sta_sizes(g)
    _add_sta_rules(g)
    g.add_argument(
        "--naive-eta",
        type=float,
        default=None,
        metavar="ETA",
        help="naive method: keep the states of each agent's top ETA episodes by return "
        "(default 0.75)",
    )


def _add_sta_sizes(g: Any) -> None:
    """STA's pool, score window, admission threshold and candidates."""
    g.add_argument(
        "--sta-capacity",
        type=int,
        default=None,
        metavar="N",
        help="STA pool rows per seed (default 100000; a Humanoid state is 1.6 KB, so 164 MB per "
        "seed, Hopper 25 MB); see --sta-evict for a full pool",
    )
    g.add_argument(
        "--sta-lambda",
        type=int,
        default=None,
        metavar="LAMBDA",
        help="STA score = sum of the next LAMBDA rewards (default 50)",
    )
    g.add_argument(
        "--sta-eta",
        type=float,
        default=None,
        metavar="ETA",
        help="STA admission: a state is admitted if its score beats omega, the threshold that the "
        "top ETA of the latest epoch's states pass (default 0.75)",
    )
    g.add_argument(
        "--sta-candidates",
        type=int,
        default=None,
        metavar="N_C",
        help="STA: candidates drawn per restart, one of them chosen by --sta-choice (default 5)",
    )
    g.add_argument(
        "--sta-gamma",
        type=float,
        default=None,
        metavar="GAMMA",
        help="STA: candidates need score * GAMMA >= omega_max (default per env: humanoid 1.0, "
        "walker2d 1.6, hopper 1.6, ant 1.6 (ours, the paper did not run Ant), others 1.0)",
    )
    g.add_argument(
        "--sta-min-pool",
        type=int,
        default=None,
        metavar="N",
        help="STA: no pool restart until N rows are candidates (default 2000, the authors' "
        "code: half of its 4000-state trajectory buffer)",
    )


def _add_sta_rules(g: Any) -> None:
    """How STA chooses, scores, epochs, subsamples and evicts."""
    g.add_argument(
        "--sta-choice",
        choices=CHOICES,
        default=None,
        help="STA: pick the candidate with the lowest value divided by its score rate (q_rate, "
        "default: the authors' code, their rule 3) or the lowest value (q, the paper's text)",
    )
    g.add_argument(
        "--sta-score",
        choices=SCORES,
        default=None,
        help="STA score: sum of the next lambda rewards (sum, default) or the average reward to "
        "the end of the segment (avg, the paper's appendix)",
    )
    g.add_argument(
        "--sta-epoch-env-steps",
        type=int,
        default=None,
        metavar="N",
        help="STA: env steps per epoch, over all envs of a seed; omega is recomputed at the end of "
        "each epoch (default 4000, Spinning Up's epoch)",
    )
    g.add_argument(
        "--sta-history",
        type=int,
        default=None,
        metavar="ROWS",
        help="STA: rows of the buffer of states waiting for their score, shared by the envs of a "
        "seed (default 65536: Humanoid 107 MB; every state is a candidate while envs x horizon "
        "fits, else every k-th, see --sta-stride)",
    )
    g.add_argument(
        "--sta-stride",
        type=int,
        default=None,
        metavar="K",
        help="STA: at least every K-th state of each env becomes a candidate; raised "
        "automatically until envs x ceil(horizon / K) fits --sta-history (default 1)",
    )
    g.add_argument(
        "--sta-avg-horizon",
        type=int,
        default=None,
        metavar="H",
        help="STA --sta-score avg: a state is scored at its segment's end or after H steps "
        "(default the episode length, which never binds)",
    )
    g.add_argument(
        "--sta-sample-prob",
        type=float,
        default=None,
        metavar="P",
        help="STA: chance that a scored state may enter the pool (default 1/lambda: the authors "
        "keep about one random state per lambda steps, so the pool spans the whole run; 1 keeps "
        "every state)",
    )
    g.add_argument(
        "--sta-skip-first",
        type=int,
        default=None,
        metavar="N",
        help="STA: the first N states of every episode or pool segment never enter the pool "
        "(default 10, the authors' code)",
    )
    g.add_argument(
        "--sta-evict",
        choices=EVICTIONS,
        default=None,
        help="STA, a full pool: reservoir (default: dead rows first, then reservoir sampling, so "
        "old states stay represented) or fifo (overwrite the oldest row)",
    )
    g.add_argument(
        "--sta-rescore",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="STA: after a pool segment, raise its row's score to what the segment earned "
        "(default on for --sta-score sum, the authors' code; off for avg)",
    )


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _given(spec: SourceSpec, names: Any) -> list[str]:
    return [_flag(n) for n in names if getattr(spec, n) is not None]


def _check_given(spec: SourceSpec) -> None:
    """ValueError naming the flags given for a method the spec does not use."""
    files = spec.init_states
    if spec.sta and files and spec.init_states_frac is None:
        raise ValueError(
            "--sta with --init-states mixes the files' states into STA's restarts; "
            "give the share of restarts from them with --init-states-frac P"
        )
    stray = []
    if not spec.sta:
        stray += _given(spec, _STA_FLAGS)
    if not files or spec.sta:
        stray += _given(spec, _NAIVE_FLAGS)
    if not spec.sta and not files:
        stray += _given(spec, _POOL_FLAGS)
    if not (spec.sta and files):
        stray += _given(spec, _MIX_FLAGS)
    if stray:
        raise ValueError(
            f"{', '.join(stray)} need --sta or --init-states, as named (--naive-eta: "
            "--init-states alone; --init-states-frac: both)"
        )


def _or_default(value: Any, default: Any) -> Any:
    return default if value is None else value


def build_source(env: Env, spec: SourceSpec) -> ResetSource:
    """The reset source `spec` asks for. Bad settings raise ValueError (a missing state file
    FileNotFoundError), one line naming the flag and what is allowed."""
    _check_given(spec)
    p0 = _or_default(spec.pool_p0, _POOL_FLAGS["pool_p0"])
    segment_steps = _or_default(spec.pool_steps, _POOL_FLAGS["pool_steps"])
    if spec.sta:
        kw = {key: _or_default(getattr(spec, name), d) for name, (d, key) in _STA_FLAGS.items()}
        if kw["gamma"] is None:
            kw["gamma"] = DEFAULT_GAMMA.get(env.name, 1.0)
        if kw["rescore"] is None:
            kw["rescore"] = kw["score"] == "sum"
        src: Any = STASource.for_env(env, p0=p0, segment_steps=segment_steps, **kw)
        if spec.init_states:
            # every state of the files: searched suites rank no episodes by return
            fixed = NaiveSource.from_files(
                env, zoo.expand_state_files(spec.init_states), eta=1.0, segment_steps=segment_steps
            )
            src = STAMixSource(sta=src, files=fixed, frac=spec.init_states_frac)
    elif spec.init_states:
        src = NaiveSource.from_files(
            env,
            zoo.expand_state_files(spec.init_states),
            eta=_or_default(spec.naive_eta, _NAIVE_FLAGS["naive_eta"]),
            p0=p0,
            segment_steps=segment_steps,
        )
        for w in src.warnings:
            print(f"warning: {w}", file=sys.stderr)
    else:
        return D0Source()
    print(src.describe(), file=sys.stderr)
    return src
