"""STA variants against a fixed stranger suite: relay failure per stranger group, ordinary
return and falls, per variant (the table of docs/results.md, "STA as the authors ran it").

    # on the GPU: relay-test trained runs against a finished study's stranger states
    python benchmarks/sta_variants.py relay --states STUDY/matrix/states \
        --protocol STUDY/matrix/summary.json --runs runs/sta_new runs/sac ... --out relay.json
    # anywhere: the table, one row per run, one column per stranger group
    python benchmarks/sta_variants.py table relay.json ... --out table.md

`relay` pools the test states of every stranger that the study kept (its summary.json lists
the flagged ones) into one batch, plays every run's policies from them for L steps (the
protocol's length) in one program per architecture (`relay.relay_evaluate`), and also plays
`--episodes` ordinary episodes per policy from d0 (`evaluate.evaluate_policies`). The JSON has,
per policy: its run, method, seed, failures and states per stranger, ordinary returns and falls.
A policy's failure rate on a stranger group is the mean over that group's strangers (its own
states left out where it is one of them), as in the paper's Table 1 cells; the run's figure is
the mean and std over its seeds.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from relayjax import checkpoint, evaluate, relay, relay_matrix
from relayjax.envs import make_env

GROUP_ORDER = ("sac", "td3", "ppo", "sappo", "atla")


def _stranger_group(name: str) -> str:
    return name.split("_s")[0]


def load_suite(
    states_dir: Path, protocol_file: Path, max_states: int | None = None
) -> tuple[relay.Protocol, list[dict]]:
    """The kept strangers' test states: [{name, group, snapshots}], in file order; with
    `max_states`, a seeded random subset of each stranger's (as the protocol's max_states)."""
    summary = json.loads(protocol_file.read_text())
    protocol = relay_matrix.load_protocol(protocol_file)
    if max_states is not None:
        protocol = dataclasses.replace(protocol, max_states=int(max_states))
    left_out = set(summary.get("excluded", [])) | set(summary.get("flagged", []))
    suite = []
    for f in sorted(states_dir.glob("*.npz")):
        st = relay.load_states(f)
        name = str(st.meta.get("agent") or f.name.split(".")[0])
        if name in left_out or st.flagged:
            continue
        idx = st.test_indices(protocol)
        suite.append(
            {"name": name, "group": _stranger_group(name), "snapshots": st.snapshots.take(idx)}
        )
    if not suite:
        raise ValueError(f"{states_dir}: no kept stranger state files")
    return protocol, suite


def relay_runs(args: argparse.Namespace) -> dict:
    protocol, suite = load_suite(Path(args.states), Path(args.protocol), args.max_states)
    paths = checkpoint.find_policies(args.runs)
    policies = [checkpoint.load_policy(p) for p in paths]
    env = make_env(policies[0].meta["env"])
    pooled = jax.tree.map(lambda *xs: np.concatenate(xs), *[s["snapshots"] for s in suite])
    bounds = np.cumsum([0] + [len(s["snapshots"].t) for s in suite])
    t0 = time.perf_counter()
    res = relay.relay_evaluate(policies, pooled, protocol.length, env=env, max_batch=args.max_batch)
    relay_s = time.perf_counter() - t0
    failed = res.failed()  # [P, N]
    t1 = time.perf_counter()
    eps = evaluate.evaluate_policies(
        env, policies, episodes=args.episodes, max_batch=args.max_batch
    )
    ordinary_s = time.perf_counter() - t1
    out = []
    for p, path, pol, ep in zip(range(len(paths)), paths, policies, eps, strict=True):
        per = {}
        for k, s in enumerate(suite):
            lo, hi = int(bounds[k]), int(bounds[k + 1])
            per[s["name"]] = [int(failed[p, lo:hi].sum()), hi - lo]
        out.append(
            {
                "policy": str(path),
                "run": path.parent.parent.name,
                "method": pol.meta.get("method"),
                "seed": pol.meta.get("seed"),
                "buffers_lost": pol.meta.get("buffers_lost", []),
                "relay": per,
                "ordinary_return": float(np.mean(ep.ret)),
                "ordinary_falls": float(np.mean(ep.terminated)),
                "ordinary_episodes": int(ep.ret.shape[0]),
            }
        )
    return {
        "env": env.name,
        "device": jax.devices()[0].device_kind,
        "date": datetime.date.today().isoformat(),
        "command": " ".join(sys.argv),
        "protocol": protocol.to_dict(),
        "strangers": [s["name"] for s in suite],
        "relay_s": relay_s,
        "ordinary_s": ordinary_s,
        "env_steps_relay": int(len(policies) * bounds[-1] * protocol.length),
        "policies": out,
    }


def _agent_name(p: dict) -> str:
    """The stranger name a tested policy has when it is one of the strangers itself (its file
    name: runs/sac/policies/sac_s0.policy is stranger sac_s0)."""
    return Path(p["policy"]).stem


STEADY = 0.10  # an agent is steady when it falls in at most this share of ordinary episodes


def _steady(pols: Sequence[dict], rate) -> str:
    """'k: m ± s': how many of a run's agents are steady, and their relay failure (all groups)."""
    rates = [rate(p, None) for p in pols if p["ordinary_falls"] <= STEADY]
    return f"{len(rates)}: {_mean_std(rates)}" if rates else "0"


