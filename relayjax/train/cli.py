"""The command line of `python -m relayjax.train`: its flags, the checks of a --resume's flags,
and `main`."""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from relayjax import compile_cache, nonfinite, outputs
from relayjax.agents import ALGOS, get_agent
from relayjax.agents.base import PRESETS, check_preset, replace_config
from relayjax.envs import ENV_NAMES, make_env
from relayjax.physics import PHYSICS
from relayjax.relay_probe import RelayProbe
from relayjax.sources import SourceSpec, add_source_args
from relayjax.train import stopping
from relayjax.train.buffers import BUFFERS_DIR, REPLAY_AUTO_LIMIT
from relayjax.train.export import SUMMARY_FILE
from relayjax.train.loop import StopTraining, resume, train_spec
from relayjax.train.spec import (
    REPLAY_MODES,
    RUN_FILE,
    RunSpec,
    add_overrides_flag,
    default_run_dir,
    load_spec,
    make_spec,
    parse_overrides,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m relayjax.train",
        description=(
            "Train a population of RL agents on MuJoCo XLA (MJX): --seeds N agents with their\n"
            "own keys, params, replay buffers and envs, in one jitted program. Writes metrics,\n"
            "TensorBoard logs, checkpoints, one .policy per seed and a learning-curve PNG to --out."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "Config fields (network sizes, learning rates, envs per seed, updates per step, ...)\n"
            "come from the preset and can be changed with --set; --list-config prints them.\n\n"
            "examples:\n"
            "  python -m relayjax.train --env hopper --algo sac --seeds 8\n"
            "  python -m relayjax.train --env inverted_pendulum --algo td3 --preset cpu\n"
            "  python -m relayjax.train --env hopper --sta --seeds 4 --set hidden=128,128\n"
            "  python -m relayjax.train --resume runs/hopper/sac-20260101-120000 --steps 2e6"
        ),
    )
    _add_run_flags(p)
    _add_eval_flags(p.add_argument_group("evaluation (deterministic policy, episodes from d0)"))
    g = p.add_argument_group("checkpoints and logging")
    _add_checkpoint_flags(g)
    _add_relay_flags(g)
    g.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard logs")
    g.add_argument("--quiet", action="store_true", help="no progress bar or notes")
    compile_cache.add_argument(g)
    add_source_args(p)
    return p


