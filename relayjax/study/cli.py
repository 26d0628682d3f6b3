"""The command line: `python -m relayjax.study`."""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from relayjax import compile_cache
from relayjax.study.budget import BUDGET_MESSAGE, EXIT_BUDGET
from relayjax.study.bundle import BundleLimits, bundle_head, bundle_paths, unpack_bundle
from relayjax.study.claims import claims_text
from relayjax.study.config import (
    ALGOS,
    FAMILY_NAMES,
    FAMILY_PRESETS,
    PRESETS,
    StudyConfig,
    family_presets,
    freeze_overrides,
    parse_family_overrides,
    study_algos,
)
from relayjax.study.pipeline import Study


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m relayjax.study",
        description="The paper's reproduction study for one env, resumable: train every "
        "algorithm, STA and the naive method, relay-evaluate them, write the tables and study.md. "
        "Rerun the same command to continue a stopped study.",
        epilog="exit codes: 0 done (with --train-only: that family's runs), 2 bad input, "
        "3 budget reached (rerun to continue). "
        "See the package docstring (python -c 'import relayjax.study; help(relayjax.study)') for "
        "running it in short calls on machines wiped between them, with --budget-s, --bundle "
        "and the --bundle-* limits.",
    )
    _add_training_args(p.add_argument_group("training"))
    _add_evaluation_args(p.add_argument_group("relay and ordinary evaluation, analyses"))
    _add_call_args(p.add_argument_group("calls: budget and bundles"))
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    compile_cache.add_argument(p)
    return p


# g below: an argparse argument group (`ArgumentParser.add_argument_group`'s)


def _add_training_args(g: Any) -> None:
    g.add_argument("--env", default="hopper", help="environment (default hopper)")
    g.add_argument("--out", required=True, help="study directory (runs/, matrix/, study.md, ...)")
    g.add_argument(
        "--preset",
        default="default",
        choices=PRESETS,
        help="training preset: default (GPU-sized), cpu (a 2-core CPU), tiny (tests)",
    )
    paper_of = {"off": "one env, 3M steps", "on": "16 envs: the PPO that learns Hopper in 1M steps"}
    for family, who in (("off", "SAC / TD3 / STA / naive"), ("on", "PPO / SA-PPO / ATLA-PPO")):
        g.add_argument(
            f"--preset-{family}-policy",
            dest=f"preset_{family}",
            default=None,
            choices=FAMILY_PRESETS,
            help=f"training preset of the {who} runs instead of --preset; also paper "
            f"({paper_of[family]})",
        )
    g.add_argument("--seeds", type=int, default=5, help="agents per algorithm (default 5)")
    g.add_argument(
        "--algos",
        default=",".join(ALGOS),
        help=f"comma-separated populations (default {','.join(ALGOS)}); STA and the naive "
        "method are always added, SAC too",
    )
    g.add_argument(
        "--steps-off-policy",
        type=float,
        default=None,
        help="env steps per SAC / TD3 / STA / naive agent (default: the preset's SAC run length)",
    )
    g.add_argument(
        "--steps-on-policy",
        type=float,
        default=None,
        help="env steps per PPO / SA-PPO / ATLA-PPO agent (default: the preset's PPO run length)",
    )
    for family, who in (("off", "SAC / TD3 / STA / naive"), ("on", "PPO / SA-PPO / ATLA-PPO")):
        g.add_argument(
            f"--set-{family}-policy",
            dest=f"set_{family}",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help=f"config override for every {who} run whose config has the field "
            "(repeatable), as train.py's --set",
        )
    g.add_argument(
        "--train-only",
        default=None,
        choices=tuple(FAMILY_NAMES),
        help="train only this family's runs (off: SAC, TD3, STA; on: PPO, SA-PPO, ATLA), e.g. "
        "the paper's 16-env PPO on a CPU, then stop; a later call without it does the rest",
    )
    g.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="training runs side by side, each in its own process on the same device "
        "(default 1; the naive method still waits for the relay matrix)",
    )
    g.add_argument(
        "--eval-on-host",
        choices=("on", "off"),
        default="off",
        help="play the training runs' evaluations on the host CPU beside the accelerator's "
        "training (train.py's flag); off (default): on the device",
    )


def _add_evaluation_args(g: Any) -> None:
    m = g.add_mutually_exclusive_group()
    m.add_argument("--paper-protocol", action="store_true", help="the paper's relay protocol")
    m.add_argument(
        "--tiny-protocol", action="store_true", help="a tiny one (M=8, T=100, K=2, L=20)"
    )
    g.add_argument(
        "--naive-agents", type=int, default=None, help="N_a: SAC strangers' state files (all)"
    )
    g.add_argument("--max-batch", type=int, default=8192, help="envs per relay device call")
    g.add_argument(
        "--agents-per-call",
        type=int,
        default=None,
        help="test agents per relay call (default: all of an architecture; 1 with --preset tiny)",
    )
    g.add_argument(
        "--ordinary-episodes",
        type=int,
        default=None,
        help="Table 4's ordinary rows: relayjax.evaluate episodes per agent (100; 4 with --preset "
        "tiny; 0: the training runs' own last evaluation)",
    )
    g.add_argument("--no-tsne", action="store_true", help="skip the t-SNE figure")


