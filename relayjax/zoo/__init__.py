"""The zoo: small trained agents shipped with relayjax, so relay evaluation runs without training.

    python -m relayjax.zoo                                  # what is in it
    python -m relayjax.relay_matrix zoo:hopper --protocol zoo:hopper --out results/hopper_zoo
    python -m relayjax.zoo add --env hopper runs/hopper/sac runs/hopper/sta   # (maintainers)

Layout: `relayjax/zoo/<env>/` holds `.policy` files (relayjax.checkpoint's format, critics
included for Q detection) and `zoo.json`, the manifest: for every file its sha256, algorithm,
method, seed, training steps and final evaluation, and for the whole folder where and how the
agents were trained (the command, the machine, the date). `verify(env)` checks the folder
against its manifest; the tests run it on every env.

Everywhere a tool takes policy files or run directories (`checkpoint.find_policies`; the specs
are resolved by `relayjax.zoo.specs`, which imports nothing else of relayjax), the spec
`zoo:ENV` names every agent of an env's zoo and `zoo:ENV/METHOD` those of one method
(`sac`, `sta`, `ppo`, ...); where it takes one policy file (`checkpoint.load_policy`, e.g.
`python -m relayjax.render --stranger zoo:hopper/sac_s1 --test zoo:hopper/sta_s0`),
`zoo:ENV/AGENT` names one agent.

The zoo also ships its agents' controllable states for one protocol (`protocol(env)`, smaller
than the paper's: these agents fall within 1000 steps) in `<env>/states/`, named as in a relay
matrix's cache. relay_matrix takes state files from beside a policy, so with that protocol it
plays no stranger episodes: `python -m relayjax.relay_matrix zoo:hopper --protocol zoo:hopper`.
Where a tool takes state files, the same specs name them (`train --init-states zoo:hopper/sac`:
the naive method on the zoo's SAC agents' states; `analysis.tsne --states zoo:hopper`).
`add_states` (`python -m relayjax.zoo states`) makes them.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from relayjax.zoo.specs import (
    MANIFEST,
    PREFIX,
    ZOO_DIR,
    envs,
    expand_state_files,
    is_spec,
    manifest,
    policy_files,
    protocol_fields,
    resolve,
    state_files,
)

__all__ = [
    "MANIFEST",
    "PREFIX",
    "ZOO_DIR",
    "envs",
    "expand_state_files",
    "is_spec",
    "manifest",
    "policy_files",
    "protocol_fields",
    "resolve",
    "state_files",
    "protocol",
    "verify",
    "add_states",
    "add_runs",
    "describe",
]

FORMAT = "relayjax.zoo/1"
MAX_BYTES = 8 << 20  # the zoo ships inside the package: a few MB in all
STATES_DIR = "states"
# the protocol of the shipped state files unless `add_states` is given another: the paper's
# numbers scaled to agents that hop for a few hundred steps, and a few minutes on a CPU
STATES_PROTOCOL = {
    "episodes": 20,
    "horizon": 400,
    "length": 200,
    "lengths": [50, 100, 200],
    "thresholds": [300.0, 600.0],
}


def protocol(env: str, zoo_dir: str | os.PathLike = ZOO_DIR) -> Any:
    """The relay Protocol the env's shipped state files were made with; ValueError if none."""
    from relayjax.relay import Protocol  # lazy, as in verify

    return Protocol(**protocol_fields(env, zoo_dir))


