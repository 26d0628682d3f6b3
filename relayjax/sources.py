"""Builds the reset source a training run uses from its command-line flags.

The CLI calls `add_source_args(parser)` and `build_source(env, args)`; nothing else in train.py
knows which source it holds (ordinary d0 resets, the STA pool, or the naive method's pool).
"""

from __future__ import annotations

import argparse

from relayjax.envs import Env
from relayjax.rollout import D0Source, ResetSource


def add_source_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("reset source (STA / naive method)")
    g.add_argument(
        "--sta", action="store_true", help="Self-Trajectory Augmentation (paper sec. 3.2)"
    )
    g.add_argument(
        "--init-states",
        nargs="+",
        metavar="FILE",
        default=None,
        help="naive method: state files of pretrained agents to restart from",
    )


def build_source(env: Env, args: argparse.Namespace) -> ResetSource:
    if getattr(args, "sta", False) and getattr(args, "init_states", None):
        raise SystemExit("error: --sta and --init-states are mutually exclusive")
    if getattr(args, "sta", False):
        raise SystemExit("error: --sta is not available yet")
    if getattr(args, "init_states", None):
        raise SystemExit("error: --init-states is not available yet")
    return D0Source()
