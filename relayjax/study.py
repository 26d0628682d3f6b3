"""The paper's reproduction study in one resumable command per env (`python -m relayjax.study`).

    python -m relayjax.study --env hopper --out study/hopper --preset tiny --seeds 1  # CPU
    python -m relayjax.study --env hopper --out study/hopper                          # GPU

Stages, in order; each is skipped when its output exists, so a killed or budget-stopped run
continues where it stopped when the same command is run again:

  train      populations of every algorithm (`--algos`, `--seeds` each) and of STA (SAC with
             `--sta`), one `relayjax.train.train` call per method, into runs/<method>/. Equal
             env-step budgets per family: SAC / TD3 / STA (and the naive method) get
             `--steps-off-policy`, PPO / SA-PPO / ATLA-PPO `--steps-on-policy`. Defaults: the
             preset's own run lengths (`relayjax.agents` presets: off-policy = SAC's
             `total_steps`, on-policy = PPO's; Hopper: default 1M / 20M, cpu 50k / 1M, tiny
             800 / 2000). STA uses the paper's constants, or sources.SMALL_STA_ARGS with the
             tiny / cpu presets (a short run would otherwise never restart from its pool).
             `--preset-off-policy` / `--preset-on-policy` give a family another preset than
             `--preset` (e.g. `--preset-on-policy paper`: the paper's PPO shape, 16 envs, which
             learns Hopper in 1M steps where the GPU-sized shape stalls; its run lengths
             become the family's default budget). `--train-only off|on` trains one family and
             stops (exit 0, study.md partial): the paper's PPO runs faster on a CPU than on a
             GPU, so its runs can be trained there and carried to the GPU calls in a bundle.
             `--set-off-policy` / `--set-on-policy KEY=VALUE` change a family's configs (e.g.
             the on-policy iteration shape), the same for every run of the family that has
             the field, so the comparison within it stays fair (`sa_kappa` reaches SA-PPO
             only); they are checked before anything trains. Once a TD3, STA or naive run
             is trained its exported policies lose their critics (`CRITICS_UNREAD`: the
             study reads SAC's only, in Q detection), which keeps bundles small.
  matrix     `relayjax.relay_matrix.relay_matrix` into matrix/: every population is a stranger
             and a test agent, STA is test-only (paper sec. 3.3). Relay protocol: the paper's
             (M=200, T=1000, K=5, L=500), or with the tiny preset `TINY_PROTOCOL` (ablations'
             tiny protocol with T=100, L=20; `--paper-protocol` / `--tiny-protocol` force
             either). The tiny protocol also keeps every state and every stranger
             (`keep_all_states`, `keep_bad_strangers`): agents of a few hundred steps fall over
             on their own states, and the point there is a pipeline that runs, not the paper's
             numbers.
  naive      SAC trained with `--init-states` = the state files that `matrix` wrote for N_a SAC
             strangers (`--naive-agents`, default all of them), into runs/naive/; then a second
             relay_matrix call into the same matrix/ (every cached pair is reused) adds it as a
             test-only agent.
  ordinary   `relayjax.evaluate` of every finished run's policies into ordinary/: E episodes
             per agent from d0 (`--ordinary-episodes`, default 100; 4 of 200 steps with the tiny
             preset; 0 skips the stage), the same starts for all.
  tables     Table 1 (matrix/matrix_failure.md, written by relay_matrix); table4.{md,csv}: SAC
             vs naive vs STA, ordinary return and failure rate (mean +- std over seeds of what
             the ordinary stage measured, or without it the exported policies' own last
             evaluation, 4-16 episodes) and the relay failure rate per stranger algorithm; Q
             detection of the SAC test agents (paper Table 2,
             `relayjax.analysis.q_detection.detect_from_matrix`) into q_detection/; t-SNE of the
             best two strangers of each algorithm (Figure 1, `relayjax.analysis.tsne`) into
             tsne/, coloured by agent and by the cached relay outcome of the best SAC and STA
             agents. Q detection and t-SNE are optional: a missing dependency or too few states
             is reported in study.md, not raised. With the ordinary stage, agents.{md,csv,png}:
             each test agent's own failure rate from d0 beside its relay failure rate, and claim
             2 again among the steady agents only (`STEADY_MAX_FAILURE`), since an agent that
             falls from d0 falls from strangers' states too.
  report     study.md: every table, the device, date, commands, wall time per stage (summed
             over calls), the paper's two claims with this run's numbers beside them, and
             the paper's Table 1 and Table 4 cell by cell beside ours (`relayjax.paper`).
             study.json keeps the stage times and the calls.

Budget (`--budget-s S`): before each stage (each training run, each relay_matrix call) the
study stops if the time used plus a conservative estimate of the stage's minimum (compile and a
first checkpoint) would pass S; inside a training run it stops just after an orbax checkpoint
(train.py's `callback`, checkpoints every few minutes), inside relay_matrix after a pair (its
cache). It then exits with code 3 ("budget reached; rerun the same command to continue").
With --bundle an off-policy run loses its replay buffer when it is split between calls, so it
starts only where the longest finished off-policy run of the study would still fit.

Jobs (`--jobs N`): the training runs that wait for nothing (every population and STA; the
naive method waits for the relay matrix's state files) train N at a time, each in its own
process, sharing the device. A vmapped SAC of 5 seeds is a chain of small kernels that leaves
a GPU mostly idle, so runs side by side can finish sooner than one after another; whether they
do on a given card is measured by `benchmarks/` (see RESULTS.md), not assumed. Each process
trains exactly as the study would alone (the same seeds and config, hence the same agents) and
stops at the same budget; the device memory is then allocated as needed
(XLA_PYTHON_CLIENT_PREALLOCATE=false unless set), not 75% up front per process. Progress is a
line per run every minute instead of bars. With --bundle, every run that a budget stops carries
its checkpoint into the bundle (about 21 MiB for Walker2d's 5-seed SAC without its buffers), so
N such runs make the bundle about N times larger.

Bundle (`--bundle FILE.tar.gz`): at the end, also after a budget stop, everything a later call
needs and that is small goes into FILE: run.json, summary.json, metrics, learning curves and
exported policies of every run; the latest orbax checkpoint of an unfinished run only (finished
runs need none); matrix/ (state files, cached pairs, tables); the tables, figures, study.md and
study.json. With `--bundle` the training checkpoints leave out the replay buffers and STA's
pool and history (they could not travel anyway: 0.5 GiB and 0.2 GiB for 5 Hopper seeds), so an
off-policy run resumed on a fresh machine refills its buffer before updating again, and STA
its pool before restarting from it. Past 14 MiB compressed the bundle goes on in further parts
beside FILE, e.g. hopper.1.tar.gz, hopper.2.tar.gz (a GPU sandbox returns files of at most 16
MiB), each part
marked as one bundle's; over 7 parts or 48 MiB it warns. `--from-bundle FILE.tar.gz` unpacks
FILE and its parts into --out first (files already there are kept; a missing FILE only gets a
note, so the first call and every later one can be the same command; a missing or foreign part
is an error). FILE's parts may follow it on the command line, so `--from-bundle
bundle/hopper*.tar.gz` works too.

Running the study on a GPU that allows only 10-minute commands on a machine wiped between
calls: run, in a loop, the same command

    python -m relayjax.study --env hopper --out study/hopper --budget-s 540 \\
        --from-bundle bundle/hopper.tar.gz --bundle $OUT/hopper.tar.gz

and, between calls, put every returned $OUT/hopper*.tar.gz into bundle/ in the working tree
that the next call gets (untracked and not git-ignored, or committed), deleting parts that the
call did not return. Exit code 3: call again; 0: done (study/hopper/study.md is also inside the
bundle). Keep --budget-s a minute under the limit: packing the bundle and JAX's exit take some
seconds. `benchmarks/slim_wheels.py` makes the wheels that travel with each call smaller.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import glob
import gzip
import hashlib
import io
import json
import math
import multiprocessing
import os
import re
import shlex
import sys
import tarfile
import time
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from relayjax import compile_cache
from relayjax.analysis import ablations
from relayjax.relay import Protocol
from relayjax.sources import SMALL_STA_ARGS
from relayjax.tables import csv_bool, csv_float
from relayjax.train import BUFFERS_DIR, RUN_FILE, StopTraining, is_finished, jsonable

PRESETS = ("default", "cpu", "tiny")
# a family's own preset may also be the paper's (its SAC, one env and one update a step for 3M
# steps, is too slow for the study as a whole; its PPO, 16 envs, is what learns Hopper)
FAMILY_PRESETS = (*PRESETS, "paper")
OFF_POLICY = ("sac", "td3")
ON_POLICY = ("ppo", "sappo", "atla")
ALGOS = OFF_POLICY + ON_POLICY
OFF_POLICY_METHODS = (*OFF_POLICY, "sta", "naive")
FAMILY_NAMES = {"off": "off-policy (SAC, TD3, STA, naive)", "on": "on-policy (PPO, SA-PPO, ATLA)"}
# first seed of each method: seeds differ across methods, so no STA agent is a SAC agent's twin
SEED_BASE = {"sac": 0, "td3": 100, "ppo": 200, "sappo": 300, "atla": 400, "sta": 500, "naive": 600}
LABELS = {"sac": "SAC", "naive": "Naive", "sta": "STA"}
LABELS |= {"td3": "TD3", "ppo": "PPO", "sappo": "SA-PPO", "atla": "ATLA-PPO"}
EXIT_BUDGET = 3
BUDGET_MESSAGE = "budget reached; rerun the same command to continue"
BUNDLE_LIMIT = 16 << 20  # what the GPU sandbox returns per file
BUNDLE_PART_BYTES = BUNDLE_LIMIT - (2 << 20)  # stops short of it: a member may be big
BUNDLE_MAX_PARTS = 7  # the sandbox returns 8 files: the parts and a log
# what can travel there (64 MiB in all) beside the code (~5 MiB) and the wheels (~11 MiB),
# with room for the code to grow
BUNDLE_TOTAL_BYTES = 44 << 20
BUNDLE_INDEX = ".relayjax-bundle.json"  # the last member of every part
# what a member's tar header and padding, the index and the parts' ends may add beyond the
# sizes measured before a member goes in (a 44 MiB bundle came out 10 kB over without it)
BUNDLE_CLOSE_SLACK = 64 << 10
STUDY_FILE = "study.json"
# Conservative minimum seconds a stage needs to be worth starting (compile plus some progress);
# training and relay evaluation stop inside when time is up, so this is not their full length.
# State generation cannot stop inside: relay_matrix gets STATES_S more per stranger without one.
# Methods whose critics the study never reads (Q detection takes SAC's, as the paper's Table 2):
# their exported policies lose the critic once trained, before a relay cache names their files,
# which keeps bundles small (a twin-Q critic is 2/3 of a (256, 256) policy file).
CRITICS_UNREAD = ("td3", "sta", "naive")
STAGE_ESTIMATE_S = {"train": 120.0, "matrix": 120.0, "analysis": 60.0}
STATES_S = 5.0
ORDINARY_DIR = "ordinary"  # relayjax.evaluate's output: Table 4's ordinary rows
# claim 2's steady-agent check: test agents falling in at most this share of ordinary episodes
STEADY_MAX_FAILURE = 0.10
# What the claims' words ask of the numbers. Claim 1, "far more often": relay failure at least
# this many times the reference over the stranger groups (and above it in every row). Claim 2,
# "by a large factor" (the paper: about 3x): STA's cut at least this, the return kept, and no
# worse among the steady test agents where both methods have some.
CLAIM1_MIN_RATIO = 2.0
CLAIM2_MIN_CUT = 2.0
VERDICTS = ("holds", "holds in part", "does not hold")
RESERVE_S = 15.0  # kept back at the end for tables, study.md and the bundle
CALL_SHARE = 0.8  # of a call's --budget-s: the most one stage is expected to use of a call


class BudgetReached(StopTraining):
    """Raised inside a stage (a training callback, a relay pair hook) when time is up. From a
    training callback it is train's StopTraining: the run checkpoints the chunk just played
    before it stops, so the next call resumes from there."""


@dataclasses.dataclass(frozen=True)
class Method:
    name: str  # the policies' `method`: sac, td3, ppo, sappo, atla, sta, naive
    algo: str
    family: str  # off / on (which step budget)
    test_only: bool = False


def study_algos(algos: Sequence[str]) -> list[str]:
    """`algos` without repeats, with SAC first where it is missing: STA and the naive method
    are measured against SAC."""
    out = list(dict.fromkeys(algos))
    return out if "sac" in out else ["sac", *out]


def methods_of(algos: Sequence[str]) -> list[Method]:
    """The populations (strangers and test agents) and STA (test-only); naive comes later."""
    out = [Method(a, a, family_of(a)) for a in algos]
    return out + [Method("sta", "sac", "off", True)]


def family_presets(
    preset: str | Mapping[str, str], off: str | None = None, on: str | None = None
) -> dict[str, str]:
    """The training preset of each family ('off', 'on'): `off` / `on` where given, else
    `preset` (a mapping is taken as it is, then `off` / `on` replace its entries)."""
    out = dict(preset) if isinstance(preset, Mapping) else dict.fromkeys(FAMILY_NAMES, preset)
    out.update({f: p for f, p in (("off", off), ("on", on)) if p is not None})
    for family in FAMILY_NAMES:
        if out.get(family) not in FAMILY_PRESETS:
            raise ValueError(
                f"unknown {family}-policy preset {out.get(family)!r}; "
                f"choose one of {', '.join(FAMILY_PRESETS)}"
            )
    return {f: out[f] for f in FAMILY_NAMES}


def default_config(env: str, preset: str, algo: str) -> Any:
    """`algo`'s default config (sta and naive: SAC's)."""
    from relayjax.agents import get_agent

    return get_agent("sac" if algo in ("sta", "naive") else algo).default_config(env, preset)


def config_fields(env: str, preset: str, algo: str) -> set[str]:
    """The config field names of `algo` (sta and naive: SAC's)."""
    return {f.name for f in dataclasses.fields(default_config(env, preset, algo))}


def algo_overrides(
    env: str, preset: str, algo: str, overrides: Mapping[str, Any]
) -> dict[str, Any]:
    """The part of a family's overrides that `algo`'s config has: SA-PPO's `sa_kappa` goes to
    SA-PPO only, a field every algorithm of the family has goes to all of them."""
    names = config_fields(env, preset, algo)
    return {k: v for k, v in overrides.items() if k in names}


def _family_members(family: str, algos: Sequence[str], given: bool) -> list[str]:
    members = [a for a in algos if family_of(a) == family]
    if given and not members:
        raise ValueError(f"--set-{family}-policy given, but no {family}-policy algorithm")
    return members


def _unknown_fields(
    env: str, preset: str, family: str, members: Sequence[str], keys: Iterable[str]
) -> ValueError | None:
    known = set().union(*(config_fields(env, preset, a) for a in members))
    unknown = sorted(set(keys) - known)
    if not unknown:
        return None
    return ValueError(
        f"--set-{family}-policy: unknown config field(s) {unknown} for {', '.join(members)}; "
        f"allowed: {', '.join(sorted(known))}"
    )


def family_overrides(
    env: str,
    preset: str | Mapping[str, str],
    algos: Sequence[str],
    overrides: Mapping[str, Mapping[str, Any]] | None,
) -> dict[str, dict[str, Any]]:
    """Config overrides per family ('off': SAC, TD3, STA, naive; 'on': PPO, SA-PPO, ATLA),
    checked now, so that a typo fails before hours of training rather than at the first run
    that has the field. Each field must belong to at least one algorithm of the family in
    `algos`; each algorithm takes the fields its config has (`algo_overrides`) and is checked
    with them. `preset`: one for both families, or one per family (`family_presets`)."""
    from relayjax import train

    presets = family_presets(preset)
    overrides = dict(overrides or {})
    bad = sorted(set(overrides) - set(FAMILY_NAMES))
    if bad:
        raise ValueError(f"unknown override family {bad}; choose from {', '.join(FAMILY_NAMES)}")
    out: dict[str, dict[str, Any]] = {}
    for family in FAMILY_NAMES:
        o = dict(overrides.get(family) or {})
        members = _family_members(family, algos, bool(o))
        p = presets[family]
        if err := _unknown_fields(env, p, family, members, o):
            raise err
        for algo in members:
            try:
                train.make_spec(env, algo, 1, None, p, algo_overrides(env, p, algo, o))
            except ValueError as e:
                raise ValueError(f"--set-{family}-policy for {algo}: {e}") from None
        out[family] = o
    return out


def parse_family_overrides(
    env: str,
    preset: str | Mapping[str, str],
    algos: Sequence[str],
    items: Mapping[str, Sequence[str]],
) -> dict[str, dict[str, Any]]:
    """`--set-off-policy` / `--set-on-policy` KEY=VALUE strings to typed overrides, each value
    typed by the config (in the family's preset) of the family's first algorithm in `algos`
    that has the field."""
    from relayjax import train

    presets = family_presets(preset)
    out: dict[str, dict[str, Any]] = {}
    for family, texts in items.items():
        if not texts:
            continue
        fpre = presets[family]
        members = _family_members(family, algos, True)
        parsed: dict[str, Any] = {}
        for text in texts:
            key = text.partition("=")[0].strip()
            if err := _unknown_fields(env, fpre, family, members, [key] if key else []):
                raise err
            owner = next((a for a in members if key in config_fields(env, fpre, a)), members[0])
            try:
                cfg = default_config(env, fpre, owner)
                parsed.update(train.parse_overrides(cfg, [text]))
            except ValueError as e:
                raise ValueError(f"--set-{family}-policy for {owner}: {e}") from None
        out[family] = parsed
    return out


def family_of(method: str) -> str:
    """'off' or 'on': which step budget and overrides an algorithm or method (sta, naive) takes."""
    return "off" if method in OFF_POLICY_METHODS else "on"


def default_steps(env: str, preset: str) -> tuple[int, int]:
    """(off-policy, on-policy) env steps per agent: the preset's SAC and PPO run lengths."""
    from relayjax.agents import get_agent

    off = int(get_agent("sac").default_config(env, preset).total_steps)
    on = int(get_agent("ppo").default_config(env, preset).total_steps)
    return off, on


# ablations.TINY_PROTOCOL, shortened for agents of a few hundred training steps: they fall
# over within 60 to 90 steps on Hopper, so with L = 100 no stranger would have a single
# controllable state. Every state and every stranger is kept (see the module docstring).
TINY_PROTOCOL = dataclasses.replace(
    ablations.TINY_PROTOCOL,
    horizon=100,
    length=20,
    lengths=(5, 10, 20),
    thresholds=(10.0, 20.0, 30.0),
    keep_all_states=True,
)


def study_protocol(preset: str, force: str | None = None) -> tuple[Protocol, bool]:
    """The relay protocol and keep_bad_strangers: TINY_PROTOCOL for the tiny preset (every
    stranger kept), the paper's otherwise; `force` = 'tiny' / 'paper' picks one."""
    kind = force or ("tiny" if preset == "tiny" else "paper")
    if kind == "paper":
        return Protocol(), False
    return TINY_PROTOCOL, True


# --------------------------------------------------------------------------------------------
# Budget


class Clock:
    """Wall time of this call against --budget-s (None: no budget)."""

    def __init__(
        self,
        budget_s: float | None,
        checkpoint_s: float,
        now: Callable[[], float] = time.monotonic,
    ):
        self.now = now  # seconds; a test's own clock
        self.t0 = now()
        self.budget_s = budget_s
        self.checkpoint_s = checkpoint_s

    def elapsed(self) -> float:
        return self.now() - self.t0

    def left(self) -> float:
        if self.budget_s is None:
            return math.inf
        return self.budget_s - RESERVE_S - self.elapsed()

    def check(self, stage: str, estimate_s: float) -> None:
        """Raise BudgetReached unless a stage of about `estimate_s` seconds should start now."""
        if self.budget_s is None:
            return
        need = self.start_needs(estimate_s)
        if self.elapsed() + need > self.budget_s:
            raise BudgetReached(
                f"{stage} needs about {need:.0f} s to start; {self.elapsed():.0f} of "
                f"{self.budget_s:.0f} s used"
            )

    def start_needs(self, estimate_s: float) -> float:
        """Seconds a stage of `estimate_s` should have left in this call to start now. One
        that fits a call (at most `CALL_SHARE` of the budget) needs all of it. One longer than
        that is split over calls whatever happens (k calls from a fresh one, k = ceil(estimate
        / cap)); started in this call's last t seconds it takes no more pieces than from a
        fresh call where the rest fits k - 1 calls, t >= estimate - (k - 1) cap: so it starts
        in the tail of a call instead of leaving that idle (a split off-policy run loses its
        replay buffer at each piece, so the number of pieces is what is kept). Never less than
        a short stage's estimate: a tail shorter than a start-up is not worth a piece."""
        assert self.budget_s is not None
        cap = CALL_SHARE * self.budget_s
        if estimate_s <= cap or cap <= 0:
            return estimate_s
        calls = math.ceil(estimate_s / cap)
        return min(cap, max(STAGE_ESTIMATE_S["train"], estimate_s - (calls - 1) * cap))

    def train_callback(self, run_dir: Path) -> Callable[[dict[str, Any]], None] | None:
        """train.py's per-chunk callback: stop once the next chunk might not end in time. The
        stop is train's StopTraining, so the chunk just played is checkpointed and nothing is
        lost (the periodic checkpoints only guard against a kill)."""
        if self.budget_s is None:
            return None

        # the longest chunk seen between two callbacks (an evaluation makes a chunk several
        # times longer); a quarter of a checkpoint interval until one is measured
        seen: dict[str, float] = {}

        def cb(info: dict[str, Any]) -> None:
            now = self.now()
            if "prev" in seen:
                seen["longest"] = max(seen.get("longest", 0.0), now - seen["prev"])
            seen["prev"] = now
            chunk_s = seen.get("longest", 0.25 * self.checkpoint_s)
            # going on pays if the next chunk and the checkpoint after it (seconds) still end
            # before the budget does; the margin is two of the longest chunks seen, as the next
            # may hold an evaluation longer than any chunk seen so far
            if self.left() < 2.0 * chunk_s + 10.0:
                raise BudgetReached(f"training {run_dir.name} stopped at chunk {info['chunk']}")

        return cb

    def pair_callback(self) -> Callable[[str, str], None] | None:
        if self.budget_s is None:
            return None

        def cb(stranger: str, test: str) -> None:
            if self.left() <= 0:
                raise BudgetReached(f"relay matrix stopped after pair ({stranger}, {test})")

        return cb


def _train_run(
    run_dir: Path,
    kwargs: dict[str, Any],
    progress: bool,
    callback: Callable[[dict[str, Any]], None] | None,
) -> Path:
    """Train (or resume) the run in `run_dir` with train.train's `kwargs`."""
    from relayjax import train

    return ablations.train_once(
        train.train,
        run_dir,
        **kwargs,
        progress=progress,
        tensorboard=False,
        callback=callback,
    )


def _train_job(job: dict[str, Any]) -> str:
    """One training run of `Study._train_side_by_side`, in a process of its own: 'done', or
    'budget: ...' once it stopped at a checkpoint for the budget. A line of progress every
    job['report_s'] seconds."""
    if job["compile_cache"]:
        compile_cache.enable(job["compile_cache"])
    run_dir, name = Path(job["run_dir"]), job["name"]
    clock = Clock(job["budget_s"], job["checkpoint_s"])
    stop = clock.train_callback(run_dir)
    total, last = int(job["kwargs"]["steps"]), {"t": time.monotonic(), "eval": None}

    def callback(info: dict[str, Any]) -> None:
        evals = [r["eval_return"] for r in info["rows"] if r.get("eval_return") is not None]
        if evals:
            last["eval"] = float(np.mean(evals))
        if time.monotonic() - last["t"] >= job["report_s"]:
            last["t"] = time.monotonic()
            ev = "" if last["eval"] is None else f", last eval {last['eval']:.1f}"
            done = int(np.min(info["env_steps"]))
            msg = f"[study] {name}: {done:,} / {total:,} env steps{ev}"
            print(msg, file=sys.stderr, flush=True)
        if stop is not None:
            stop(info)

    try:
        _train_run(run_dir, job["kwargs"], False, callback)
    except BudgetReached as e:
        return f"budget: {e}"
    return "done"


def _process_pool(workers: int) -> concurrent.futures.Executor:
    # spawn, not fork: a forked child of a process that has started JAX's runtime can hang
    return concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("spawn")
    )