def verify(env: str, zoo_dir: str | os.PathLike = ZOO_DIR) -> list[str]:
    """Problems with the env's folder: files missing, not matching their sha256 or their policy's
    meta, or not in the manifest; and the zoo over MAX_BYTES. Empty when all is well."""
    # lazy: listing the zoo needs neither jax nor MJX
    from relayjax import checkpoint

    m = manifest(env, zoo_dir)
    folder = Path(zoo_dir) / env
    problems = []
    if m.get("format") != FORMAT:
        problems.append(f"{MANIFEST}: format {m.get('format')!r}, expected {FORMAT!r}")
    listed = {a["file"] for a in m["agents"]}
    for a in m["agents"]:
        path = folder / a["file"]
        if not _intact(path, a, problems):
            continue
        meta = checkpoint.load_policy(path).meta
        for k in ("env", "algo", "seed", "method"):
            if meta.get(k) != a.get(k):
                problems.append(f"{a['file']}: meta {k} = {meta.get(k)!r}, manifest {a.get(k)!r}")
    for p in folder.glob(f"*{checkpoint.POLICY_SUFFIX}"):
        if p.name not in listed:
            problems.append(f"{p.name}: not in {MANIFEST}")
    problems += _verify_states(env, m, folder)
    total = sum(p.stat().st_size for p in Path(zoo_dir).rglob("*") if p.is_file())
    if total > MAX_BYTES:
        problems.append(f"the zoo holds {total / 2**20:.1f} MiB (> {MAX_BYTES / 2**20:.0f} MiB)")
    return problems


def _intact(path: Path, entry: dict[str, Any], problems: list[str]) -> bool:
    """Whether a manifest entry's file exists (appending to `problems` if it is missing or its
    sha256 is not the entry's)."""
    from relayjax import relay

    if not path.is_file():
        problems.append(f"{entry['file']}: missing")
        return False
    if relay.file_sha256(path) != entry["sha256"]:
        problems.append(f"{entry['file']}: sha256 differs from the manifest's")
    return True


def _verify_states(env: str, m: dict[str, Any], folder: Path) -> list[str]:
    """The state files: listed, intact, and named as relay_matrix looks for them (the agent's
    hash and the protocol's digest: a changed policy or relay cache version shows here)."""
    from relayjax import checkpoint, relay, relay_matrix

    states = m.get("states")
    on_disk = {p.relative_to(folder).as_posix() for p in (folder / STATES_DIR).glob("*.npz")}
    if not states:
        return [f"{f}: not in {MANIFEST}" for f in sorted(on_disk)]
    problems = []
    digest = relay.Protocol(**states["protocol"]).states_digest(env)
    sha_of = {a["file"]: a["sha256"] for a in m["agents"]}
    for e in states["files"]:
        path = folder / e["file"]
        if not _intact(path, e, problems):
            continue
        agent_sha = sha_of.get(e["agent"])
        if agent_sha is None:
            problems.append(f"{e['file']}: states of {e['agent']}, which is not in the zoo")
            continue
        name = checkpoint.load_policy(folder / e["agent"]).name
        want = relay_matrix.states_file_name(name, agent_sha, digest)
        if path.name != want:
            problems.append(
                f"{e['file']}: relay_matrix looks for {STATES_DIR}/{want} (made with another "
                "policy or relay cache version: python -m relayjax.zoo states)"
            )
        if relay.load_states(path).meta.get("policy_sha256") != agent_sha:
            problems.append(f"{e['file']}: meta policy_sha256 is not {e['agent']}'s")
    listed = {e["file"] for e in states["files"]}
    problems += [f"{f}: not in {MANIFEST}" for f in sorted(on_disk - listed)]
    return problems