def _add_call_args(g: Any) -> None:
    g.add_argument(
        "--budget-s",
        type=float,
        default=None,
        help="stop cleanly (exit 3) before this many seconds of wall time",
    )
    g.add_argument(
        "--bundle",
        default=None,
        metavar="FILE.tar.gz",
        help="pack the study at the end (FILE; past --bundle-part-mib also FILE.1.tar.gz, ...)",
    )
    g.add_argument(
        "--bundle-part-mib",
        type=float,
        default=None,
        metavar="MIB",
        help="start a further part of the bundle where a part would pass MIB MiB compressed, "
        "a larger file in pieces of a part each (default: one part), for whatever carries it "
        "with a per-file limit: some MiB under that limit, e.g. 14 for files of at most 16 MiB",
    )
    g.add_argument(
        "--bundle-max-parts",
        type=int,
        default=None,
        metavar="N",
        help="at most N parts: compile-cache entries are left out to keep within it, and a "
        "bundle past it is written with a warning (default: no limit)",
    )
    g.add_argument(
        "--bundle-max-mib",
        type=float,
        default=None,
        metavar="MIB",
        help="at most MIB MiB compressed in all, as --bundle-max-parts (default: no limit)",
    )
    g.add_argument(
        "--from-bundle",
        default=None,
        nargs="+",
        metavar="FILE.tar.gz",
        help="unpack FILE and its further parts into --out first (FILE's parts may follow it, "
        "as a glob like bundle/hopper*.tar.gz gives them)",
    )


def _steps(x: float | None, flag: str) -> int | None:
    if x is None:
        return None
    if x != int(x) or x < 1:
        raise ValueError(f"{flag} must be a positive whole number, got {x}")
    return int(x)


def _mib(x: float | None, flag: str) -> int | None:
    if x is None:
        return None
    if not x > 0:
        raise ValueError(f"{flag} must be > 0, got {x}")
    return int(x * 2**20)


def config_from_args(args: argparse.Namespace, command: str) -> StudyConfig:
    """The study's one config from `build_parser()`'s arguments; the families' overrides are
    typed and checked here, before anything trains."""
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    overrides = parse_family_overrides(
        args.env,
        family_presets(args.preset, args.preset_off, args.preset_on),
        study_algos(algos),
        {"off": args.set_off, "on": args.set_on},
    )
    return StudyConfig(
        args.env,
        Path(args.out),
        preset=args.preset,
        seeds=args.seeds,
        algos=tuple(algos),
        steps_off_policy=_steps(args.steps_off_policy, "--steps-off-policy"),
        steps_on_policy=_steps(args.steps_on_policy, "--steps-on-policy"),
        preset_off_policy=args.preset_off,
        preset_on_policy=args.preset_on,
        overrides_off=freeze_overrides(overrides.get("off", {})),
        overrides_on=freeze_overrides(overrides.get("on", {})),
        protocol="paper" if args.paper_protocol else "tiny" if args.tiny_protocol else None,
        naive_agents=args.naive_agents,
        budget_s=args.budget_s,
        bundle=Path(args.bundle) if args.bundle else None,
        bundle_limits=BundleLimits(
            part_bytes=_mib(args.bundle_part_mib, "--bundle-part-mib"),
            max_parts=args.bundle_max_parts,
            total_bytes=_mib(args.bundle_max_mib, "--bundle-max-mib"),
        ),
        max_batch=args.max_batch,
        agents_per_call=args.agents_per_call,
        tsne=not args.no_tsne,
        ordinary_episodes=args.ordinary_episodes,
        train_only=args.train_only,
        jobs=args.jobs,
        eval_on_host=args.eval_on_host == "on",
        progress=not args.quiet,
        command=command,
    )


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    compile_cache.enable(args.compile_cache)
    command = "python -m relayjax.study " + shlex.join(argv)
    try:
        study = Study(config_from_args(args, command))
        if args.from_bundle:
            unpack_bundle(bundle_head(bundle_paths(args.from_bundle)), Path(args.out), study.log)
        with compile_cache.counting() as cache_use:
            res = study.run()
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    if compile_cache.current_dir() is not None:
        print(cache_use.summary())
    if res.claims is not None:
        print(claims_text(res.claims))
    if res.report is not None:
        print(f"wrote {res.report}")
    if res.exit_code == EXIT_BUDGET:
        print(BUDGET_MESSAGE)
    return res.exit_code