def _mean_std(xs: Sequence[float]) -> str:
    xs = [x for x in xs if not math.isnan(x)]
    if not xs:
        return "-"
    return f"{100 * np.mean(xs):.1f} ± {100 * np.std(xs):.1f}"


def table(results: Sequence[dict], labels: dict[str, str] | None = None) -> str:
    """Markdown: one row per run (label), relay failure % per stranger group (mean ± std over
    the run's seeds of each agent's mean over the group's strangers, its own states left out
    as in the relay matrix), all groups, ordinary return and falls, and how many of the run's
    agents are steady (ordinary falls <= STEADY) with their relay failure over all groups."""
    labels = labels or {}
    rows: dict[str, list[dict]] = {}
    for r in results:
        for p in r["policies"]:
            rows.setdefault(p["run"], []).append(p)
    present = {_stranger_group(s) for r in results for s in r["strangers"]}
    groups = [g for g in GROUP_ORDER if g in present]
    head = ["variant", "seeds", *[f"{g} strangers" for g in groups], "all"]
    head += ["ordinary return", "ordinary falls %", f"steady agents: all (falls <= {STEADY:.0%})"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for run, pols in rows.items():

        def rate(p: dict, group: str | None) -> float:
            cells = [
                f / n
                for s, (f, n) in p["relay"].items()
                if n and s != _agent_name(p) and (group is None or _stranger_group(s) == group)
            ]
            return float(np.mean(cells)) if cells else math.nan

        cells = [_mean_std([rate(p, g) for p in pols]) for g in groups]
        ret = [p["ordinary_return"] for p in pols]
        lost = sum(bool(p["buffers_lost"]) for p in pols)
        name = labels.get(run, run) + (f" ({lost} resumed without buffers)" if lost else "")
        lines.append(
            "| "
            + " | ".join(
                [
                    name,
                    str(len(pols)),
                    *cells,
                    _mean_std([rate(p, None) for p in pols]),
                    f"{np.mean(ret):.0f} ± {np.std(ret):.0f}",
                    _mean_std([p["ordinary_falls"] for p in pols]),
                    _steady(pols, rate),
                ]
            )
            + " |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("relay", help="relay-test runs against a stranger suite (GPU)")
    r.add_argument("--states", required=True, help="a study's matrix/states directory")
    r.add_argument("--protocol", required=True, help="that matrix's summary.json")
    r.add_argument("--runs", nargs="+", required=True, help="run directories or .policy files")
    r.add_argument("--episodes", type=int, default=100, help="ordinary episodes per policy")
    r.add_argument(
        "--max-states", type=int, default=None, help="test states per stranger (default: all)"
    )
    r.add_argument("--max-batch", type=int, default=8192)
    r.add_argument("--out", required=True)
    t = sub.add_parser("table", help="the markdown table of relay outputs")
    t.add_argument("results", nargs="+")
    t.add_argument("--label", action="append", default=[], metavar="RUN=TEXT")
    t.add_argument("--out")
    args = p.parse_args(argv)
    try:
        if args.cmd == "relay":
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(json.dumps(relay_runs(args), indent=1))
            print(f"wrote {args.out}")
        else:
            labels = dict(x.split("=", 1) for x in args.label)
            text = table([json.loads(Path(f).read_text()) for f in args.results], labels)
            if args.out:
                Path(args.out).write_text(text)
            print(text)
    except (ValueError, FileNotFoundError, OSError) as e:
        raise SystemExit(f"error: {e}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