def add_states(
    env: str,
    protocol: Any = None,
    zoo_dir: str | os.PathLike = ZOO_DIR,
    max_batch: int = 8192,
    progress: bool = True,
) -> Any:
    """Make the controllable states of every agent of the env's zoo for `protocol` (a relay
    Protocol; default STATES_PROTOCOL) and ship them in `<env>/states/` with their entries in
    the manifest, replacing those of another protocol (an agent whose file for this protocol is
    there keeps it). It runs the relay matrix of the zoo's agents (each a stranger; in a
    temporary directory) and returns its MatrixResult."""
    import tempfile

    import jax

    from relayjax import checkpoint, relay, relay_matrix  # lazy, as in verify

    protocol = protocol or relay.Protocol(**STATES_PROTOCOL)
    m = manifest(env, zoo_dir)
    folder = Path(zoo_dir) / env
    # the device count each state file was made with (each device's batch compiles apart,
    # which chaotic envs amplify): a kept file (same name: same agent and protocol) keeps its own
    old = m.get("states", {})
    made_with = {f["file"]: f.get("devices", old.get("devices")) for f in old.get("files", [])}
    with tempfile.TemporaryDirectory() as tmp:
        result = relay_matrix.relay_matrix(
            [folder], tmp, protocol, max_batch=max_batch, progress=progress, write=False
        )
        shutil.rmtree(folder / STATES_DIR, ignore_errors=True)
        (folder / STATES_DIR).mkdir()
        digest = protocol.states_digest(env)
        files = []
        for a in m["agents"]:
            name = checkpoint.load_policy(folder / a["file"]).name
            src = Path(tmp) / STATES_DIR / relay_matrix.states_file_name(name, a["sha256"], digest)
            s = relay.load_states(src)
            s.meta["policy_file"] = a["file"]  # where it lies beside the states, not in tmp
            dst = relay.save_states(folder / STATES_DIR / src.name, s)
            files.append(
                {
                    "file": dst.relative_to(folder).as_posix(),
                    "agent": a["file"],
                    "sha256": relay.file_sha256(dst),
                    "n_states": len(s),
                    "n_passed": int(s.passed.sum()),
                    "reference_failure_rate": s.reference_failure_rate if len(s) else None,
                    "flagged": bool(s.flagged),
                }
            )
            files[-1]["devices"] = made_with.get(files[-1]["file"]) or jax.device_count()
    m["states"] = {"protocol": protocol.to_dict(), "files": files}
    (folder / MANIFEST).write_text(json.dumps(m, indent=1) + "\n")
    return result


def _run_policies(run: Path, seeds: Sequence[int] | None) -> list[tuple[Path, dict]]:
    """(file, meta) of a run's policies, only `seeds`' where given (each must be there)."""
    from relayjax import checkpoint  # lazy, as in verify

    policies = [
        (src, checkpoint.load_policy(src).meta)
        for src in checkpoint.find_policies([run / "policies"])
    ]
    if seeds is None:
        return policies
    have = sorted(meta["seed"] for _, meta in policies)
    if missing := sorted(set(seeds) - set(have)):
        raise ValueError(
            f"{run} has no policy of seed {', '.join(map(str, missing))}; "
            f"its seeds: {', '.join(map(str, have))}"
        )
    return [(src, meta) for src, meta in policies if meta["seed"] in seeds]


def _run_entries(
    env: str, run: Path, seeds: Sequence[int] | None, taken: set[str]
) -> list[tuple[Path, dict]]:
    """(file to copy, manifest entry) of each policy of a run, named `<method>_s<seed>`; `taken`
    holds the names already used (extended here)."""
    from relayjax import checkpoint, relay  # lazy, as in verify

    spec = json.loads((run / "run.json").read_text())
    if spec["env"] != env:
        raise ValueError(f"{run}: a run of env {spec['env']!r}, not {env!r}")
    summary = {Path(r["policy"]).name: r for r in json.loads((run / "summary.json").read_text())}
    out = []
    for src, meta in _run_policies(run, seeds):
        name = f"{meta.get('method') or meta['algo']}_s{meta['seed']}{checkpoint.POLICY_SUFFIX}"
        if name in taken:
            raise ValueError(f"two agents would both be {name} (from {run})")
        taken.add(name)
        final = summary.get(src.name, {})
        entry = {
            "file": name,
            "sha256": relay.file_sha256(src),
            "env": env,
            "algo": meta["algo"],
            "method": meta.get("method"),
            "seed": meta["seed"],
            "preset": spec["preset"],
            "env_steps": final.get("env_steps", spec["steps"]),
            "eval_return": final.get("eval_return"),
            "eval_failure_rate": final.get("eval_failure_rate"),
            "eval_length": final.get("eval_length"),
        }
        out.append((src, entry))
    return out