# --------------------------------------------------------------------------------------------
# Bundles


def _latest_checkpoint(ckpt_dir: Path) -> Path | None:
    steps = [p for p in ckpt_dir.iterdir() if p.is_dir() and p.name.isdigit()]
    return max(steps, key=lambda p: int(p.name)) if steps else None


def bundle_members(out: Path, exclude: Sequence[Path] = ()) -> list[Path]:
    """Files of `out` that a later call needs: everything but TensorBoard logs, temporary files,
    the replay buffers kept beside checkpoints (train's BUFFERS_DIR: for this machine only),
    the checkpoints of finished runs and all but the latest checkpoint of unfinished ones."""
    skip = {p.resolve() for p in exclude}
    files: list[Path] = []
    for root, dirs, names in os.walk(out):
        r = Path(root)
        if r.name == "checkpoints" and (r.parent / "run.json").is_file():
            latest = None if is_finished(r.parent) else _latest_checkpoint(r)
            dirs[:] = [latest.name] if latest is not None else []
            continue
        dirs[:] = sorted(d for d in dirs if d not in ("tb", BUFFERS_DIR))
        for n in sorted(names):
            p = r / n
            if n.endswith(".tmp") or p.resolve() in skip or not p.is_file():
                continue
            files.append(p)
    return files


