"""Builds the reset source a training run uses from its command-line flags.

The CLI calls `add_source_args(parser)` and `build_source(env, args)`; nothing else
in train.py knows which source it holds (ordinary d0 resets, the STA pool, or the naive method's
pool, or STA with a share of its restarts from state files, `relayjax.sta_mix`). Every constant
of STA and of the naive method is a flag; defaults are the paper's.
"""

from __future__ import annotations

import argparse
import sys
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
    g.add_argument(
        "--naive-eta",
        type=float,
        default=None,
        metavar="ETA",
        help="naive method: keep the states of each agent's top ETA episodes by return "
        "(default 0.75)",
    )


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _given(args: argparse.Namespace, names: Any) -> list[str]:
    return [_flag(n) for n in names if getattr(args, n, None) is not None]


def build_source(env: Env, args: argparse.Namespace) -> ResetSource:
    """The reset source the flags ask for (`args` may hold other flags too). Bad flags exit
    with a one-line error naming the flag and what is allowed."""
    sta = bool(getattr(args, "sta", False))
    files = getattr(args, "init_states", None)
    frac = getattr(args, "init_states_frac", None)
    if sta and files and frac is None:
        raise SystemExit(
            "error: --sta with --init-states mixes the files' states into STA's restarts; "
            "give the share of restarts from them with --init-states-frac P"
        )
    stray = []
    if not sta:
        stray += _given(args, _STA_FLAGS)
    if not files or sta:
        stray += _given(args, _NAIVE_FLAGS)
    if not sta and not files:
        stray += _given(args, _POOL_FLAGS)
    if not (sta and files):
        stray += _given(args, _MIX_FLAGS)
    if stray:
        raise SystemExit(
            f"error: {', '.join(stray)} need --sta or --init-states, as named (--naive-eta: "
            "--init-states alone; --init-states-frac: both)"
        )
    pool = {
        k: v if getattr(args, k, None) is None else getattr(args, k) for k, v in _POOL_FLAGS.items()
    }
    try:
        if sta:
            kw = {}
            for name, (default, key) in _STA_FLAGS.items():
                value = getattr(args, name, None)
                kw[key] = default if value is None else value
            if kw["gamma"] is None:
                kw["gamma"] = DEFAULT_GAMMA.get(env.name, 1.0)
            if kw["rescore"] is None:
                kw["rescore"] = kw["score"] == "sum"
            src = STASource.for_env(
                env,
                p0=pool["pool_p0"],
                segment_steps=pool["pool_steps"],
                **kw,
            )
            if files:
                # every state of the files: searched suites rank no episodes by return
                fixed = NaiveSource.from_files(
                    env, zoo.expand_state_files(files), eta=1.0, segment_steps=pool["pool_steps"]
                )
                src = STAMixSource(sta=src, files=fixed, frac=frac)
        elif files:
            eta = args.naive_eta if getattr(args, "naive_eta", None) is not None else 0.75
            src = NaiveSource.from_files(
                env,
                zoo.expand_state_files(files),
                eta=eta,
                p0=pool["pool_p0"],
                segment_steps=pool["pool_steps"],
            )
            for w in src.warnings:
                print(f"warning: {w}", file=sys.stderr)
        else:
            return D0Source()
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {e}") from None
    print(src.describe(), file=sys.stderr)
    return src