def _add_run_flags(p: argparse.ArgumentParser) -> None:
    """What to train, and where."""
    p.add_argument(
        "--env", default="hopper", help=f"environment: {', '.join(ENV_NAMES)} (default hopper)"
    )
    p.add_argument("--algo", default="sac", help=f"algorithm: {', '.join(ALGOS)} (default sac)")
    p.add_argument(
        "--seeds",
        type=int,
        default=1,
        help="number of agents trained together in one program (default 1)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="first seed; agent i uses PRNGKey(seed + i) (default 0)"
    )
    p.add_argument(
        "--steps",
        type=float,
        default=None,
        help="env steps per agent (e.g. 1e6), rounded up to whole chunks; default: the preset's",
    )
    p.add_argument(
        "--preset",
        default="default",
        help=f"hyperparameter preset: {', '.join(PRESETS)}. default: sized for a GPU (the "
        "default); paper: Spinning Up's setting; cpu: a few minutes on a 2-core CPU; tiny: tests",
    )
    add_overrides_flag(
        p, "change a config field, e.g. --set hidden=64,64 --set learn_alpha=false (repeatable)"
    )
    p.add_argument("--list-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("--out", default=None, help="run directory (default: runs/ENV/ALGO-TIME)")
    p.add_argument(
        "--resume",
        default=None,
        metavar="DIR",
        help="continue the run in DIR from its last checkpoint (its settings are reused; "
        "--steps may extend it)",
    )


def _add_eval_flags(g: Any) -> None:
    g.add_argument(
        "--evals",
        type=int,
        default=None,
        help="evaluations spread over the run, plus one before training (0: none); "
        "default 10, or 4 with the cpu/tiny presets",
    )
    g.add_argument(
        "--eval-episodes",
        type=int,
        default=None,
        help="episodes per evaluation and seed; default 16, or 4 with the cpu/tiny presets",
    )
    g.add_argument(
        "--eval-steps",
        type=int,
        default=1000,
        help="steps per evaluation episode, at most (default 1000)",
    )


def _add_checkpoint_flags(g: Any) -> None:
    g.add_argument(
        "--checkpoint-minutes",
        type=float,
        default=5.0,
        help="minutes between orbax checkpoints (default 5; 0: after every chunk); always one at "
        "the end",
    )
    g.add_argument(
        "--budget-s",
        type=float,
        default=None,
        metavar="SECONDS",
        help="stop cleanly (exit 3) before this many seconds of wall time, the last chunk "
        "checkpointed (with the buffers where the run keeps them); --resume goes on from it. "
        "SIGTERM or Ctrl-C stop the same way after the chunk in play",
    )
    g.add_argument(
        "--checkpoint-replay",
        default="auto",
        choices=REPLAY_MODES,
        help=f"put replay buffers (and STA's pools) in checkpoints: auto (default) = when all "
        f"seeds' buffers take <= {REPLAY_AUTO_LIMIT >> 30} GiB (otherwise a resume starts with "
        f"empty buffers); local = beside the checkpoints of a stop and of the end in "
        f"{BUFFERS_DIR}/, for a resume on this machine, while the checkpoints stay small "
        "enough to travel (the study's bundles); a resume from a periodic one refills them",
    )
    g.add_argument(
        "--eval-on-host",
        default="off",
        choices=("on", "off"),
        help="play the evaluations on the host CPU in a thread beside the accelerator's "
        "training (relayjax.host_eval); off (default): on the device, which was faster on "
        "the GPU hosts timed (docs/results.md)",
    )
    g.add_argument(
        "--physics",
        default=None,
        choices=PHYSICS,
        help="the physics implementation: jax (MJX's, brax's own; the default) or warp (MuJoCo "
        "Warp, NVIDIA GPUs: 1.5-8x the physics speed, pip install 'relayjax[warp]'); "
        "default $RELAYJAX_PHYSICS, else jax. A resumed run keeps its own",
    )
    g.add_argument(
        "--on-nonfinite",
        default="stop",
        choices=nonfinite.MODES,
        help="a seed whose losses, gradient norms or parameters go NaN/inf: stop (default) the "
        "run with an error naming it, its last finite checkpoint kept; drop: go on without "
        "that seed (not exported; summary.json says why)",
    )


def _add_relay_flags(g: Any) -> None:
    """--relay-states: relay failure measured at each evaluation (relayjax.relay_probe)."""
    g.add_argument(
        "--relay-states",
        nargs="+",
        metavar="FILE",
        default=None,
        help="at each evaluation, also the relay failure rate from these states (state files "
        "of either format, zoo:ENV[/METHOD]; relayjax.relay_probe): seeds x states x L env "
        "steps per evaluation. Not kept by --resume: give it again",
    )
    g.add_argument(
        "--relay-length",
        type=int,
        default=None,
        metavar="L",
        help="steps after take-over for --relay-states (default: the first file's protocol L, "
        "else 500)",
    )
    g.add_argument(
        "--relay-max-states",
        type=int,
        default=None,
        metavar="N",
        help="at most N of the --relay-states (a fixed seeded subset; the paper's authors used 20)",
    )


def _fail(msg: str) -> SystemExit:
    return SystemExit(f"error: {msg}")


# flags a resume applies; the rest would change the run and are refused when given
RESUME_APPLIES = ("steps", "checkpoint_minutes", "evals", "on_nonfinite", "resume")
# the relay probe is not part of the run (not in run.json): a resume names it again
RESUME_RUNTIME = (
    "budget_s",
    "eval_on_host",
    "no_tensorboard",
    "quiet",
    "compile_cache",
    "relay_states",
    "relay_length",
    "relay_max_states",
)


def given_flags(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> dict[str, Any]:
    """{dest: value} of the flags given on the command line, whatever their values (a flag
    equal to its default counts): `parser` parsed again with every default suppressed."""
    quiet = copy.deepcopy(parser)
    for action in quiet._actions:  # argparse has no public way to list or clear defaults
        action.default = argparse.SUPPRESS
    return vars(quiet.parse_args(argv))


def _flag(dest: str) -> str:
    return "--set" if dest == "overrides" else "--" + dest.replace("_", "-")


def check_resume_flags(given: dict[str, Any], spec: RunSpec) -> None:
    """Refuse (ValueError saying why) each flag given with --resume that it would not apply:
    one that would change the run (its env, algorithm, seeds, config, reset source,
    evaluation or checkpoint contents), or one that means another command (--out,
    --list-config)."""
    run = spec.to_json()  # its settings as run.json shows them
    source = run["source_args"]
    bad = []
    for dest in sorted(given):
        if dest in RESUME_APPLIES or dest in RESUME_RUNTIME:
            continue
        have = source.get(dest) if dest in source else run.get(dest)
        was = f" (the run has {have})" if dest in source or dest in run else ""
        bad.append(f"{_flag(dest)}{was}")
    if bad:
        raise ValueError(
            "--resume reuses the run's own settings (run.json); these would change "
            f"it or mean another command: drop {', '.join(bad)} (--steps, --evals, "
            "--checkpoint-minutes and --on-nonfinite may change on resume)"
        )


def _parse_steps(value: float | None) -> int | None:
    if value is None:
        return None
    if not math.isfinite(value) or value != int(value) or value < 1:
        raise ValueError(f"--steps must be a positive whole number, got {value}")
    return int(value)


def main(argv: Sequence[str] | None = None) -> Path | None:
    """The CLI; returns the run directory (None for --list-config)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    compile_cache.enable(args.compile_cache)
    try:
        return _main(parser, args, argv)
    except OSError as e:  # a full or read-only disk met on the way: the checkpoints stay
        raise _fail(outputs.os_error_line(e)) from None
    except (ValueError, NotImplementedError, ImportError) as e:
        raise _fail(" ".join(str(e).split())) from None


def _main(
    parser: argparse.ArgumentParser, args: argparse.Namespace, argv: Sequence[str] | None
) -> Path | None:
    steps = _parse_steps(args.steps)
    on_host = args.eval_on_host == "on"
    budget = stopping.budget_callback(args.budget_s) if args.budget_s is not None else None
    with stopping.SignalStop() as signals:
        runtime: dict[str, Any] = dict(
            progress=not args.quiet,
            tensorboard=not args.no_tensorboard,
            eval_on_host=on_host,
            callback=stopping.chain(budget, signals.callback),
        )
        try:
            if args.resume is not None:
                run_dir = _resume(parser, args, argv, steps, runtime)
            else:
                run_dir = _train(args, steps, runtime)
        except StopTraining as e:
            print(e, file=sys.stderr)
            raise SystemExit(stopping.EXIT_STOPPED) from None
    if run_dir is None:  # --list-config
        return None
    if not args.quiet:
        _print_summary(run_dir)
    return run_dir


def _resume(
    parser: argparse.ArgumentParser,
    args: argparse.Namespace,
    argv: Sequence[str] | None,
    steps: int | None,
    runtime: dict[str, Any],
) -> Path:
    """--resume DIR: the flags given checked against the run's own, then `resume`."""
    spec = load_spec(args.resume)
    given = given_flags(parser, argv)
    check_resume_flags(given, spec)
    outputs.check_writable(args.resume)
    try:
        return resume(
            args.resume,
            steps,
            checkpoint_minutes=given.get("checkpoint_minutes"),
            evals=given.get("evals"),
            on_nonfinite=given.get("on_nonfinite"),
            relay_probe=_relay_probe(args, spec.env, spec.physics),
            **runtime,
        )
    except StopTraining as e:
        raise StopTraining(f"{e}; continue it with --resume {args.resume}") from None


def _train(args: argparse.Namespace, steps: int | None, runtime: dict[str, Any]) -> Path | None:
    """A new run from the flags (or, --list-config, its config printed and None)."""
    agent = get_agent(args.algo)
    if args.env not in ENV_NAMES:
        raise ValueError(f"unknown env {args.env!r}; choose one of {', '.join(ENV_NAMES)}")
    base = agent.default_config(args.env, check_preset(args.preset))
    overrides = parse_overrides(base, args.overrides)
    if args.list_config:
        cfg = replace_config(base, overrides)
        for f in dataclasses.fields(cfg):
            print(f"{f.name} = {getattr(cfg, f.name)!r}")
        return None
    spec = make_spec(
        args.env,
        args.algo,
        args.seeds,
        steps,
        args.preset,
        overrides,
        SourceSpec.from_args(args),
        seed=args.seed,
        evals=args.evals,
        eval_episodes=args.eval_episodes,
        eval_steps=args.eval_steps,
        checkpoint_minutes=args.checkpoint_minutes,
        checkpoint_replay=args.checkpoint_replay,
        on_nonfinite=args.on_nonfinite,
        physics=args.physics,
    )
    probe = _relay_probe(args, spec.env, spec.physics)
    out = Path(args.out) if args.out else default_run_dir(spec)
    if (out / RUN_FILE).exists():
        raise ValueError(
            f"{out} already holds a run; continue it with --resume {out} or choose another --out"
        )
    try:
        return train_spec(spec, out, relay_probe=probe, **runtime)
    except StopTraining as e:
        raise StopTraining(f"{e}; continue it with --resume {out}") from None


def _relay_probe(
    args: argparse.Namespace, env_name: str, physics: str = "jax"
) -> RelayProbe | None:
    """The --relay-states probe (relayjax.relay_probe), None without the flag."""
    if not args.relay_states:
        if args.relay_length is not None or args.relay_max_states is not None:
            raise ValueError("--relay-length / --relay-max-states need --relay-states")
        return None
    probe = RelayProbe.from_files(
        make_env(env_name, physics=physics),
        args.relay_states,
        args.relay_length,
        args.relay_max_states,
    )
    if not args.quiet:
        print(f"relay failure at each evaluation: {len(probe)} states, L = {probe.length}")
    return probe


def _print_summary(run_dir: Path) -> None:
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    print(f"run: {run_dir}")
    print(f"{'seed':>5} {'steps':>10} {'eval return':>12} {'failure rate':>13}  policy")
    for r in summary:
        if r.get("dropped"):
            print(f"{r['seed']:>5} {r['env_steps']:>10}  dropped: {r['dropped']}")
            continue
        ret, fail = r.get("eval_return"), r.get("eval_failure_rate")
        ret_s = f"{ret:12.1f}" if ret is not None else f"{'-':>12}"
        fail_s = f"{fail:13.2f}" if fail is not None else f"{'-':>13}"
        print(f"{r['seed']:>5} {r['env_steps']:>10} {ret_s} {fail_s}  {r['policy']}")