def bundle_part(path: Path, k: int) -> Path:
    """Part k of the bundle `path`: the path itself for k = 0, `NAME.K.tar.gz` after it."""
    if k == 0:
        return path
    name = path.name
    if name.endswith(".tar.gz"):
        return path.with_name(f"{name[: -len('.tar.gz')]}.{k}.tar.gz")
    return path.with_name(f"{name}.{k}")


def bundle_paths(args: Sequence[str]) -> list[Path]:
    """--from-bundle's arguments as paths, a glob among them expanded here: a quoted glob
    (`'bundle/walker2d*.tar.gz'`) reaches us unexpanded, and read as one missing file it would
    start the study afresh beside its bundle. A glob that matches nothing stays as it is, as in
    a shell (the first call of a loop, before any bundle exists)."""
    paths: list[Path] = []
    for a in args:
        hits = sorted(glob.glob(a)) if any(c in a for c in "*?[") else []
        paths += [Path(h) for h in hits] or [Path(a)]
    return paths


def bundle_head(paths: Sequence[Path]) -> Path:
    """Part 0 of the bundle whose parts `paths` name (a shell glob's expansion, such as
    `bundle/hopper*.tar.gz`, in any order); a lone path is returned as it is."""
    if len(paths) == 1:
        return paths[0]
    names = sorted({p.name for p in paths})
    heads = [p for p in paths if not re.fullmatch(r".+\.\d+\.tar\.gz", p.name)]
    if len({h.resolve() for h in heads}) != 1:
        raise ValueError(
            f"--from-bundle got {names}: give one bundle's part 0 (NAME.tar.gz), alone or with "
            "its parts NAME.1.tar.gz, ..."
        )
    head = heads[0]
    stem = head.name.removesuffix(".tar.gz")
    for p in paths:
        part = re.fullmatch(re.escape(stem) + r"\.\d+\.tar\.gz", p.name)
        beside = p.resolve().parent == head.resolve().parent
        if p.resolve() != head.resolve() and not (part and beside):
            raise ValueError(f"--from-bundle got {p}, which is not a part of the bundle {head}")
    return head


