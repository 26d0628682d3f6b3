"""The relay matrix's command line (`python -m relayjax.relay_matrix`): its parser, the
protocol flags (shared with `python -m relayjax.zoo`) and where a protocol comes from."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from relayjax import compile_cache, outputs, sharding, suites
from relayjax.relay.matrix import relay_matrix
from relayjax.relay.matrix_agents import DEFAULT_GROUP_BY, group_sort_key, parse_group_by
from relayjax.relay.protocol import Protocol
from relayjax.zoo import specs as zoo_specs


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


def protocol_base(argv: Sequence[str] | None) -> Protocol:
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
        base = protocol_base(argv)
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