def add_runs(
    env: str,
    run_dirs: Sequence[str | os.PathLike],
    trained_on: str,
    command: str,
    notes: str = "",
    zoo_dir: str | os.PathLike = ZOO_DIR,
    keep: bool = False,
    seeds: Sequence[int] | None = None,
) -> Path:
    """Replace the env's zoo by the policies of training runs (relayjax.train run directories of
    that env), or with `keep` add them to it; with `seeds`, only those seeds' policies (each run
    must have them: a study's 5-seed runs give the zoo 2 agents per method, say). Each policy is
    copied as `<method>_s<seed>.policy`;
    its entry takes the run's steps, preset and final evaluation (summary.json). Added agents
    carry their own trained_on / command / date / notes; the kept agents keep their state files
    (`add_states` then makes only the new agents'). Returns the manifest's path."""
    folder = Path(zoo_dir) / env
    old = manifest(env, zoo_dir) if keep else None
    taken = {a["file"] for a in old["agents"]} if old else set()
    pairs = [pair for run in map(Path, run_dirs) for pair in _run_entries(env, run, seeds, taken)]
    if not pairs:
        raise ValueError(f"no policies under {[str(r) for r in run_dirs]}")
    entries = [entry for _, entry in pairs]
    today = datetime.date.today().isoformat()
    if old is not None:
        for e in entries:
            e.update(trained_on=trained_on, command=command, date=today, notes=notes)
        doc = old
        doc["agents"] += entries
    else:
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        doc = {
            "format": FORMAT,
            "env": env,
            "trained_on": trained_on,
            "command": command,
            "date": today,
            "notes": notes,
            "agents": entries,
        }
    for src, entry in pairs:
        shutil.copyfile(src, folder / entry["file"])
    path = folder / MANIFEST
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def describe(env: str, zoo_dir: str | os.PathLike = ZOO_DIR) -> str:
    """A markdown table of the env's agents with where they were trained."""
    m = manifest(env, zoo_dir)
    lines = [
        f"**zoo:{env}**: trained on {m['trained_on']}, {m['date']}: `{m['command']}`",
        "",
        "| file | method | seed | env steps | eval return | eval failure rate |",
        "|---|---|---|---|---|---|",
    ]
    for a in m["agents"]:
        ret, fail = a.get("eval_return"), a.get("eval_failure_rate")
        lines.append(
            f"| {a['file']} | {a['method']} | {a['seed']} | {a['env_steps']:,} "
            f"| {'-' if ret is None else f'{ret:.0f}'} "
            f"| {'-' if fail is None else f'{100 * fail:.0f}%'} |"
        )
    if m.get("notes"):
        lines += ["", m["notes"]]
    # agents added later (add_runs(keep=True)) carry their own provenance
    later: dict[tuple, list[str]] = {}
    for a in m["agents"]:
        if "trained_on" in a:
            key = (a["trained_on"], a["date"], a["command"], a.get("notes", ""))
            later.setdefault(key, []).append(Path(a["file"]).stem)
    for (on, date, cmd, notes), names in later.items():
        lines += [
            "",
            f"{', '.join(names)}: trained on {on}, {date}: `{cmd}`"
            + (f". {notes}" if notes else ""),
        ]
    states = m.get("states")
    if states:
        p = states["protocol"]
        lines += [
            "",
            f"State files for the protocol M={p['episodes']}, T={p['horizon']}, "
            f"L={p['length']} (`--protocol zoo:{env}`): "
            + ", ".join(
                f"{Path(e['agent']).stem} {e['n_states']}" + (" (flagged)" if e["flagged"] else "")
                for e in states["files"]
            )
            + " states.",
        ]
    return "\n".join(lines)
