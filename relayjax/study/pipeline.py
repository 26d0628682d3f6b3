"""The study's stages, in order, each skipped when its output exists (see `relayjax.study`):
train every population and STA, the relay matrix, the naive method and the matrix again, the
ordinary evaluation, Q detection and t-SNE; then study.md and, with --bundle, the bundle."""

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
from relayjax.sources import SourceSpec
from relayjax.study.budget import (
    BUDGET_MESSAGE,
    EXIT_BUDGET,
    STAGE_ESTIMATE_S,
    STATES_S,
    BudgetReached,
    Clock,
)
from relayjax.study.bundle import write_bundle
from relayjax.study.config import Method, StudyConfig, methods_of
from relayjax.study.figure1 import tsne_from_matrix
from relayjax.study.report import write_report
from relayjax.study.training import (
    drop_unread_critics,
    process_pool,
    run_spec,
    source_of,
    train_estimate,
    train_job,
    train_run,
)
from relayjax.train import is_finished, jsonable

STUDY_FILE = "study.json"
ORDINARY_DIR = "ordinary"  # relayjax.evaluate's output: Table 4's ordinary rows
NAIVE = Method("naive", "sac", "off", True)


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
        self.mdir = self.config.matrix_dir
        self.protocol, self.keep_bad = self.config.relay_protocol
        # how --jobs > 1 starts its training processes (tests swap in threads)
        self.executor: Callable[[int], concurrent.futures.Executor] = process_pool
        self.clock = Clock(self.config.budget_s, 60.0 * self.config.checkpoint_minutes)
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

    def _record(self, name: str) -> dict[str, Any]:
        return self.state["stages"].setdefault(name, {"wall_s": 0.0, "done": False})

    def _stage(self, name: str, estimate_s: float, done: bool, fn: Callable[[], Any]) -> Any:
        rec = self._record(name)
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
        return self.config.run_dir(method)

    def runs(self) -> dict[str, Path]:
        """Finished runs by method."""
        names = [*self.config.algos, "sta", "naive"]
        return {m: self.run_dir(m) for m in names if is_finished(self.run_dir(m))}

    def _policy_files(self, methods: Sequence[str]) -> list[Path]:
        from relayjax import checkpoint

        return checkpoint.find_policies([self.run_dir(m) for m in methods])

    # ---------------------------------------------------------------- training

    def _train(self, m: Method, source: SourceSpec) -> Path:
        d = self.run_dir(m.name)
        spec = run_spec(self.config, m, source, self.log)
        callback = self.clock.train_callback(d)
        return train_run(
            d, spec, callback, progress=self.config.progress, eval_on_host=self.config.eval_on_host
        )

    def _train_estimate(self, m: Method) -> float:
        return train_estimate(self.config, m, self.state["stages"])

    def _drop_unread_critics(self, method: str) -> None:
        drop_unread_critics(self.run_dir(method), method, self.mdir, self.log)

    def independent_runs(self) -> list[Method]:
        """The training runs that wait for no other stage: every population and STA (of
        --train-only's family only, with it), in the order they train one after another."""
        pops = [m for m in methods_of(self.config.algos) if not m.test_only]
        sta = methods_of(self.config.algos)[-1]
        return [m for m in [*pops, sta] if self.config.train_only in (None, m.family)]

    def _train_one_after_another(self, methods: Sequence[Method]) -> None:
        for m in methods:
            done = is_finished(self.run_dir(m.name))
            run = functools.partial(self._train, m, source_of(self.config, m))
            self._stage(f"train:{m.name}", self._train_estimate(m), done, run)
            self._drop_unread_critics(m.name)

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
        jobs = self.config.jobs
        with self.executor(min(jobs, max(1, len(todo)))) as pool:
            while todo or running:
                while todo and stop is None and len(running) < jobs:
                    try:
                        self.clock.check(f"train:{todo[0].name}", self._train_estimate(todo[0]))
                    except BudgetReached as e:
                        stop = e
                        break
                    m = todo.pop(0)
                    others = ", ".join(r.name for r, _ in running.values())
                    self.log(f"train:{m.name}: running" + (f" beside {others}" if others else ""))
                    running[pool.submit(train_job, self._job(m, cache))] = (m, time.monotonic())
                if not running:
                    break
                finished, _ = concurrent.futures.wait(
                    running, return_when=concurrent.futures.FIRST_COMPLETED
                )
                for f in finished:
                    stop = self._job_ended(f, *running.pop(f), stop)
        if stop is not None:
            raise stop

    def _job(self, m: Method, cache: str | None) -> dict[str, Any]:
        """`train_job`'s job for method `m`: picklable values, for a process of its own."""
        budget = self.config.budget_s
        return {
            "name": f"train:{m.name}",
            "run_dir": str(self.run_dir(m.name)),
            "spec": run_spec(self.config, m, source_of(self.config, m), self.log),
            "eval_on_host": self.config.eval_on_host,
            "budget_s": None if budget is None else budget - self.clock.elapsed(),
            "checkpoint_s": self.clock.checkpoint_s,
            "compile_cache": cache,
            "report_s": 60.0 if self.config.progress else math.inf,
        }

    def _job_ended(
        self,
        f: concurrent.futures.Future[str],
        m: Method,
        t0: float,
        stop: BaseException | None,
    ) -> BaseException | None:
        """Record the job of `m` that ended (started at `t0`); returns what stops the runs
        now: `stop` as it was, a budget stop, or this job's error (the first error outranks a
        budget stop)."""
        name = f"train:{m.name}"
        rec = self._record(name)
        rec["wall_s"] = float(rec.get("wall_s", 0.0)) + time.monotonic() - t0
        try:
            status = f.result()
        except BaseException as e:
            status = f"error ({type(e).__name__}: {e})"
            if stop is None or isinstance(stop, BudgetReached):
                stop = e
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
        return stop

    # ---------------------------------------------------------------- relay matrix, naive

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

    def naive_state_files(self) -> list[Path]:
        """The state files matrix/ holds for the SAC strangers (not flagged ones first), N_a of
        them: the naive method's pretrained agents."""
        from relayjax import relay, relay_matrix

        env, agents = relay_matrix.load_agents([self.run_dir("sac")])
        files = [relay_matrix.states_path(self.mdir, a, env, self.protocol) for a in agents]
        files = sorted(f for f in files if f.is_file())
        if not files:
            raise FileNotFoundError(f"no SAC state files in {self.mdir / 'states'}; run matrix")
        good = [f for f in files if not relay.load_states(f, env).flagged]
        ranked = good + [f for f in files if f not in good]
        n_a = self.config.naive_agents
        if n_a and n_a > len(ranked):
            self.log(f"note: --naive-agents {n_a}, but {len(ranked)} SAC strangers")
        return ranked[: min(n_a or len(ranked), len(ranked))]

    def _train_naive(self) -> Path:
        files = self.naive_state_files()
        self.log(f"naive method: N_a = {len(files)} SAC strangers' state files")
        return self._train(NAIVE, SourceSpec(init_states=tuple(str(f) for f in files)))

    # ---------------------------------------------------------------- ordinary, analyses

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

    def _fingerprint(self) -> str:
        names = sorted(p.name for p in (self.mdir / "pairs").glob("*.npz"))
        names += sorted(p.name for p in (self.mdir / "states").glob("*.npz"))
        return hashlib.sha256("\n".join(names).encode()).hexdigest()[:16]

    def _analysis_done(self, name: str, output: Path) -> bool:
        rec = self.state["stages"].get(name, {})
        return output.exists() and rec.get("fingerprint") == self._fingerprint()

    def _optional(self, name: str, fn: Callable[[], list[Path] | None]) -> None:
        """Run analysis `name`; a missing dependency or too few states is recorded for study.md
        and logged, not raised. `fn` returns its figures, if any."""
        rec = self.state["stages"].setdefault(name, {})
        rec["fingerprint"] = self._fingerprint()
        try:
            figures = fn()
            rec["error"] = None
            if figures is not None:
                rec["figures"] = [str(p.relative_to(self.out)) for p in figures]
        except (ImportError, ValueError, FileNotFoundError) as e:
            rec["error"] = f"{type(e).__name__}: {' '.join(str(e).split())}"
            self.log(f"{name} skipped: {rec['error']}")

    def _q_detection(self) -> None:
        from relayjax.analysis import q_detection as qd

        def detect() -> None:
            # SAC test agents, as the paper's Table 2: each is a stranger too, so its own states
            # are in matrix/ already and nothing is generated
            res = qd.detect_from_matrix(
                self.mdir, test_groups=["sac"], max_batch=self.config.max_batch
            )
            res.write(self.out / "q_detection")

        self._optional("q_detection", detect)

    def _tsne(self) -> None:
        runs = self.runs()
        self._optional(
            "tsne", lambda: tsne_from_matrix(self.mdir, self.out / "tsne", self.protocol, runs)
        )

    # ---------------------------------------------------------------- the pipeline

    def run(self) -> StudyResult:
        """Every stage whose output is missing, then study.md and the bundle; a budget stop
        ends the call with exit code 3 and a partial study.md, a crash still packs the bundle."""
        t_call = time.time()
        self._load_state()
        call = self._begin_call(t_call)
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

    def _begin_call(self, t_call: float) -> dict[str, Any]:
        """This call's record in study.json (its device, command, start) and the settings."""
        import jax

        cfg = self.config
        if cfg.jobs > 1:
            # each of the --jobs processes would otherwise take 75% of the GPU's memory at start
            # (children inherit the environment; this process's own backend starts just below)
            pre = os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
            if pre.lower() not in ("false", "0"):
                self.log(
                    f"warning: XLA_PYTHON_CLIENT_PREALLOCATE={pre} with --jobs {cfg.jobs}: "
                    "each process takes its share of the GPU's memory up front"
                )
        call = {
            "command": cfg.command,
            "started": time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(t_call)),
            "device": jax.devices()[0].device_kind,
            "backend": jax.default_backend(),
        }
        self.state["calls"].append(call)
        self.state["settings"] = {
            "env": cfg.env,
            "preset": cfg.preset,
            "presets": cfg.presets,
            "seeds": cfg.seeds,
            "algos": list(cfg.algos),
            "steps": cfg.steps,
            "overrides": cfg.overrides,
            "protocol": self.protocol.to_dict(),
            "keep_bad_strangers": self.keep_bad,
        }
        return call

    def _write_bundle(self) -> None:
        """--bundle: pack the study directory, within the bundle's limits."""
        if self.config.bundle is not None:
            limits = dataclasses.asdict(self.config.bundle_limits)
            cache = compile_cache.current_dir()
            write_bundle(self.out, self.config.bundle, self.log, cache=cache, **limits)

    def _pipeline(self) -> None:
        first = self.independent_runs()
        if self.config.jobs > 1:
            self._train_side_by_side(first)
        else:
            self._train_one_after_another(first)
        if self.config.train_only is not None:
            only = self.config.train_only
            self.log(f"--train-only {only}: its runs are trained; rerun without it")
            return
        self._matrix_and_naive()
        est = STAGE_ESTIMATE_S["analysis"]
        if self.config.ordinary_episodes:
            self._stage("ordinary", est, self._ordinary_current(), self._ordinary)
        for name, fn in (("q_detection", self._q_detection), ("tsne", self._tsne)):
            if name == "tsne" and not self.config.tsne:
                continue
            self._stage(name, est, self._analysis_done(name, self.out / name), fn)

    def _matrix_and_naive(self) -> None:
        """The relay matrix of the populations (strangers and test agents) and STA; the naive
        method, trained from the matrix's SAC state files; the matrix again with it."""
        strangers = [m.name for m in methods_of(self.config.algos) if not m.test_only]
        naive_done = is_finished(self.run_dir("naive"))
        # once the naive method is trained (from this stage's state files), matrix:naive
        # below covers everything this call would do
        done = naive_done or self._matrix_current(strangers, ["sta"])
        estimate = self._matrix_estimate(strangers)
        self._stage("matrix", estimate, done, lambda: self._relay(strangers, ["sta"]))
        self._stage("train:naive", self._train_estimate(NAIVE), naive_done, self._train_naive)
        self._drop_unread_critics("naive")
        both = ["sta", "naive"]
        done = self._matrix_current(strangers, both)
        estimate = STAGE_ESTIMATE_S["matrix"]
        self._stage("matrix:naive", estimate, done, lambda: self._relay(strangers, both))

    # ---------------------------------------------------------------- report

    def report(self, final: bool = True) -> tuple[Path, dict[str, Any] | None]:
        """Write study.md (and table4.*, agents.*) from what exists; returns study.md and the
        claims. `final`: the study is complete."""
        t = time.monotonic()
        has_matrix = (self.mdir / "pairs.csv").is_file()
        evaluation = self._ordinary_summary() if has_matrix and self._ordinary_current() else None
        path, claims = write_report(self.config, self.state, self.runs(), evaluation, final)
        rec = self.state["stages"].setdefault("report", {"wall_s": 0.0})
        rec["wall_s"] = float(rec.get("wall_s", 0.0)) + time.monotonic() - t
        rec["done"] = final
        self._save_state()
        return path, claims