def _bundle_id(members: Sequence[Path]) -> str:
    h = hashlib.sha256()
    for f in members:
        st = f.stat()
        h.update(f"{f}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


class _PartWriter:
    """One part of a bundle: a tar inside a gzip stream whose compressed size is known as
    members go in (gzip and zlib hold back up to ~128 KiB; `BUNDLE_PART_BYTES` leaves 2 MiB),
    so the next member can go elsewhere."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.raw = open(tmp, "wb")  # noqa: SIM115 (closed in close())
        self.gz = gzip.GzipFile(fileobj=self.raw, mode="wb", compresslevel=6, mtime=0)
        self.tar = tarfile.open(fileobj=self.gz, mode="w")  # noqa: SIM115
        self.n = 0

    def size(self, exact: bool = False) -> int:
        """Compressed bytes written; `exact` flushes what gzip and zlib hold back first (up to
        ~128 KiB: without it the size runs behind) at a small cost in compression."""
        if exact:
            self.gz.flush()
        return self.raw.tell()

    def add(self, f: Path, arcname: str) -> None:
        self.tar.add(f, arcname=arcname, recursive=False)
        self.n += 1

    def close(self, index: dict[str, Any]) -> None:
        data = json.dumps(index, sort_keys=True).encode()
        info = tarfile.TarInfo(BUNDLE_INDEX)
        info.size, info.mtime = len(data), int(time.time())
        self.tar.addfile(info, io.BytesIO(data))
        self.tar.close()
        self.gz.close()
        self.raw.close()


def _cache_last(members: list[Path], cache: Path | None) -> tuple[list[Path], list[Path]]:
    """`members` split into (the study's files, the compile cache's entries newest first)."""
    if cache is None:
        return members, []
    root = cache.resolve()
    entries: list[Path] = []
    rest: list[Path] = []
    for f in members:
        (entries if root in f.resolve().parents else rest).append(f)
    return rest, sorted(entries, key=lambda f: f.stat().st_mtime_ns, reverse=True)


def write_bundle(
    out: Path,
    path: Path,
    log: Callable[[str], None],
    part_bytes: int = BUNDLE_PART_BYTES,
    total_bytes: int = BUNDLE_TOTAL_BYTES,
    cache: Path | None = None,
) -> list[Path]:
    """Pack `bundle_members(out)` into the tar.gz `path`, going on in `bundle_part(path, k)`
    for k = 1, 2, ... whenever a part would pass `part_bytes` compressed (a GPU sandbox returns
    files of at most 16 MiB each). Each part ends with a `BUNDLE_INDEX` member, {id, part,
    last}, the same id in every part, so `unpack_bundle` takes exactly this bundle's parts.
    Parts are written to temporary names and renamed at the end, and the parts of an older,
    longer bundle at the same place are deleted. Returns the parts' paths.

    The entries of a JAX compile cache `cache` (`--compile-cache`) inside `out` go last,
    newest first, and only while the bundle stays within `total_bytes`: a program missing from
    the cache only compiles again, while every other file is the study itself. The newest are
    the ones a next call most likely reads (the stage this call stopped in); the cache does
    not compress, so on a different card it is only weight."""
    path.parent.mkdir(parents=True, exist_ok=True)
    old = _existing_parts(path)
    skip = [p.with_name(p.name + s) for p in [path, *old] for s in ("", ".tmp")]
    study_files, cached = _cache_last(bundle_members(out, exclude=skip), cache)
    bundle_id = _bundle_id(study_files + cached)
    parts = [_PartWriter(bundle_part(path, 0).with_name(path.name + ".tmp"))]
    closed = 0  # compressed bytes of the parts closed so far
    left_out: list[Path] = []
    optional = set(cached)
    for f in study_files + cached:
        size = f.stat().st_size
        new_part = parts[-1].n > 0 and parts[-1].size() + size > part_bytes
        if f in optional and (
            closed + parts[-1].size(exact=True) + size + BUNDLE_CLOSE_SLACK > total_bytes
            or (new_part and len(parts) >= BUNDLE_MAX_PARTS)
        ):
            left_out.append(f)
            continue
        if new_part:
            parts[-1].close({"id": bundle_id, "part": len(parts) - 1, "last": False})
            closed += parts[-1].tmp.stat().st_size  # what it came to, the held-back bytes too
            nxt = bundle_part(path, len(parts))
            parts.append(_PartWriter(nxt.with_name(nxt.name + ".tmp")))
        parts[-1].add(f, str(f.relative_to(out)))
    parts[-1].close({"id": bundle_id, "part": len(parts) - 1, "last": True})
    written = [bundle_part(path, k) for k in range(len(parts))]
    for w, dst in zip(parts, written, strict=True):
        os.replace(w.tmp, dst)
    for p in old[len(written) - 1 :]:
        p.unlink(missing_ok=True)
    sizes = [p.stat().st_size for p in written]
    names = ", ".join(p.name for p in written[1:])
    more = f" in {len(written)} parts (also {names})" if len(written) > 1 else ""
    log(f"bundle {path}: {sum(sizes) / 2**20:.1f} MiB{more}")
    if left_out:
        mib = sum(f.stat().st_size for f in left_out) / 2**20
        log(
            f"bundle: left out the {len(left_out)} oldest of the compile cache's "
            f"{len(cached)} entries ({mib:.1f} MiB) to stay within {total_bytes / 2**20:.0f} MiB; "
            "their programs compile again where they are needed"
        )
    if len(written) > BUNDLE_MAX_PARTS or sum(sizes) > total_bytes:
        log(
            f"warning: the bundle is {sum(sizes) / 2**20:.1f} MiB in {len(written)} parts; a GPU "
            f"sandbox returns at most 8 files and 64 MiB, and the working tree that travels to it "
            f"(the bundle included) is limited too; fewer --seeds, or a budget that lets runs "
            f"finish within one call (their checkpoints are then left out), make it smaller"
        )
    return written


def _existing_parts(path: Path) -> list[Path]:
    """Parts 1, 2, ... found beside `path` (whichever bundle they belong to)."""
    found, k = [], 1
    while bundle_part(path, k).is_file():
        found.append(bundle_part(path, k))
        k += 1
    return found


def _read_part(path: Path, out: Path, root: Path) -> tuple[dict[str, Any] | None, int]:
    """Unpack one part into `out` (keeping files already there); returns its index (None for
    a bundle written before bundles had parts) and the files written."""
    index, n = None, 0
    with tarfile.open(path, "r:gz") as tar:
        for m in tar.getmembers():
            if m.name == BUNDLE_INDEX:
                src = tar.extractfile(m)
                assert src is not None
                index = json.loads(src.read())
                continue
            target = (out / m.name).resolve()
            if root not in target.parents or not m.isfile():
                raise ValueError(f"{path}: member {m.name!r} is not a file inside the bundle root")
            if target.exists():
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            src = tar.extractfile(m)
            assert src is not None
            tmp = target.with_name(target.name + ".tmp")
            tmp.write_bytes(src.read())
            os.utime(tmp, (m.mtime, m.mtime))
            os.replace(tmp, target)
            n += 1
    return index, n


def unpack_bundle(path: Path, out: Path, log: Callable[[str], None]) -> int:
    """Unpack the bundle `path` and its further parts into `out`, keeping files already
    there; returns the files written. A missing or foreign part is an error naming it (copy
    every part a call returned)."""
    if not path.is_file():
        log(f"note: no bundle at {path} yet; starting from what {out} holds")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    root = out.resolve()
    index, n = _read_part(path, out, root)
    first_id = index["id"] if index is not None else None
    k = 0
    while index is not None and not index.get("last", True):
        k += 1
        part = bundle_part(path, k)
        if not part.is_file():
            raise FileNotFoundError(
                f"{path} is part 0 of a bundle of more parts, but {part} is missing; "
                "copy every part the call returned"
            )
        index, m = _read_part(part, out, root)
        if index is None or index.get("id") != first_id or index.get("part") != k:
            raise ValueError(
                f"{part} is not part {k} of the bundle {path} (another call's?); "
                "copy every part of one call"
            )
        n += m
    parts = f" ({k + 1} parts)" if k else ""
    log(f"unpacked {n} file(s) from {path}{parts} into {out}")
    return n


# --------------------------------------------------------------------------------------------
# Tables and claims


def _stats(xs: Sequence[float]) -> tuple[float, float, int]:
    v = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    if not v:
        return math.nan, math.nan, 0
    return float(np.mean(v)), float(np.std(v)), len(v)


def _pm(m: float, s: float, scale: float = 1.0, digits: int = 1) -> str:
    if not math.isfinite(m):
        return "-"
    return f"{scale * m:.{digits}f} ± {scale * s:.{digits}f}"


def ordinary_stats(run_dir: Path) -> dict[str, tuple[float, float, int]]:
    """Ordinary (d0) evaluation of a run's exported policies: mean, std, n over seeds."""
    from relayjax import checkpoint

    metas = [checkpoint.load_policy(p).meta for p in checkpoint.find_policies([run_dir])]
    return {
        "return": _stats([m.get("eval_return", math.nan) for m in metas]),
        "failure": _stats([m.get("eval_failure_rate", math.nan) for m in metas]),
    }


def ordinary_from_evaluation(
    summary: dict[str, Any], runs: dict[str, Path]
) -> dict[str, dict[str, tuple[float, float, int]]]:
    """Per run (method) in `runs`: mean, std, n over its agents of the return and failure rate
    that `relayjax.evaluate` measured (`summary`: its summary.json), agents matched to runs by
    the sha256 of their policy files."""
    from relayjax import checkpoint, relay

    by_sha = {a["sha256"]: a for a in summary["agents"]}
    out = {}
    for m, d in runs.items():
        rows = [by_sha.get(relay.file_sha256(p)) for p in checkpoint.find_policies([d])]
        rows = [r for r in rows if r is not None]
        out[m] = {
            "return": _stats([r["return_mean"] for r in rows]),
            "failure": _stats([r["failure_rate"] for r in rows]),
        }
    return out


@dataclasses.dataclass
class Table4:
    """SAC vs naive vs STA: ordinary return / failure rate, relay failure per stranger group."""

    cols: list[str]  # methods present, of sac / naive / sta
    ordinary: dict[str, dict[str, tuple[float, float, int]]]
    relay: ablations.AblationTable
    ordinary_note: str = "the training runs' last evaluation"

    def relay_cell(self, row: str, col: str) -> tuple[float, float, int]:
        if row not in self.relay.rows or LABELS[col] not in self.relay.cols:
            return math.nan, math.nan, 0
        i, j = self.relay.rows.index(row), self.relay.cols.index(LABELS[col])
        return float(self.relay.mean[i, j]), float(self.relay.std[i, j]), int(self.relay.n[i, j])

    def markdown(self, env: str) -> str:
        head = ["", *(LABELS[c] for c in self.cols)]
        lines = [
            f"**{env}: ordinary evaluation (d0) and relay failure rate (%) of SAC, the naive "
            "method and STA** (mean ± std over seeds / over (stranger, test agent) pairs; "
            f"ordinary rows: {self.ordinary_note})",
            "",
            "| " + " | ".join(head) + " |",
            "|" + "---|" * len(head),
        ]
        ret = [_pm(*self.ordinary[c]["return"][:2]) for c in self.cols]
        fail = [_pm(*self.ordinary[c]["failure"][:2], scale=100) for c in self.cols]
        lines.append("| ordinary return | " + " | ".join(ret) + " |")
        lines.append("| ordinary failure (%) | " + " | ".join(fail) + " |")
        for r in self.relay.rows:
            cells = [_pm(*self.relay_cell(r, c)[:2], scale=100) for c in self.cols]
            lines.append(f"| relay, stranger {r} (%) | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"

    def csv_rows(self) -> list[dict[str, Any]]:
        rows = []
        for key, name, scale in (
            ("return", "ordinary_return", 1),
            ("failure", "ordinary_fail", 100),
        ):
            row: dict[str, Any] = {"row": name}
            for c in self.cols:
                m, s, n = self.ordinary[c][key]
                row.update({c: scale * m, f"{c}_std": scale * s, f"{c}_n": n})
            rows.append(row)
        for r in self.relay.rows:
            row = {"row": f"relay_{r}"}
            for c in self.cols:
                m, s, n = self.relay_cell(r, c)
                row.update({c: 100 * m, f"{c}_std": 100 * s, f"{c}_n": n})
            rows.append(row)
        return rows


def table4(
    pairs: list[dict[str, Any]],
    runs: dict[str, Path],
    row_order: Sequence[str],
    evaluation: dict[str, Any] | None = None,
) -> Table4:
    """Table 4 from the matrix's pairs; the ordinary rows from `evaluation` (a relayjax.evaluate
    summary.json) where given, else from the exported policies' own last evaluation."""
    cols = [c for c in ("sac", "naive", "sta") if c in runs]
    is_group = lambda g: lambda p: p["test_group"] == g  # noqa: E731
    relay = ablations.table_from_pairs(
        "table4",
        "relay failure rate (%)",
        pairs,
        [(LABELS[c], is_group(c), "failure_rate") for c in cols],
        row_order=row_order,
    )
    if evaluation is None:
        return Table4(cols, {c: ordinary_stats(runs[c]) for c in cols}, relay)
    note = f"{evaluation['episodes']} episodes of up to {evaluation['steps']} steps per agent"
    ordinary = ordinary_from_evaluation(evaluation, {c: runs[c] for c in cols})
    return Table4(cols, ordinary, relay, note)


def _ratio(a: float, b: float) -> float:
    """a / b; inf for a > 0 = b, nan for 0 / 0 or missing numbers."""
    if not (math.isfinite(a) and math.isfinite(b)):
        return math.nan
    return a / b if b > 0 else (math.inf if a > 0 else math.nan)


def run_progress(run_dir: Path) -> tuple[int, int] | None:
    """(env steps its slowest seed has logged, the run's steps) of the training run in
    `run_dir`; None where no run started there (or for a stage that is not a run)."""
    from relayjax import train

    if not (run_dir / RUN_FILE).is_file():
        return None
    last: dict[int, int] = {}
    logged = (run_dir / train.METRICS_FILE).is_file()
    for r in train.read_metrics(run_dir) if logged else []:
        if r.get("step") is not None:
            last[int(r["seed"])] = max(last.get(int(r["seed"]), 0), int(r["step"]))
    return (min(last.values()) if last else 0), int(train.load_spec(run_dir).steps)


def _progress_cell(steps: tuple[int, int] | None) -> str:
    """'done of total' while a run trains; its steps alone once there (whole chunks overshoot)."""
    if steps is None:
        return ""
    return f"{steps[0]:,}" if steps[0] >= steps[1] else f"{steps[0]:,} of {steps[1]:,}"


def steady_relay(
    pairs: list[dict[str, Any]],
    evaluation: dict[str, Any],
    groups: Sequence[str] = ("sac", "sta"),
    max_failure: float = STEADY_MAX_FAILURE,
) -> dict[str, Any]:
    """Claim 2 among steady test agents only: per test group, the relay failure (mean over
    stranger groups of the mean over pairs, self pairs left out) of its agents whose own
    ordinary failure rate (`evaluation`: a relayjax.evaluate summary.json; agents matched by
    name) is at most `max_failure`. A test agent that falls from d0 also falls from strangers'
    states; this separates that fragility from the relay failure the paper is about."""
    own = {a["agent"]: float(a["failure_rate"]) for a in evaluation.get("agents", [])}
    out: dict[str, Any] = {"max_failure": max_failure}
    for g in groups:
        tests = sorted({p["test"] for p in pairs if p["test_group"] == g})
        steady = [t for t in tests if own.get(t, math.inf) <= max_failure]
        out[g] = {"relay": relay_of(pairs, steady)[0], "agents": steady, "of": len(tests)}
    if "sac" in out and "sta" in out:
        out["ratio"] = _ratio(out["sac"]["relay"], out["sta"]["relay"])
    return out


def relay_of(pairs: list[dict[str, Any]], tests: Collection[str]) -> tuple[float, int]:
    """The relay failure of the test agents `tests`: the mean over stranger groups of the mean
    over their pairs (self pairs left out), as Table 4's cells and the claims weigh groups; and
    how many strangers those pairs came from."""
    truthy, f = csv_bool, csv_float
    mine = [p for p in pairs if p["test"] in tests and not truthy(p["self"])]
    means = [
        float(np.mean([f(p["failure_rate"]) for p in mine if p["stranger_group"] == sg]))
        for sg in dict.fromkeys(p["stranger_group"] for p in mine)
    ]
    return (float(np.mean(means)) if means else math.nan), len({p["stranger"] for p in mine})


def agent_rows(pairs: list[dict[str, Any]], evaluation: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per test agent of the matrix that the ordinary stage evaluated: its own ordinary
    failure rate and return from d0 (`evaluation`: relayjax.evaluate's summary.json) beside its
    relay failure (`relay_of`), in the matrix's test-group order. An agent high on both falls
    whatever its start; one high on relay alone is the paper's failure to generalise."""
    own = {a["agent"]: a for a in evaluation.get("agents", [])}
    rows = []
    for t in dict.fromkeys(p["test"] for p in pairs):
        if t not in own:
            continue
        relay, n = relay_of(pairs, [t])
        a = own[t]
        rows.append(
            {
                "agent": t,
                "method": next(p["test_group"] for p in pairs if p["test"] == t),
                "ordinary_failure": float(a["failure_rate"]),
                "ordinary_return": float(a["return_mean"]),
                "relay_failure": relay,
                "strangers": n,
                "steady": float(a["failure_rate"]) <= STEADY_MAX_FAILURE,
            }
        )
    return rows


def agents_markdown(env: str, rows: list[dict[str, Any]]) -> str:
    lines = [
        f"**{env}: each test agent's own falls (ordinary, from d0) against its relay falls** "
        f"(relay: mean over stranger groups; steady: ordinary failure <= "
        f"{100 * STEADY_MAX_FAILURE:.0f}%)",
        "",
        "| agent | method | ordinary failure (%) | ordinary return | relay failure (%) | "
        "strangers | steady |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        relay = "-" if not math.isfinite(r["relay_failure"]) else f"{100 * r['relay_failure']:.1f}"
        lines.append(
            f"| {r['agent']} | {r['method']} | {100 * r['ordinary_failure']:.1f} | "
            f"{r['ordinary_return']:.0f} | {relay} | {r['strangers']} | "
            f"{'yes' if r['steady'] else 'no'} |"
        )
    return "\n".join(lines) + "\n"


def plot_agents(env: str, rows: list[dict[str, Any]], path: Path) -> Path:
    """Relay failure against ordinary failure, one point per test agent, coloured by method."""
    from relayjax.analysis import plots

    methods = list(dict.fromkeys(r["method"] for r in rows))
    return plots.scatter_xy(
        np.array([100 * r["ordinary_failure"] for r in rows]),
        np.array([100 * r["relay_failure"] for r in rows]),
        np.array([methods.index(r["method"]) for r in rows]),
        [LABELS.get(m, m) for m in methods],
        path,
        xlabel="ordinary failure from d0 (%)",
        ylabel="relay failure from strangers' states (%)",
        title=f"{env}: test agents' own falls vs relay falls (y = x dashed)",
    )


def claim1_verdict(ratio: float, every_row: bool) -> str:
    """Claim 1 from the relay / reference ratio over stranger groups and whether relay failure
    is above the reference in every row: 'holds' (every row, ratio >= CLAIM1_MIN_RATIO), 'holds
    in part' (above overall, but not in every row or by less), else 'does not hold'."""
    if not ratio > 1.0:  # nan too
        return VERDICTS[2]
    return VERDICTS[0] if every_row and ratio >= CLAIM1_MIN_RATIO else VERDICTS[1]


def claim2_verdict(cut: float, keeps_return: bool, steady_cut: float = math.nan) -> str:
    """Claim 2 from SAC / STA relay failure (`cut`), whether STA kept the ordinary return, and
    the same cut among steady test agents (nan where either method has none): 'holds' (cut >=
    CLAIM2_MIN_CUT, return kept, steady cut > 1 or unknown), 'holds in part' (a cut > 1 with
    the return kept, short of that), else 'does not hold'."""
    if not (cut > 1.0 and keeps_return):  # nan compares False
        return VERDICTS[2]
    steady_ok = math.isnan(steady_cut) or steady_cut > 1.0
    return VERDICTS[0] if cut >= CLAIM2_MIN_CUT and steady_ok else VERDICTS[1]


def training_cost(runs: dict[str, Path]) -> dict[str, dict[str, Any]]:
    """Per method of sac / naive / sta in `runs`: what its training chunks cost
    (`train.chunk_times` of its first seed) and `s_per_kstep`, seconds per 1,000 env steps of
    a seed; methods whose metrics time no plain chunk are left out."""
    from relayjax import train

    out = {}
    for m in ("sac", "naive", "sta"):
        if m not in runs:
            continue
        try:
            t = train.chunk_times(runs[m])
        except (ValueError, FileNotFoundError):
            continue
        out[m] = t | {"s_per_kstep": 1000.0 * t["chunk_s"] / t["steps_per_chunk"]}
    return out


def claim_numbers(
    pairs: list[dict[str, Any]],
    t4: Table4 | None,
    populations: Sequence[str],
    evaluation: dict[str, Any] | None = None,
    cost: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The paper's two claims in this run's numbers (fractions; nan where there is no data).

    claim 1: per stranger group, its reference failure (own states) vs the mean relay failure of
      the populations' test agents on its states (different agents only).
    claim 2: SAC / STA relay failure (mean over stranger groups of the table-4 cells) and the
      ordinary returns of both; with `evaluation` (the ordinary stage's summary.json) also
      the same among steady test agents only (`steady_relay`); with `cost` (`training_cost`)
      STA's training seconds per env step over SAC's (reported, not part of the verdict:
      runs split over calls may have trained on different machines)."""
    truthy, f = csv_bool, csv_float
    rows = []
    for g in dict.fromkeys(p["stranger_group"] for p in pairs):
        mine = [p for p in pairs if p["stranger_group"] == g]
        ref = _stats([f(p["failure_rate"]) for p in mine if truthy(p["self"])])
        relay = _stats(
            [
                f(p["failure_rate"])
                for p in mine
                if not truthy(p["self"]) and p["test_group"] in populations
            ]
        )
        rows.append({"stranger": g, "reference": ref, "relay": relay})
    ref_all = _stats([r["reference"][0] for r in rows])
    relay_all = _stats([r["relay"][0] for r in rows])
    ratio1 = _ratio(relay_all[0], ref_all[0])
    every_row = bool(rows) and all(r["relay"][0] > r["reference"][0] for r in rows if r["relay"][2])
    v1 = claim1_verdict(ratio1, every_row)
    out: dict[str, Any] = {
        "claim1": {
            "rows": rows,
            "reference": ref_all[0],
            "relay": relay_all[0],
            "ratio": ratio1,
            "every_row": every_row,
            "verdict": v1,
            "holds": v1 == VERDICTS[0],
        }
    }
    c2: dict[str, Any] = {"holds": False, "verdict": VERDICTS[2]}
    if t4 is not None and "sac" in t4.cols and "sta" in t4.cols:
        sac = _stats([t4.relay_cell(r, "sac")[0] for r in t4.relay.rows])
        sta = _stats([t4.relay_cell(r, "sta")[0] for r in t4.relay.rows])
        ret_sac, ret_sta = t4.ordinary["sac"]["return"], t4.ordinary["sta"]["return"]
        ratio = _ratio(sac[0], sta[0])
        # "without lowering ordinary return": STA's mean not below SAC's by more than SAC's std
        keeps = math.isfinite(ret_sta[0]) and ret_sta[0] >= ret_sac[0] - (ret_sac[1] or 0.0)
        c2 = {
            "sac_relay": sac[0],
            "sta_relay": sta[0],
            "ratio": ratio,
            "sac_return": ret_sac,
            "sta_return": ret_sta,
            "keeps_return": bool(keeps),
        }
        steady_cut = math.nan
        if evaluation is not None:
            c2["steady"] = steady_relay(pairs, evaluation)
            steady_cut = c2["steady"]["ratio"]
        if cost and "sac" in cost and "sta" in cost:
            c2["cost"] = {
                "sac": cost["sac"]["s_per_kstep"],
                "sta": cost["sta"]["s_per_kstep"],
                "ratio": cost["sta"]["s_per_kstep"] / cost["sac"]["s_per_kstep"],
            }
        c2["verdict"] = claim2_verdict(ratio, bool(keeps), steady_cut)
        c2["holds"] = c2["verdict"] == VERDICTS[0]
    out["claim2"] = c2
    return out


def _pct(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:.1f}%"


def _x(x: float) -> str:
    return "∞" if x == math.inf else "-" if math.isnan(x) else f"{x:.2f}x"


def claims_markdown(c: dict[str, Any]) -> str:
    c1, c2 = c["claim1"], c["claim2"]
    pct, ratio = _pct, _x
    lines = [
        "## The paper's claims, with this run's numbers",
        "",
        "**Claim 1** (paper sec. 2, Table 1): agents fail far more often from strangers' states "
        "than the strangers do from their own (the Reference column: a few %).",
        "",
        "| stranger | reference failure | relay failure (population test agents) | ratio |",
        "|---|---|---|---|",
    ]
    for r in c1["rows"]:
        rf, rl = r["reference"], r["relay"]
        q = _ratio(rl[0], rf[0])
        lines.append(f"| {r['stranger']} | {pct(rf[0])} | {pct(rl[0])} | {ratio(q)} |")
    lines += [
        "",
        f"Here: relay {pct(c1['relay'])} vs reference {pct(c1['reference'])} (mean over stranger "
        f"groups, {ratio(c1['ratio'])}); relay > reference in every row: "
        f"{'yes' if c1['every_row'] else 'no'}. Claim 1 (every row, and at least "
        f"{CLAIM1_MIN_RATIO:g}x over the groups): **{c1['verdict']}**.",
        "",
        "**Claim 2** (paper sec. 3.3, Table 4): STA cuts SAC's relay failure rate, about 3x in "
        "most settings, without lowering the ordinary return.",
        "",
    ]
    if "ratio" not in c2:
        lines.append("Here: not measured (no SAC or no STA test agents with relay results).")
    else:
        rs, rt = c2["sac_return"], c2["sta_return"]
        lines += [
            f"Here: relay failure SAC {pct(c2['sac_relay'])} vs STA {pct(c2['sta_relay'])} (mean "
            f"over stranger groups): STA cuts it **{ratio(c2['ratio'])}** (paper ~3x); ordinary "
            f"return SAC {_pm(rs[0], rs[1])} vs STA {_pm(rt[0], rt[1])} (STA not below SAC by "
            f"more than SAC's std: {'yes' if c2['keeps_return'] else 'no'}).",
        ]
        st = c2.get("steady")
        if st is not None:
            who = lambda g: f"{len(st[g]['agents'])} of {st[g]['of']}"  # noqa: E731
            lines += [
                "",
                f"Among steady test agents only (ordinary failure <= {pct(st['max_failure'])}: "
                f"SAC {who('sac')}, STA {who('sta')}; a test agent that falls from d0 falls "
                f"from strangers' states too): relay failure SAC {pct(st['sac']['relay'])} vs "
                f"STA {pct(st['sta']['relay'])}, a **{ratio(st['ratio'])}** cut.",
            ]
        co = c2.get("cost")
        if co is not None:
            lines += [
                "",
                f"Training cost (the paper: nearly the same): a training chunk without an "
                f"evaluation takes SAC {co['sac']:.3f} s and STA {co['sta']:.3f} s per 1,000 env "
                f"steps of a seed (median over chunks, from the runs' metrics), STA "
                f"**{co['ratio']:.2f}x** SAC's; runs split over calls compare as they ran, on "
                "whichever machines those were.",
            ]
        lines += [
            "",
            f"Claim 2 (a cut of at least {CLAIM2_MIN_CUT:g}x with the return kept, and a cut "
            "among the steady agents where both methods have some; a smaller cut holds it in "
            f"part): **{c2['verdict']}**.",
        ]
    return "\n".join(lines) + "\n"


def _pair(ours: float, theirs: float | None, digits: int) -> str:
    a = f"{ours:.{digits}f}" if math.isfinite(ours) else "-"
    return f"{a} / {'-' if theirs is None else f'{theirs:.{digits}f}'}"


def beside_paper_markdown(env: str, failure_rows: list[dict[str, str]], t4: Table4 | None) -> str:
    """The paper's Table 1 and Table 4 cell by cell, as 'ours / the paper's' means.

    failure_rows: matrix_failure.csv (rows by stranger group, % with _n counts); the paper's
    figures come from `relayjax.paper`, its rows and columns only (SA-PPO on Humanoid, ATLA-PPO
    elsewhere, as in the paper)."""
    from relayjax import paper

    p1, p4 = paper.table1(env), paper.table4(env)
    if not p1:
        return f"The paper has no tables for {env}.\n"
    ours = {r["stranger"]: r for r in failure_rows}

    def mine(stranger: str, col: str) -> float:
        row = ours.get(stranger, {})
        n = float(row.get(f"{col}_n", 0) or 0)
        return float(row.get(col, "nan")) if n > 0 else math.nan

    cols = list(next(iter(p1.values())))
    lines = [
        "**Table 1, relay failure rate (%): ours / the paper's** (means over pairs; the paper: "
        "gym MuJoCo, SAC and TD3 at 3M env steps, PPO at 1M)",
        "",
        "| stranger | " + " | ".join(cols) + " |",
        "|" + "---|" * (len(cols) + 1),
    ]
    for s, row in p1.items():
        cells = [_pair(mine(s, c), row[c][0], 1) for c in cols]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines.append("")
    if t4 is not None and p4:
        methods = list(paper.TABLE4_COLS)
        lines += [
            "**Table 4: ours / the paper's** (means; the paper's naive method had 16 pretrained "
            "agents)",
            "",
            "| | " + " | ".join(LABELS[m] for m in methods) + " |",
            "|" + "---|" * (len(methods) + 1),
        ]

        def ordinary(m: str, key: str) -> float:
            if m not in t4.cols:
                return math.nan
            return (100.0 if key == "failure" else 1.0) * t4.ordinary[m][key][0]

        for key, label, digits in (
            ("return", "ordinary return", 0),
            ("failure", "ordinary failure (%)", 1),
        ):
            cells = [_pair(ordinary(m, key), p4["ordinary"][m][key][0], digits) for m in methods]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        for r in (r for r in p4 if r != "ordinary"):
            cells = [
                _pair(100.0 * t4.relay_cell(r, m)[0], p4[r][m]["failure"][0], 1) for m in methods
            ]
            lines.append(f"| relay, stranger {r} (%) | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def claims_text(c: dict[str, Any]) -> str:
    """One line per claim, for the terminal."""
    c1, c2 = c["claim1"], c["claim2"]
    s = (
        f"claim 1: relay failure {_pct(c1['relay'])} vs reference {_pct(c1['reference'])} "
        f"({_x(c1['ratio'])}) -> {c1['verdict']}"
    )
    if "ratio" in c2:
        s += (
            f"\nclaim 2: relay failure SAC {_pct(c2['sac_relay'])} vs STA {_pct(c2['sta_relay'])} "
            f"({_x(c2['ratio'])} cut, paper ~3x); ordinary return SAC "
            f"{c2['sac_return'][0]:.1f} vs STA {c2['sta_return'][0]:.1f}"
        )
        st = c2.get("steady")
        if st is not None:
            s += (
                f"; steady agents only: SAC {_pct(st['sac']['relay'])} vs STA "
                f"{_pct(st['sta']['relay'])} ({_x(st['ratio'])} cut)"
            )
        if "cost" in c2:
            s += f"; training cost STA {c2['cost']['ratio']:.2f}x SAC's"
        s += f" -> {c2['verdict']}"
    else:
        s += "\nclaim 2: not measured (no SAC or STA relay results)"
    return s


# --------------------------------------------------------------------------------------------
# The study


@dataclasses.dataclass
class StudyResult:
    exit_code: int  # 0 done, 3 budget reached
    out: Path
    report: Path | None
    claims: dict[str, Any] | None
    stages: dict[str, dict[str, Any]]


class Study:
    def __init__(
        self,
        env: str,
        out: str | os.PathLike,
        *,
        preset: str = "default",
        seeds: int = 5,
        algos: Sequence[str] = ALGOS,
        steps_off_policy: int | None = None,
        steps_on_policy: int | None = None,
        preset_off_policy: str | None = None,
        preset_on_policy: str | None = None,
        protocol: str | None = None,
        naive_agents: int | None = None,
        budget_s: float | None = None,
        bundle: str | os.PathLike | None = None,
        max_batch: int = 8192,
        agents_per_call: int | None = None,
        tsne: bool = True,
        ordinary_episodes: int | None = None,
        train_only: str | None = None,
        jobs: int = 1,
        eval_on_host: bool = False,
        overrides: Mapping[str, Mapping[str, Any]] | None = None,
        progress: bool = True,
        command: str | None = None,
        log: Callable[[str], None] | None = None,
    ):
        from relayjax.envs import ENV_NAMES

        if env not in ENV_NAMES:
            raise ValueError(f"unknown env {env!r}; choose one of {', '.join(ENV_NAMES)}")
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        bad = [a for a in algos if a not in ALGOS]
        if bad or not algos:
            raise ValueError(f"unknown algorithm(s) {bad or algos}; choose from {', '.join(ALGOS)}")
        if seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {seeds}")
        if budget_s is not None and budget_s < 0:
            raise ValueError(f"--budget-s must be >= 0, got {budget_s}")
        if naive_agents is not None and naive_agents < 1:
            raise ValueError(f"--naive-agents must be >= 1, got {naive_agents}")
        if ordinary_episodes is not None and ordinary_episodes < 0:
            raise ValueError(f"--ordinary-episodes must be >= 0, got {ordinary_episodes}")
        if protocol not in (None, "tiny", "paper"):
            raise ValueError(f"unknown protocol {protocol!r}; choose tiny or paper")
        if train_only not in (None, *FAMILY_NAMES):
            raise ValueError(f"unknown --train-only family {train_only!r}; choose off or on")
        if jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {jobs}")
        self.log = log or (lambda msg: print(f"[study] {msg}", file=sys.stderr, flush=True))
        if "sac" not in algos:
            self.log("adding sac to --algos: STA and the naive method are compared with SAC")
        algos = study_algos(algos)
        self.env, self.out, self.preset, self.seeds = env, Path(out), preset, int(seeds)
        self.algos = tuple(algos)
        # the training preset per family; `preset` alone decides the rest (protocol, episodes)
        self.presets = family_presets(preset, preset_off_policy, preset_on_policy)
        self.steps = {
            "off": int(steps_off_policy or default_steps(env, self.presets["off"])[0]),
            "on": int(steps_on_policy or default_steps(env, self.presets["on"])[1]),
        }
        if min(self.steps.values()) < 1:
            raise ValueError(f"step budgets must be >= 1, got {self.steps}")
        self.overrides = family_overrides(env, self.presets, self.algos, overrides)
        self.protocol, self.keep_bad = study_protocol(preset, protocol)
        self.naive_agents = naive_agents
        self.budget_s = budget_s
        # one family's runs only (e.g. the 16-env paper PPO on a CPU, SAC on a GPU); the
        # relay stages wait for a call without it
        self.train_only = train_only
        self.jobs = int(jobs)
        self.eval_on_host = bool(eval_on_host)
        # how --jobs > 1 starts its training processes (tests swap in threads)
        self.executor: Callable[[int], concurrent.futures.Executor] = _process_pool
        self.bundle = Path(bundle) if bundle else None
        self.max_batch, self.tsne, self.progress = max_batch, tsne, progress
        # Table 4's ordinary rows: E episodes per agent (0: the runs' own last evaluation); tiny
        # agents play as many steps as their training evaluations did
        tiny = preset == "tiny"
        episodes = 4 if tiny else 100
        self.ordinary_episodes = episodes if ordinary_episodes is None else ordinary_episodes
        self.ordinary_steps = 200 if tiny else None
        # tiny: one test agent per relay call, so that adding the naive agent to the matrix
        # reuses the compiled relay program (shapes stay [1, chunk]) instead of compiling again
        self.agents_per_call = agents_per_call or (1 if preset == "tiny" else None)
        self.command = command or "relayjax.study.Study(...).run()"
        # a budget stop checkpoints where it stops (Clock.train_callback), so the periodic
        # checkpoints only bound what a kill loses: a quarter of a call. With a bundle the
        # replay buffers stay out of the checkpoints (they could not travel) and beside them
        # on this machine ("local"): the next call on a machine still warm goes on with them
        ckpt_min = 5.0 if budget_s is None else min(5.0, max(0.5, budget_s / 240.0))
        self.checkpoint_minutes = ckpt_min
        self.checkpoint_replay = "local" if self.bundle else "auto"
        self.clock = Clock(budget_s, 60.0 * ckpt_min)
        self.mdir = self.out / "matrix"
        self.state: dict[str, Any] = {"stages": {}, "calls": []}

    # ---------------------------------------------------------------- bookkeeping

    def _load_state(self) -> None:
        p = self.out / STUDY_FILE
        if p.is_file():
            self.state = json.loads(p.read_text())
            self.state.setdefault("stages", {})
            self.state.setdefault("calls", [])

    def _save_state(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        p = self.out / STUDY_FILE
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(jsonable(self.state), indent=1))
        os.replace(tmp, p)

    def _stage(self, name: str, estimate_s: float, done: bool, fn: Callable[[], Any]) -> Any:
        rec = self.state["stages"].setdefault(name, {"wall_s": 0.0, "done": False})
        if done:
            rec["done"] = True
            self.log(f"{name}: done already, skipped")
            return None
        self.clock.check(name, estimate_s)
        self.log(f"{name}: running")
        t = time.monotonic()
        try:
            result = fn()
        finally:
            rec["wall_s"] = float(rec.get("wall_s", 0.0)) + time.monotonic() - t
            self._save_state()
        rec["done"] = True
        self._save_state()
        return result

    def run_dir(self, method: str) -> Path:
        return self.out / "runs" / method

    # ---------------------------------------------------------------- stages

    def _train(self, m: Method, source_args: dict[str, Any]) -> Path:
        d = self.run_dir(m.name)
        return _train_run(
            d, self._train_kwargs(m, source_args), self.progress, self.clock.train_callback(d)
        )

    def _train_kwargs(self, m: Method, source_args: dict[str, Any]) -> dict[str, Any]:
        """train.train's arguments for method `m` (a note where its run started otherwise)."""
        from relayjax import train

        d = self.run_dir(m.name)
        steps = self.steps[m.family]
        preset = self.presets[m.family]
        overrides = algo_overrides(self.env, preset, m.algo, self.overrides[m.family])
        if (d / train.RUN_FILE).is_file():
            had = train.load_spec(d)
            if had.steps != steps:
                self.log(f"note: {d} was started with {had.steps} steps; it keeps them")
            if had.preset != preset:
                self.log(f"note: {d} was started with preset {had.preset}; it keeps it")
            if had.overrides != jsonable(overrides):
                self.log(f"note: {d} was started with overrides {had.overrides}; it keeps them")
        return {
            "env_name": self.env,
            "algo": m.algo,
            "seeds": self.seeds,
            "steps": steps,
            "preset": preset,
            "overrides": dict(overrides),
            "source_args": source_args,
            "seed": SEED_BASE[m.name],
            "eval_steps": 200 if preset == "tiny" else None,
            "checkpoint_minutes": self.checkpoint_minutes,
            "checkpoint_replay": self.checkpoint_replay,
            "eval_on_host": self.eval_on_host,
        }

    def independent_runs(self) -> list[Method]:
        """The training runs that wait for no other stage: every population and STA (of
        --train-only's family only, with it), in the order they train one after another."""
        pops = [m for m in methods_of(self.algos) if not m.test_only]
        sta = methods_of(self.algos)[-1]
        return [m for m in [*pops, sta] if self.train_only in (None, m.family)]

    def _train_side_by_side(self, methods: Sequence[Method]) -> None:
        """--jobs N: train `methods` (none waiting for another's output) N at a time, each
        in a process of its own (`_train_job`). A budget stop or an error in one run lets the
        running ones finish or stop at their own checkpoint, starts no more, then is raised."""
        import jax

        todo = []
        for m in methods:
            if is_finished(self.run_dir(m.name)):
                self._stage(f"train:{m.name}", 0.0, True, lambda: None)
                self._drop_unread_critics(m.name)
            else:
                todo.append(m)
        cache = jax.config.jax_compilation_cache_dir or None
        stop: BaseException | None = None
        running: dict[concurrent.futures.Future[str], tuple[Method, float]] = {}
        with self.executor(min(self.jobs, max(1, len(todo)))) as pool:
            while todo or running:
                while todo and stop is None and len(running) < self.jobs:
                    m = todo[0]
                    try:
                        self.clock.check(f"train:{m.name}", self._train_estimate(m))
                    except BudgetReached as e:
                        stop = e
                        break
                    todo.pop(0)
                    src = self._source_args(m)
                    job = {
                        "name": f"train:{m.name}",
                        "run_dir": str(self.run_dir(m.name)),
                        "kwargs": self._train_kwargs(m, src),
                        "budget_s": None
                        if self.budget_s is None
                        else self.budget_s - self.clock.elapsed(),
                        "checkpoint_s": self.clock.checkpoint_s,
                        "compile_cache": cache,
                        "report_s": 60.0 if self.progress else math.inf,
                    }
                    others = ", ".join(r.name for r, _ in running.values())
                    self.log(f"train:{m.name}: running" + (f" beside {others}" if others else ""))
                    running[pool.submit(_train_job, job)] = (m, time.monotonic())
                if not running:
                    break
                finished, _ = concurrent.futures.wait(
                    running, return_when=concurrent.futures.FIRST_COMPLETED
                )
                for f in finished:
                    m, t0 = running.pop(f)
                    name = f"train:{m.name}"
                    rec = self.state["stages"].setdefault(name, {"wall_s": 0.0, "done": False})
                    rec["wall_s"] = float(rec.get("wall_s", 0.0)) + time.monotonic() - t0
                    try:
                        status = f.result()
                    except BaseException as e:
                        status = f"error ({type(e).__name__}: {e})"
                        if stop is None or isinstance(stop, BudgetReached):
                            stop = e  # the first error outranks a budget stop
                    if status == "done":
                        rec["done"] = True
                        self.log(f"{name}: done ({rec['wall_s']:.0f} s)")
                    elif status.startswith("budget"):
                        stop = stop or BudgetReached(status.removeprefix("budget: "))
                    else:
                        self.log(f"{name}: {status}")
                    self._save_state()
                    if status == "done":
                        self._drop_unread_critics(m.name)
        if stop is not None:
            raise stop

    def _train_estimate(self, m: Method) -> float:
        """Seconds a training stage should have left before it starts. An off-policy run that
        cannot carry its replay buffer into the next call (with --bundle) is worth starting
        only where it can finish in this one, if a call can hold it: it is estimated by the
        longest finished off-policy run of this study (the same steps and preset). A run too
        long for any call is split whatever happens, and `Clock.start_needs` starts it in a
        call's tail where that adds no piece."""
        base = STAGE_ESTIMATE_S["train"]
        # (local buffers outlive a call only on a machine still warm: not to be counted on)
        if m.family != "off" or self.checkpoint_replay not in ("never", "local"):
            return base
        if (self.run_dir(m.name) / RUN_FILE).is_file():  # started already: split anyway
            return base
        walls = [
            float(rec.get("wall_s", 0.0))
            for name, rec in self.state["stages"].items()
            if rec.get("done")
            and name.startswith("train:")
            and family_of(name.removeprefix("train:")) == "off"
        ]
        return max([base, *walls])

    def _source_args(self, m: Method) -> dict[str, Any]:
        """Where method `m`'s episodes restart (train's source args) among the runs that wait
        for nothing: STA's pool (smaller at the CPU presets), d0 for every population."""
        if m.name != "sta":
            return {}
        small = self.presets["off"] in ("tiny", "cpu")
        return {"sta": True, **(SMALL_STA_ARGS if small else {})}

    def _policy_files(self, methods: Sequence[str]) -> list[Path]:
        from relayjax import checkpoint

        return checkpoint.find_policies([self.run_dir(m) for m in methods])

    def _matrix_current(self, strangers: Sequence[str], tests: Sequence[str]) -> bool:
        """matrix/ already holds exactly these agents, at these paths (a bundle unpacked into
        another --out needs a cheap relay_matrix call from the caches to rewrite the paths)."""
        from relayjax.tables import read_csv

        files = ("pairs.csv", "strangers.csv", "summary.json")
        if not all((self.mdir / f).is_file() for f in files):
            return False
        proto = json.loads((self.mdir / "summary.json").read_text()).get("protocol")
        if proto != json.loads(json.dumps(self.protocol.to_dict())):
            return False
        try:
            want_s = {str(p.resolve()) for p in self._policy_files(strangers)}
            want_t = {str(p.resolve()) for p in self._policy_files(tests)}
        except FileNotFoundError:  # a run not exported yet
            return False
        have_s = {str(Path(r["file"]).resolve()) for r in read_csv(self.mdir / "strangers.csv")}
        pairs = read_csv(self.mdir / "pairs.csv")
        have_t = {str(Path(r["test_file"]).resolve()) for r in pairs}
        if have_s != want_s or not (want_t <= have_t) or not (have_t <= want_s | want_t):
            return False
        return all(Path(p).is_file() for p in have_s | have_t)

    def _matrix_estimate(self, strangers: Sequence[str]) -> float:
        n = len(self._policy_files(strangers))
        have = len(list((self.mdir / "states").glob("*.npz")))
        return STAGE_ESTIMATE_S["matrix"] + STATES_S * max(0, n - have)

    def _relay(self, strangers: Sequence[str], tests: Sequence[str]) -> None:
        from relayjax import relay_matrix

        relay_matrix.relay_matrix(
            [str(self.run_dir(m)) for m in strangers],
            self.mdir,
            self.protocol,
            test_only=[str(self.run_dir(m)) for m in tests],
            keep_bad_strangers=self.keep_bad,
            max_batch=self.max_batch,
            agents_per_call=self.agents_per_call,
            progress=self.progress,
            on_pair_done=self.clock.pair_callback(),
            log=self.log,
        )

    def _drop_unread_critics(self, method: str) -> None:
        """Drop the critics of a finished run of a CRITICS_UNREAD method from its exported
        policies, except where a state or pair file in matrix/ already names a policy's file
        hash (rewriting it would orphan that cache)."""
        from relayjax import checkpoint, relay

        run = self.run_dir(method)
        if method not in CRITICS_UNREAD or not is_finished(run):
            return
        cached = [p.name for d in ("states", "pairs") for p in (self.mdir / d).glob("*.npz")]
        n = saved = 0
        for f in sorted((run / "policies").glob("*.policy")):
            key = relay.file_sha256(f)[:16]
            if any(key in name for name in cached):
                continue
            size = f.stat().st_size
            if checkpoint.drop_critic(f):
                n, saved = n + 1, saved + size - f.stat().st_size
        if n:
            self.log(
                f"{method}: dropped the critics of {n} exported policies ({saved / 2**20:.1f} "
                "MiB; the study reads SAC's only)"
            )

    def naive_state_files(self) -> list[Path]:
        """The state files matrix/ holds for the SAC strangers (not flagged ones first), N_a of
        them: the naive method's pretrained agents."""
        from relayjax import relay, relay_matrix

        env, agents = relay_matrix.load_agents([self.run_dir("sac")])
        files = [relay_matrix.states_path(self.mdir, a, env, self.protocol) for a in agents]
        files = sorted(f for f in files if f.is_file())
        if not files:
            raise FileNotFoundError(f"no SAC state files in {self.mdir / 'states'}; run matrix")
        good = [f for f in files if not relay.load_states(f).flagged]
        ranked = good + [f for f in files if f not in good]
        n = min(self.naive_agents or len(ranked), len(ranked))
        if self.naive_agents and self.naive_agents > len(ranked):
            self.log(f"note: --naive-agents {self.naive_agents}, but {len(ranked)} SAC strangers")
        return ranked[:n]

    def _fingerprint(self) -> str:
        names = sorted(p.name for p in (self.mdir / "pairs").glob("*.npz"))
        names += sorted(p.name for p in (self.mdir / "states").glob("*.npz"))
        return hashlib.sha256("\n".join(names).encode()).hexdigest()[:16]

    def _analysis_done(self, name: str, output: Path) -> bool:
        rec = self.state["stages"].get(name, {})
        return output.exists() and rec.get("fingerprint") == self._fingerprint()

    def _q_detection(self) -> None:
        from relayjax.analysis import q_detection as qd

        rec = self.state["stages"].setdefault("q_detection", {})
        rec["fingerprint"] = self._fingerprint()
        try:
            # SAC test agents, as the paper's Table 2: each is a stranger too, so its own states
            # are in matrix/ already and nothing is generated
            res = qd.detect_from_matrix(self.mdir, test_groups=["sac"], max_batch=self.max_batch)
            res.write(self.out / "q_detection")
            rec["error"] = None
        except (ImportError, ValueError, FileNotFoundError) as e:
            rec["error"] = f"{type(e).__name__}: {' '.join(str(e).split())}"
            self.log(f"q_detection skipped: {rec['error']}")

    def _tsne(self) -> None:
        rec = self.state["stages"].setdefault("tsne", {})
        rec["fingerprint"] = self._fingerprint()
        try:
            paths = tsne_from_matrix(self.mdir, self.out / "tsne", self.protocol, self.runs())
            rec["error"] = None
            rec["figures"] = [str(p.relative_to(self.out)) for p in paths]
        except (ImportError, ValueError, FileNotFoundError) as e:
            rec["error"] = f"{type(e).__name__}: {' '.join(str(e).split())}"
            self.log(f"tsne skipped: {rec['error']}")

    def _ordinary_summary(self) -> dict[str, Any] | None:
        p = self.out / ORDINARY_DIR / "summary.json"
        return json.loads(p.read_text()) if p.is_file() else None

    def _ordinary_current(self) -> bool:
        """ordinary/ evaluated exactly the finished runs' policy files (by sha256, so that a
        bundle unpacked into another --out counts), with this study's episodes."""
        from relayjax import relay

        s = self._ordinary_summary()
        if s is None or s.get("episodes") != self.ordinary_episodes:
            return False
        files = self._policy_files(list(self.runs()))
        return {a["sha256"] for a in s["agents"]} == {relay.file_sha256(p) for p in files}

    def _ordinary(self) -> None:
        from relayjax import evaluate

        # agents that ordinary/ has played already (a stage before the last run finished, or
        # `relayjax.evaluate --out <study>/ordinary` on another machine) are not played again
        ev = evaluate.evaluate(
            [str(d) for d in self.runs().values()],
            episodes=self.ordinary_episodes,
            steps=self.ordinary_steps,
            max_batch=self.max_batch,
            out=self.out / ORDINARY_DIR,
            progress=self.progress,
            reuse=True,
        )
        if ev.reused:
            self.log(f"ordinary: kept the episodes of {ev.reused} of {len(ev.results)} agents")

    def runs(self) -> dict[str, Path]:
        """Finished runs by method."""
        names = [*self.algos, "sta", "naive"]
        return {m: self.run_dir(m) for m in names if is_finished(self.run_dir(m))}

    # ---------------------------------------------------------------- the pipeline

    def run(self) -> StudyResult:
        import jax

        t_call = time.time()
        if self.jobs > 1:
            # each of the --jobs processes would otherwise take 75% of the GPU's memory at start
            # (children inherit the environment; this process's own backend starts just below)
            pre = os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
            if pre.lower() not in ("false", "0"):
                self.log(
                    f"warning: XLA_PYTHON_CLIENT_PREALLOCATE={pre} with --jobs {self.jobs}: "
                    "each process takes its share of the GPU's memory up front"
                )
        self._load_state()
        call = {
            "command": self.command,
            "started": time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(t_call)),
            "device": jax.devices()[0].device_kind,
            "backend": jax.default_backend(),
        }
        self.state["calls"].append(call)
        self.state["settings"] = {
            "env": self.env,
            "preset": self.preset,
            "presets": self.presets,
            "seeds": self.seeds,
            "algos": list(self.algos),
            "steps": self.steps,
            "overrides": self.overrides,
            "protocol": self.protocol.to_dict(),
            "keep_bad_strangers": self.keep_bad,
        }
        code = 0
        try:
            self._pipeline()
        except BudgetReached as e:
            self.log(f"{e}")
            self.log(BUDGET_MESSAGE)
            code = EXIT_BUDGET
        except BaseException:
            # a crash (or a kill by KeyboardInterrupt) still hands on what this call finished
            call.update(wall_s=time.time() - t_call, exit_code="error")
            self._save_state()
            if self.bundle is not None:
                write_bundle(self.out, self.bundle, self.log, cache=compile_cache.current_dir())
            raise
        call["wall_s"] = time.time() - t_call
        call["exit_code"] = code
        self._save_state()
        report, claims = None, None
        final = code == 0 and self.train_only is None
        try:
            report, claims = self.report(final=final)
        except Exception as e:  # the report of a partial study must not hide the stop itself
            if final:
                raise
            self.log(f"note: no study.md yet ({type(e).__name__}: {e})")
        if self.bundle is not None:
            write_bundle(self.out, self.bundle, self.log, cache=compile_cache.current_dir())
        return StudyResult(code, self.out, report, claims, self.state["stages"])

    def _pipeline(self) -> None:
        est = STAGE_ESTIMATE_S
        pops = [m for m in methods_of(self.algos) if not m.test_only]
        first = self.independent_runs()
        if self.jobs > 1:
            self._train_side_by_side(first)
        for m in first if self.jobs == 1 else ():
            src = self._source_args(m)
            done = is_finished(self.run_dir(m.name))
            run = functools.partial(self._train, m, src)
            self._stage(f"train:{m.name}", self._train_estimate(m), done, run)
            self._drop_unread_critics(m.name)
        if self.train_only is not None:
            self.log(f"--train-only {self.train_only}: its runs are trained; rerun without it")
            return

        strangers = [m.name for m in pops]
        done = self._matrix_current(strangers, ["sta"])
        # once the naive method is trained (from this stage's state files), matrix:naive
        # below covers everything this call would do
        done = done or is_finished(self.run_dir("naive"))
        estimate = self._matrix_estimate(strangers)
        self._stage("matrix", estimate, done, lambda: self._relay(strangers, ["sta"]))

        naive = Method("naive", "sac", "off", True)
        done = is_finished(self.run_dir("naive"))

        def train_naive() -> Path:
            files = self.naive_state_files()
            self.log(f"naive method: N_a = {len(files)} SAC strangers' state files")
            return self._train(naive, {"init_states": [str(f) for f in files]})

        self._stage("train:naive", self._train_estimate(naive), done, train_naive)
        self._drop_unread_critics("naive")
        done = self._matrix_current(strangers, ["sta", "naive"])
        both = ["sta", "naive"]
        self._stage("matrix:naive", est["matrix"], done, lambda: self._relay(strangers, both))

        if self.ordinary_episodes:
            done = self._ordinary_current()
            self._stage("ordinary", est["analysis"], done, self._ordinary)

        for name, fn in (("q_detection", self._q_detection), ("tsne", self._tsne)):
            if name == "tsne" and not self.tsne:
                continue
            done = self._analysis_done(name, self.out / name)
            self._stage(name, est["analysis"], done, fn)

    # ---------------------------------------------------------------- report

    def report(self, final: bool = True) -> tuple[Path, dict[str, Any] | None]:
        """Write table4.{md,csv} and study.md from what exists; returns study.md and the claims."""
        from relayjax.tables import read_csv, write_csv

        t = time.monotonic()
        lines = [f"# Relay-race reproduction study: {self.env}", ""]
        calls = self.state["calls"]
        last = calls[-1] if calls else {}
        s = self.state.get("settings", {})
        lines += [
            "- status: **"
            + (
                "complete"
                if final
                else f"partial (--train-only {self.train_only})"
                if self.train_only
                else "partial (budget reached; rerun the command)"
            )
            + "**",
            f"- device: {last.get('device', '?')} ({last.get('backend', '?')}); "
            f"date: {last.get('started', '?')}",
            f"- command: `{self.command}`",
            f"- preset `{self.preset}`"
            + "".join(
                f", {FAMILY_NAMES[f]} `{p}`" for f, p in self.presets.items() if p != self.preset
            )
            + f"; {self.seeds} seed(s) per algorithm, algorithms "
            f"{', '.join(self.algos)} + STA + naive",
            f"- env steps per agent: off-policy (SAC, TD3, STA, naive) {self.steps['off']:,}, "
            f"on-policy (PPO, SA-PPO, ATLA-PPO) {self.steps['on']:,}",
            *(
                f"- {FAMILY_NAMES[f]} config overrides: `{json.dumps(jsonable(o))}`"
                for f, o in self.overrides.items()
                if o
            ),
            f"- relay protocol: {json.dumps(s.get('protocol', self.protocol.to_dict()))}; "
            f"keep_bad_strangers={self.keep_bad}",
            "",
            "## Stages (wall time summed over calls)",
            "",
            "| stage | done | wall s | env steps per agent |",
            "|---|---|---|---|",
        ]
        for name, rec in self.state["stages"].items():
            if name == "report":  # written while this table is: its time is in study.json
                continue
            run = name.removeprefix("train:")
            steps = run_progress(self.run_dir(run)) if run != name else None
            lines.append(
                f"| {name} | {'yes' if rec.get('done') else 'no'} | "
                f"{float(rec.get('wall_s', 0.0)):.1f} | " + _progress_cell(steps) + " |"
            )
        lines += [
            "",
            f"Calls: {len(calls)}; "
            + ", ".join(
                f"{c.get('wall_s', 0):.0f} s on {c.get('device', '?')} "
                f"(exit {c.get('exit_code', '?')})"
                for c in calls
            ),
            "",
        ]

        claims = None
        if (self.mdir / "pairs.csv").is_file():
            pairs = read_csv(self.mdir / "pairs.csv")
            lines += ["## Table 1: relay failure rate", ""]
            lines.append((self.mdir / "matrix_failure.md").read_text())
            lines += ["", (self.mdir / "matrix_return.md").read_text(), ""]
            failure_rows = read_csv(self.mdir / "matrix_failure.csv")
            fail_rows = [r["stranger"] for r in failure_rows]
            evaluation = self._ordinary_summary() if self._ordinary_current() else None
            t4 = table4(pairs, self.runs(), fail_rows, evaluation)
            (self.out / "table4.md").write_text(t4.markdown(self.env))
            write_csv(self.out / "table4.csv", t4.csv_rows())
            lines += ["## Table 4: SAC vs the naive method vs STA", "", t4.markdown(self.env)]
            if "naive" in t4.cols:
                lines.append(
                    f"The naive method restarts from the state files of "
                    f"{len(self._naive_files_used())} SAC strangers of this study (the paper: 16 "
                    "pretrained SAC agents); it has seen the SAC strangers' states, so its SAC row "
                    "is in-distribution for it."
                )
                lines.append("")
            claims = claim_numbers(pairs, t4, self.algos, evaluation, training_cost(self.runs()))
            lines.append(claims_markdown(claims))
            if evaluation is not None:
                rows = agent_rows(pairs, evaluation)
                write_csv(self.out / "agents.csv", rows)
                (self.out / "agents.md").write_text(agents_markdown(self.env, rows))
                lines += ["## Test agents: their own falls against their relay falls", ""]
                lines.append(agents_markdown(self.env, rows))
                plot_agents(self.env, rows, self.out / "agents.png")
                lines += ["![agents](agents.png)", ""]
            lines += ["## Beside the paper", "", beside_paper_markdown(self.env, failure_rows, t4)]
        else:
            lines += ["No relay matrix yet.", ""]

        for name, title, md in (
            ("q_detection", "Q detection (paper Table 2), SAC test agents", "detection.md"),
            ("tsne", "t-SNE of the strangers' states (paper Figure 1)", None),
        ):
            lines += [f"## {title}", ""]
            rec = self.state["stages"].get(name, {})
            if rec.get("error"):
                lines += [f"Not produced: {rec['error']}", ""]
            elif md and (self.out / name / md).is_file():
                lines += [(self.out / name / md).read_text(), ""]
            elif not md and rec.get("figures"):
                lines += [f"![{Path(f).stem}]({f})" for f in rec["figures"] if f.endswith(".png")]
                lines.append("")
            else:
                lines += ["Not run yet.", ""]
        path = self.out / "study.md"
        self.out.mkdir(parents=True, exist_ok=True)
        path.write_text("\n".join(lines))
        rec = self.state["stages"].setdefault("report", {"wall_s": 0.0})
        rec["wall_s"] = float(rec.get("wall_s", 0.0)) + time.monotonic() - t
        rec["done"] = final
        self._save_state()
        return path, claims

    def _naive_files_used(self) -> list[str]:
        d = self.run_dir("naive")
        if not (d / "run.json").is_file():
            return []
        return list(json.loads((d / "run.json").read_text())["source_args"].get("init_states", []))


def tsne_from_matrix(
    mdir: Path, out: Path, protocol: Protocol, runs: dict[str, Path], per_group: int = 2
) -> list[Path]:
    """Figure 1 from a relay_matrix directory, with no rollout: the states of the best
    `per_group` strangers of each algorithm (by their episodes' mean return), coloured by agent
    and by the cached relay outcome of the best SAC and the best STA agent (by ordinary return;
    NaN = a state the agent was not tested on: its stranger failed it, or its own states)."""
    from relayjax import checkpoint, relay, relay_matrix
    from relayjax.analysis import tsne

    tests = {
        m: max(checkpoint.find_policies([runs[m]]), key=_eval_return)
        for m in ("sac", "sta")
        if m in runs
    }
    stranger_files = [r for m, r in runs.items() if m not in ("sta", "naive")]
    env, agents = relay_matrix.load_agents(stranger_files, test_only=list(tests.values()))
    by_file = {a.path.resolve(): a for a in agents}
    chosen: list[tuple[Any, Any]] = []
    for g in sorted({a.group for a in agents if a.stranger}):
        sets = []
        for a in (a for a in agents if a.stranger and a.group == g):
            p = relay_matrix.states_path(mdir, a, env, protocol)
            if p.is_file():
                sets.append((a, relay.load_states(p)))
        chosen += best_strangers(sets, per_group)
    if not chosen:
        raise ValueError(f"no stranger states in {mdir / 'states'}")
    smap = tsne.state_map([s for _, s in chosen], [a.label for a, _ in chosen])
    out.mkdir(parents=True, exist_ok=True)
    paths = [tsne.plot_by_agent(smap, out / "tsne_agents.png")]
    for m, f in tests.items():
        t = by_file[f.resolve()]
        failed = np.full(smap.xy.shape[0], np.nan)
        for g, (a, _) in enumerate(chosen):
            p = relay_matrix.pair_path(mdir, a, t, env, protocol)
            if a is t or not p.is_file():
                continue
            idx, res = relay_matrix.load_pair(p)
            outcome = dict(zip(idx.tolist(), res.failed().astype(float).tolist(), strict=True))
            mask = smap.group == g
            failed[mask] = [outcome.get(int(r), np.nan) for r in smap.row[mask]]
        name = f"{LABELS[m]} {t.label}"
        paths.append(
            tsne.plot_outcome(smap, failed, out / f"tsne_relay_{m}.png", name, protocol.length)
        )
    return paths


def best_strangers(sets: list[tuple[Any, Any]], n: int) -> list[tuple[Any, Any]]:
    """The `n` best of one algorithm's (agent, state set) pairs for Figure 1: strangers the
    protocol kept before flagged ones (a flagged stranger's states were never relay-tested, so
    it would colour nothing in the outcome figures), then by their episodes' mean return;
    empty sets left out."""

    def key(x: tuple[Any, Any]) -> tuple[bool, float]:
        ret = x[1].meta.get("mean_episode_return")
        return x[1].flagged, -(float(ret) if ret is not None else -math.inf)

    return [x for x in sorted(sets, key=key) if len(x[1])][:n]


def _eval_return(policy_file: Path) -> float:
    from relayjax import checkpoint

    v = checkpoint.load_policy(policy_file).meta.get("eval_return")
    return float(v) if v is not None and math.isfinite(float(v)) else -math.inf


# --------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m relayjax.study",
        description="The paper's reproduction study for one env, resumable: train every "
        "algorithm, STA and the naive method, relay-evaluate them, write the tables and study.md. "
        "Rerun the same command to continue a stopped study.",
        epilog="exit codes: 0 done (with --train-only: that family's runs), 2 bad input, "
        "3 budget reached (rerun to continue). "
        "See the module docstring (python -c 'import relayjax.study; help(relayjax.study)') for "
        "running it in 10-minute GPU calls with --budget-s and --bundle.",
    )
    p.add_argument("--env", default="hopper", help="environment (default hopper)")
    p.add_argument("--out", required=True, help="study directory (runs/, matrix/, study.md, ...)")
    p.add_argument(
        "--preset",
        default="default",
        choices=PRESETS,
        help="training preset: default (GPU-sized), cpu (a 2-core CPU), tiny (tests)",
    )
    paper_of = {"off": "one env, 3M steps", "on": "16 envs: the PPO that learns Hopper in 1M steps"}
    for family, who in (("off", "SAC / TD3 / STA / naive"), ("on", "PPO / SA-PPO / ATLA-PPO")):
        p.add_argument(
            f"--preset-{family}-policy",
            dest=f"preset_{family}",
            default=None,
            choices=FAMILY_PRESETS,
            help=f"training preset of the {who} runs instead of --preset; also paper "
            f"({paper_of[family]})",
        )
    p.add_argument("--seeds", type=int, default=5, help="agents per algorithm (default 5)")
    p.add_argument(
        "--algos",
        default=",".join(ALGOS),
        help=f"comma-separated populations (default {','.join(ALGOS)}); STA and the naive "
        "method are always added, SAC too",
    )
    p.add_argument(
        "--steps-off-policy",
        type=float,
        default=None,
        help="env steps per SAC / TD3 / STA / naive agent (default: the preset's SAC run length)",
    )
    p.add_argument(
        "--steps-on-policy",
        type=float,
        default=None,
        help="env steps per PPO / SA-PPO / ATLA-PPO agent (default: the preset's PPO run length)",
    )
    for family, who in (("off", "SAC / TD3 / STA / naive"), ("on", "PPO / SA-PPO / ATLA-PPO")):
        p.add_argument(
            f"--set-{family}-policy",
            dest=f"set_{family}",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help=f"config override for every {who} run whose config has the field "
            "(repeatable), as train.py's --set",
        )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--paper-protocol", action="store_true", help="the paper's relay protocol")
    g.add_argument(
        "--tiny-protocol", action="store_true", help="a tiny one (M=8, T=100, K=2, L=20)"
    )
    p.add_argument(
        "--naive-agents", type=int, default=None, help="N_a: SAC strangers' state files (all)"
    )
    p.add_argument(
        "--budget-s",
        type=float,
        default=None,
        help="stop cleanly (exit 3) before this many seconds of wall time",
    )
    p.add_argument(
        "--bundle",
        default=None,
        metavar="FILE.tar.gz",
        help="pack the study at the end (FILE, then FILE.1.tar.gz, ... past 14 MiB)",
    )
    p.add_argument(
        "--from-bundle",
        default=None,
        nargs="+",
        metavar="FILE.tar.gz",
        help="unpack FILE and its further parts into --out first (FILE's parts may follow it, "
        "as a glob like bundle/hopper*.tar.gz gives them)",
    )
    p.add_argument("--max-batch", type=int, default=8192, help="envs per relay device call")
    p.add_argument(
        "--agents-per-call",
        type=int,
        default=None,
        help="test agents per relay call (default: all of an architecture; 1 with --preset tiny)",
    )
    p.add_argument(
        "--ordinary-episodes",
        type=int,
        default=None,
        help="Table 4's ordinary rows: relayjax.evaluate episodes per agent (100; 4 with --preset "
        "tiny; 0: the training runs' own last evaluation)",
    )
    p.add_argument(
        "--train-only",
        default=None,
        choices=tuple(FAMILY_NAMES),
        help="train only this family's runs (off: SAC, TD3, STA; on: PPO, SA-PPO, ATLA), e.g. "
        "the paper's 16-env PPO on a CPU, then stop; a later call without it does the rest",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="training runs side by side, each in its own process on the same device "
        "(default 1; the naive method still waits for the relay matrix)",
    )
    p.add_argument(
        "--eval-on-host",
        choices=("on", "off"),
        default="off",
        help="play the training runs' evaluations on the host CPU beside the accelerator's "
        "training (train.py's flag); off (default): on the device",
    )
    p.add_argument("--no-tsne", action="store_true", help="skip the t-SNE figure")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    compile_cache.add_argument(p)
    return p


def _steps(x: float | None, flag: str) -> int | None:
    if x is None:
        return None
    if x != int(x) or x < 1:
        raise ValueError(f"{flag} must be a positive whole number, got {x}")
    return int(x)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    compile_cache.enable(args.compile_cache)
    command = "python -m relayjax.study " + shlex.join(argv)
    try:
        algos = [a.strip() for a in args.algos.split(",") if a.strip()]
        texts = {"off": args.set_off, "on": args.set_on}
        study = Study(
            args.env,
            args.out,
            preset=args.preset,
            seeds=args.seeds,
            algos=algos,
            steps_off_policy=_steps(args.steps_off_policy, "--steps-off-policy"),
            steps_on_policy=_steps(args.steps_on_policy, "--steps-on-policy"),
            preset_off_policy=args.preset_off,
            preset_on_policy=args.preset_on,
            protocol="paper" if args.paper_protocol else "tiny" if args.tiny_protocol else None,
            naive_agents=args.naive_agents,
            budget_s=args.budget_s,
            bundle=args.bundle,
            max_batch=args.max_batch,
            agents_per_call=args.agents_per_call,
            tsne=not args.no_tsne,
            ordinary_episodes=args.ordinary_episodes,
            train_only=args.train_only,
            jobs=args.jobs,
            eval_on_host=args.eval_on_host == "on",
            overrides=parse_family_overrides(
                args.env,
                family_presets(args.preset, args.preset_off, args.preset_on),
                study_algos(algos),
                texts,
            ),
            progress=not args.quiet,
            command=command,
        )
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


if __name__ == "__main__":
    sys.exit(main())
