"""`python -m relayjax.zoo`: list the zoo, check it, or (maintainers) fill it from training runs."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from relayjax import relay, relay_matrix, sharding, zoo


def _states_protocol(argv: Sequence[str] | None) -> relay.Protocol:
    """The default protocol of `states --env ENV`: ENV's shipped one, else STATES_PROTOCOL."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--env")
    known, _ = pre.parse_known_args(argv)
    if known.env in zoo.envs() and zoo.manifest(known.env).get("states"):
        return zoo.protocol(known.env)
    return relay.Protocol(**zoo.STATES_PROTOCOL)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m relayjax.zoo",
        description=zoo.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="cmd")
    sub.add_parser("list", help="the zoo's agents per env (the default)")
    sub.add_parser("verify", help="check every env's folder against its manifest")
    add = sub.add_parser("add", help="replace an env's zoo by the policies of training runs")
    add.add_argument("runs", nargs="+", help="relayjax.train run directories")
    add.add_argument("--env", required=True)
    add.add_argument("--trained-on", required=True, help="the machine, e.g. 'NVIDIA H100 80GB'")
    add.add_argument("--command", required=True, help="the command that trained the runs")
    add.add_argument("--notes", default="")
    add.add_argument(
        "--keep", action="store_true", help="add the runs' agents to the env's zoo, not replace it"
    )
    add.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        metavar="SEED",
        help="only these seeds' policies of each run (default: all)",
    )
    st = sub.add_parser(
        "states",
        help="make the env's agents' controllable states for a protocol and ship them",
        description="Plays every agent's stranger episodes and reference replay (the relay "
        "matrix of the zoo's agents) and writes their state files into the zoo; agents that "
        "have theirs for the protocol keep them. Protocol defaults: the env's shipped protocol "
        f"if it has one, else {zoo.STATES_PROTOCOL} and the paper's for the rest.",
    )
    st.add_argument("--env", required=True)
    st.add_argument("--max-batch", type=int, default=8192, help="envs per device call")
    sharding.cpu_devices_argument(st)
    base = _states_protocol(argv)
    relay_matrix.add_protocol_arguments(st, base)
    args = p.parse_args(argv)
    if args.cmd == "states":
        try:
            sharding.use_cpu_cores(args.cpu_devices)  # before anything starts jax's backends
            protocol = relay_matrix.protocol_from_args(args, base)
            result = zoo.add_states(args.env, protocol, max_batch=args.max_batch)
        except (ValueError, FileNotFoundError) as e:
            raise SystemExit(f"relayjax.zoo states: {e}") from None
        print(result.failure.markdown())
        print(zoo.describe(args.env))
        return 0
    if args.cmd == "add":
        try:
            path = zoo.add_runs(
                args.env,
                args.runs,
                args.trained_on,
                args.command,
                args.notes,
                keep=args.keep,
                seeds=args.seeds,
            )
        except (ValueError, FileNotFoundError) as e:
            raise SystemExit(f"relayjax.zoo add: {e}") from None
        print(f"wrote {path}")
        print(zoo.describe(args.env))
        return 0
    if not zoo.envs():
        print("the zoo is empty")
        return 0
    bad = 0
    for env in zoo.envs():
        if args.cmd == "verify":
            problems = zoo.verify(env)
            bad += len(problems)
            print(f"zoo:{env}: " + ("ok" if not problems else "; ".join(problems)))
        else:
            print(zoo.describe(env) + "\n")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
