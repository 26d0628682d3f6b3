"""The study's stages, in order, each skipped when its output exists."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from relayjax import compile_cache
from relayjax.sources import SMALL_STA_ARGS
from relayjax.study.agents import agent_rows, agents_markdown, plot_agents
from relayjax.study.budget import (
    BUDGET_MESSAGE,
    EXIT_BUDGET,
    STAGE_ESTIMATE_S,
    STATES_S,
    BudgetReached,
    Clock,
)
from relayjax.study.bundle import write_bundle
from relayjax.study.claims import claim_numbers, claims_markdown, training_cost
from relayjax.study.config import (
    FAMILY_NAMES,
    SEED_BASE,
    Method,
    StudyConfig,
    algo_overrides,
    family_of,
    methods_of,
)
from relayjax.study.figure1 import tsne_from_matrix
from relayjax.study.paper_tables import beside_paper_markdown, table4
from relayjax.study.report import progress_cell, run_progress
from relayjax.study.training import process_pool, train_job, train_run
from relayjax.train import RUN_FILE, is_finished, jsonable

STUDY_FILE = "study.json"
# Methods whose critics the study never reads (Q detection takes SAC's, as the paper's Table 2):
# their exported policies lose the critic once trained, before a relay cache names their files,
# which keeps bundles small (a twin-Q critic is 2/3 of a (256, 256) policy file).
CRITICS_UNREAD = ("td3", "sta", "naive")
ORDINARY_DIR = "ordinary"  # relayjax.evaluate's output: Table 4's ordinary rows


@dataclasses.dataclass
class StudyResult:
    exit_code: int  # 0 done, 3 budget reached
    out: Path
    report: Path | None
    claims: dict[str, Any] | None
    stages: dict[str, dict[str, Any]]


class Study:
    """The study of one env (`StudyConfig`), resumable: `run()` runs every stage whose output
    is missing, in order, and writes study.md. `log` takes one line of progress at a time
    (default: stderr)."""

    def __init__(self, config: StudyConfig, log: Callable[[str], None] | None = None):
        self.log = log or (lambda msg: print(f"[study] {msg}", file=sys.stderr, flush=True))
        if "sac" not in config.algos:
            self.log("adding sac to --algos: STA and the naive method are compared with SAC")
        self.config = config.resolved()
        self.out = self.config.out
        self.protocol, self.keep_bad = self.config.relay_protocol
        # how --jobs > 1 starts its training processes (tests swap in threads)
        self.executor: Callable[[int], concurrent.futures.Executor] = process_pool
        self.clock = Clock(self.config.budget_s, 60.0 * self.config.checkpoint_minutes)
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
        return train_run(
            d,
            self._train_kwargs(m, source_args),
            self.config.progress,
            self.clock.train_callback(d),
        )

    def _train_kwargs(self, m: Method, source_args: dict[str, Any]) -> dict[str, Any]:
        """train.train's arguments for method `m` (a note where its run started otherwise)."""
        from relayjax import train

        d = self.run_dir(m.name)
        steps = self.config.steps[m.family]
        preset = self.config.presets[m.family]
        overrides = algo_overrides(self.config.env, preset, m.algo, self.config.overrides[m.family])
        if (d / train.RUN_FILE).is_file():
            had = train.load_spec(d)
            if had.steps != steps:
                self.log(f"note: {d} was started with {had.steps} steps; it keeps them")
            if had.preset != preset:
                self.log(f"note: {d} was started with preset {had.preset}; it keeps it")
            if had.overrides != jsonable(overrides):
                self.log(f"note: {d} was started with overrides {had.overrides}; it keeps them")
        return {
            "env_name": self.config.env,
            "algo": m.algo,
            "seeds": self.config.seeds,
            "steps": steps,
            "preset": preset,
            "overrides": dict(overrides),
            "source_args": source_args,
            "seed": SEED_BASE[m.name],
            "eval_steps": 200 if preset == "tiny" else None,
            "checkpoint_minutes": self.config.checkpoint_minutes,
            "checkpoint_replay": self.config.checkpoint_replay,
            "eval_on_host": self.config.eval_on_host,
        }

    def independent_runs(self) -> list[Method]:
        """The training runs that wait for no other stage: every population and STA (of
        --train-only's family only, with it), in the order they train one after another."""
        pops = [m for m in methods_of(self.config.algos) if not m.test_only]
        sta = methods_of(self.config.algos)[-1]
        return [m for m in [*pops, sta] if self.config.train_only in (None, m.family)]

    def _train_side_by_side(self, methods: Sequence[Method]) -> None:
        """--jobs N: train `methods` (none waiting for another's output) N at a time, each
        in a process of its own (`train_job`). A budget stop or an error in one run lets the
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
        with self.executor(min(self.config.jobs, max(1, len(todo)))) as pool:
            while todo or running:
                while todo and stop is None and len(running) < self.config.jobs:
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
                        if self.config.budget_s is None
                        else self.config.budget_s - self.clock.elapsed(),
                        "checkpoint_s": self.clock.checkpoint_s,
                        "compile_cache": cache,
                        "report_s": 60.0 if self.config.progress else math.inf,
                    }
                    others = ", ".join(r.name for r, _ in running.values())
                    self.log(f"train:{m.name}: running" + (f" beside {others}" if others else ""))
                    running[pool.submit(train_job, job)] = (m, time.monotonic())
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
        if m.family != "off" or self.config.checkpoint_replay not in ("never", "local"):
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
        small = self.config.presets["off"] in ("tiny", "cpu")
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
            max_batch=self.config.max_batch,
            agents_per_call=self.config.agents_per_call,
            progress=self.config.progress,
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
        n = min(self.config.naive_agents or len(ranked), len(ranked))
        if self.config.naive_agents and self.config.naive_agents > len(ranked):
            self.log(
                f"note: --naive-agents {self.config.naive_agents}, but {len(ranked)} SAC strangers"
            )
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
            res = qd.detect_from_matrix(
                self.mdir, test_groups=["sac"], max_batch=self.config.max_batch
            )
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
        if s is None or s.get("episodes") != self.config.ordinary_episodes:
            return False
        files = self._policy_files(list(self.runs()))
        return {a["sha256"] for a in s["agents"]} == {relay.file_sha256(p) for p in files}

    def _ordinary(self) -> None:
        from relayjax import evaluate

        # agents that ordinary/ has played already (a stage before the last run finished, or
        # `relayjax.evaluate --out <study>/ordinary` on another machine) are not played again
        ev = evaluate.evaluate(
            [str(d) for d in self.runs().values()],
            episodes=self.config.ordinary_episodes,
            steps=self.config.ordinary_steps,
            max_batch=self.config.max_batch,
            out=self.out / ORDINARY_DIR,
            progress=self.config.progress,
            reuse=True,
        )
        if ev.reused:
            self.log(f"ordinary: kept the episodes of {ev.reused} of {len(ev.results)} agents")

    def runs(self) -> dict[str, Path]:
        """Finished runs by method."""
        names = [*self.config.algos, "sta", "naive"]
        return {m: self.run_dir(m) for m in names if is_finished(self.run_dir(m))}

    # ---------------------------------------------------------------- the pipeline

    def run(self) -> StudyResult:
        import jax

        t_call = time.time()
        if self.config.jobs > 1:
            # each of the --jobs processes would otherwise take 75% of the GPU's memory at start
            # (children inherit the environment; this process's own backend starts just below)
            pre = os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
            if pre.lower() not in ("false", "0"):
                self.log(
                    f"warning: XLA_PYTHON_CLIENT_PREALLOCATE={pre} with --jobs {self.config.jobs}: "
                    "each process takes its share of the GPU's memory up front"
                )
        self._load_state()
        call = {
            "command": self.config.command,
            "started": time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(t_call)),
            "device": jax.devices()[0].device_kind,
            "backend": jax.default_backend(),
        }
        self.state["calls"].append(call)
        self.state["settings"] = {
            "env": self.config.env,
            "preset": self.config.preset,
            "presets": self.config.presets,
            "seeds": self.config.seeds,
            "algos": list(self.config.algos),
            "steps": self.config.steps,
            "overrides": self.config.overrides,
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
            self._write_bundle()
            raise
        call["wall_s"] = time.time() - t_call
        call["exit_code"] = code
        self._save_state()
        report, claims = None, None
        final = code == 0 and self.config.train_only is None
        try:
            report, claims = self.report(final=final)
        except Exception as e:  # the report of a partial study must not hide the stop itself
            if final:
                raise
            self.log(f"note: no study.md yet ({type(e).__name__}: {e})")
        self._write_bundle()
        return StudyResult(code, self.out, report, claims, self.state["stages"])

    def _write_bundle(self) -> None:
        """--bundle: pack the study directory, within the bundle's limits."""
        if self.config.bundle is not None:
            limits = dataclasses.asdict(self.config.bundle_limits)
            cache = compile_cache.current_dir()
            write_bundle(self.out, self.config.bundle, self.log, cache=cache, **limits)

    def _pipeline(self) -> None:
        est = STAGE_ESTIMATE_S
        pops = [m for m in methods_of(self.config.algos) if not m.test_only]
        first = self.independent_runs()
        if self.config.jobs > 1:
            self._train_side_by_side(first)
        for m in first if self.config.jobs == 1 else ():
            src = self._source_args(m)
            done = is_finished(self.run_dir(m.name))
            run = functools.partial(self._train, m, src)
            self._stage(f"train:{m.name}", self._train_estimate(m), done, run)
            self._drop_unread_critics(m.name)
        if self.config.train_only is not None:
            self.log(
                f"--train-only {self.config.train_only}: its runs are trained; rerun without it"
            )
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

        if self.config.ordinary_episodes:
            done = self._ordinary_current()
            self._stage("ordinary", est["analysis"], done, self._ordinary)

        for name, fn in (("q_detection", self._q_detection), ("tsne", self._tsne)):
            if name == "tsne" and not self.config.tsne:
                continue
            done = self._analysis_done(name, self.out / name)
            self._stage(name, est["analysis"], done, fn)

    # ---------------------------------------------------------------- report

    def report(self, final: bool = True) -> tuple[Path, dict[str, Any] | None]:
        """Write table4.{md,csv} and study.md from what exists; returns study.md and the claims."""
        from relayjax.tables import read_csv, write_csv

        t = time.monotonic()
        cfg = self.config
        lines = [f"# Relay-race reproduction study: {cfg.env}", ""]
        calls = self.state["calls"]
        last = calls[-1] if calls else {}
        s = self.state.get("settings", {})
        lines += [
            "- status: **"
            + (
                "complete"
                if final
                else f"partial (--train-only {cfg.train_only})"
                if cfg.train_only
                else "partial (budget reached; rerun the command)"
            )
            + "**",
            f"- device: {last.get('device', '?')} ({last.get('backend', '?')}); "
            f"date: {last.get('started', '?')}",
            f"- command: `{cfg.command}`",
            f"- preset `{cfg.preset}`"
            + "".join(
                f", {FAMILY_NAMES[f]} `{p}`" for f, p in cfg.presets.items() if p != cfg.preset
            )
            + f"; {cfg.seeds} seed(s) per algorithm, algorithms "
            f"{', '.join(cfg.algos)} + STA + naive",
            f"- env steps per agent: off-policy (SAC, TD3, STA, naive) {cfg.steps['off']:,}, "
            f"on-policy (PPO, SA-PPO, ATLA-PPO) {cfg.steps['on']:,}",
            *(
                f"- {FAMILY_NAMES[f]} config overrides: `{json.dumps(jsonable(o))}`"
                for f, o in cfg.overrides.items()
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
                f"{float(rec.get('wall_s', 0.0)):.1f} | " + progress_cell(steps) + " |"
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
            (self.out / "table4.md").write_text(t4.markdown(cfg.env))
            write_csv(self.out / "table4.csv", t4.csv_rows())
            lines += [
                "## Table 4: SAC vs the naive method vs STA",
                "",
                t4.markdown(cfg.env),
            ]
            if "naive" in t4.cols:
                lines.append(
                    f"The naive method restarts from the state files of "
                    f"{len(self._naive_files_used())} SAC strangers of this study (the paper: 16 "
                    "pretrained SAC agents); it has seen the SAC strangers' states, so its SAC row "
                    "is in-distribution for it."
                )
                lines.append("")
            claims = claim_numbers(pairs, t4, cfg.algos, evaluation, training_cost(self.runs()))
            lines.append(claims_markdown(claims))
            if evaluation is not None:
                rows = agent_rows(pairs, evaluation)
                write_csv(self.out / "agents.csv", rows)
                (self.out / "agents.md").write_text(agents_markdown(cfg.env, rows))
                lines += ["## Test agents: their own falls against their relay falls", ""]
                lines.append(agents_markdown(cfg.env, rows))
                plot_agents(cfg.env, rows, self.out / "agents.png")
                lines += ["![agents](agents.png)", ""]
            lines += [
                "## Beside the paper",
                "",
                beside_paper_markdown(cfg.env, failure_rows, t4),
            ]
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
