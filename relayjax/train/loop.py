"""The training loop: `train_spec` starts the run of a `RunSpec` (`train`: of a request, through
`make_spec`), `resume` continues one from its newest intact checkpoint, and both play it to the
end, as `Runtime` says, in named steps (a chunk, an evaluation, a checkpoint) over two small
objects: `_Setup`, what the loop works with, and `_Progress`, what it has done so far and
checkpoints."""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from relayjax import checkpoint, host_eval, nonfinite, outputs
from relayjax.relay_probe import RelayProbe
from relayjax.train.buffers import (
    BUFFERS_DIR,
    LEAN_ENVS,
    buffers_payload,
    checkpoint_payload,
    replay_bytes,
    replay_in_checkpoints,
)
from relayjax.train.export import export_run, is_finished
from relayjax.train.guard import nonfinite_seeds, stop_message
from relayjax.train.logs import MetricsLogger, chunk_rows, plot_learning_curve
from relayjax.train.population import Population, build_population, host_eval_program
from relayjax.train.restore import restore_checkpoint
from relayjax.train.spec import (
    RUN_FILE,
    RunSpec,
    default_run_dir,
    load_spec,
    make_spec,
    resumed_spec,
    save_spec,
)

Callback = Callable[[dict[str, Any]], None]


class StopTraining(Exception):
    """Raised by a `train` / `resume` callback to stop the run where it is: the chunk just
    played is checkpointed first and the exception goes on up, so a resume continues from
    that chunk and loses nothing (the study's budget stop). Any other exception in a callback
    stops the run like a crash: a resume goes back to the last periodic checkpoint."""


@dataclasses.dataclass(frozen=True)
class Runtime:
    """How a run is played, as opposed to what it is (`RunSpec`): not in run.json.

    callback(info): called after every chunk with chunk, env_steps [N] and rows (per-seed
    metrics); for live plots in notebooks. `StopTraining` raised in it stops the run after a
    checkpoint of that chunk; any other exception stops it like a crash.
    eval_on_host: play the training's evaluations on the host CPU beside the accelerator's
    training (`relayjax.host_eval`; off by default: slower than the card on the hosts timed).
    relay_probe: also measure relay failure from its states at each evaluation
    (relayjax.relay_probe; `train --relay-states`).
    """

    progress: bool = True
    tensorboard: bool = True
    callback: Callback | None = None
    eval_on_host: bool = False
    relay_probe: RelayProbe | None = None


# --------------------------------------------------------------------------------------------
# Entry points


def train(
    env_name: str = "hopper",
    algo: str = "sac",
    seeds: int = 1,
    steps: int | None = None,
    out: str | os.PathLike | None = None,
    **kwargs: Any,
) -> Path:
    """Train `seeds` agents of `algo` on `env_name` for `steps` env steps each; returns the run
    directory (see `relayjax.train` for what it holds): `make_spec` and then `train_spec`.
    The keyword arguments are `make_spec`'s (preset, overrides, source_args, seed, evals,
    eval_episodes, eval_steps, checkpoint_minutes, checkpoint_replay, on_nonfinite) and
    `Runtime`'s (progress, tensorboard, callback, eval_on_host, relay_probe)."""
    played = {f.name for f in dataclasses.fields(Runtime)}
    runtime = {k: kwargs.pop(k) for k in list(kwargs) if k in played}
    return train_spec(make_spec(env_name, algo, seeds, steps, **kwargs), out, **runtime)


def train_spec(spec: RunSpec, out: str | os.PathLike | None = None, **runtime: Any) -> Path:
    """Train the run `spec` (from `make_spec`) into `out` (default: `default_run_dir`), which
    must not hold a run yet; returns the run directory. `runtime`: `Runtime`'s fields."""
    return _train(spec, out, Runtime(**runtime))


def _train(spec: RunSpec, out: str | os.PathLike | None, runtime: Runtime) -> Path:
    run_dir = Path(out) if out is not None else default_run_dir(spec)
    if (run_dir / RUN_FILE).exists():
        raise FileExistsError(
            f"{run_dir} already holds a run; continue it with --resume {run_dir} "
            "or choose another --out"
        )
    outputs.check_writable(run_dir)
    pop = build_population(spec)  # the reset source may still reject its options here
    run_dir.mkdir(parents=True, exist_ok=True)
    save_spec(run_dir, spec)
    return _run(run_dir, spec, pop, False, runtime)


def resume(
    run_dir: str | os.PathLike,
    steps: int | None = None,
    *,
    checkpoint_minutes: float | None = None,
    evals: int | None = None,
    on_nonfinite: str | None = None,
    **runtime: Any,
) -> Path:
    """Continue the run in `run_dir` from its newest intact checkpoint (to `steps`, default its
    own, never fewer than it has done; saving every `checkpoint_minutes` from now on, default
    its own: a caller that stops the run for a deadline must know when the next checkpoint
    falls due; `evals` evaluations over the whole run; `on_nonfinite` from now on). run.json
    takes the changes only once the checkpoint has restored and they are checked. `runtime`:
    `Runtime`'s fields."""
    run_dir = Path(run_dir)
    spec = resumed_spec(load_spec(run_dir), steps, checkpoint_minutes, evals, on_nonfinite)
    pop = build_population(spec)
    return _run(run_dir, spec, pop, True, Runtime(**runtime))


def train_once(
    run_dir: Path, spec: RunSpec, train_fn: Callable[..., Any] | None = None, **runtime: Any
) -> Path:
    """Train the run `spec` into run_dir unless it already holds a finished run; resume a
    started one (with its own settings, `spec`'s checkpoint interval from now on). train_fn:
    `train_spec` (default) or a stand-in with its signature (tests), which never resumes.
    `runtime`: `Runtime`'s fields."""
    if is_finished(run_dir):
        return run_dir
    if train_fn is None and (run_dir / RUN_FILE).is_file():
        minutes = spec.checkpoint_minutes
        return Path(resume(run_dir, checkpoint_minutes=minutes, **runtime))
    return Path((train_fn or train_spec)(spec, run_dir, **runtime))


# --------------------------------------------------------------------------------------------
# Notes at the start


def _note_start(spec: RunSpec, progress: bool) -> None:
    if not progress:
        return
    if spec.preset == "default" and jax.default_backend() == "cpu":
        print(
            "note: the 'default' preset is sized for a GPU; on a CPU try --preset cpu",
            file=sys.stderr,
        )
    print(
        f"{spec.algo} on {spec.env}, {spec.seeds} seed(s): tracing and compiling (minutes on a "
        "CPU the first time; the compile cache makes reruns faster)",
        file=sys.stderr,
        flush=True,
    )


def _note_lean_checkpoints(spec: RunSpec, nbytes: int, save_local: bool) -> None:
    where = (
        f"; they are kept beside them in {BUFFERS_DIR}/, so a resume on this machine goes "
        "on with them, and one elsewhere starts with empty buffers"
        if save_local
        else "; a resumed run starts with empty buffers"
    )
    print(
        f"note: checkpoints leave out the replay buffers (and STA's pools; "
        f"{nbytes / 2**30:.1f} GiB for {spec.seeds} seeds){where}, refills them before updating "
        "again, and is no longer identical to an uninterrupted run (--checkpoint-replay "
        "always keeps them)",
        file=sys.stderr,
    )


# --------------------------------------------------------------------------------------------
# The run loop


@dataclasses.dataclass(frozen=True)
class _Setup:
    """What one run loop works with, fixed once it starts."""

    run_dir: Path
    spec: RunSpec
    pop: Population
    runtime: Runtime
    save_replay: bool  # checkpoints hold the buffers (replay, STA's pool)
    ckpt: checkpoint.TrainCheckpointer
    bufs: checkpoint.TrainCheckpointer | None  # --checkpoint-replay local's buffers
    logger: MetricsLogger
    wall_before: float  # seconds the run trained before this process (a resumed run's)
    t_start: float  # time.time() when this process's loop started

    @property
    def seeds(self) -> list[int]:
        return [self.spec.seed + i for i in range(self.spec.seeds)]

    @property
    def eval_every(self) -> float:
        """Env steps per seed between evaluations."""
        return self.spec.steps / self.spec.evals if self.spec.evals else math.inf

    @property
    def lean_envs(self) -> bool:
        """Checkpoints keep the envs lean (`resets.lean`): exact on JAX physics only."""
        return self.pop.env.physics == "jax"

    def wall_s(self) -> float:
        """Seconds of training of the whole run so far (across resumes)."""
        return self.wall_before + time.time() - self.t_start


@dataclasses.dataclass
class _Progress:
    """What the loop has done so far, changed by its steps; a checkpoint saves it."""

    state: Any  # the population's training state
    steps_now: np.ndarray  # [N] env steps per seed
    chunks: int  # chunks trained
    evals_done: int  # evaluations whose results are logged
    # ... and one still playing on the host: a checkpoint waits for it, so a run stopped
    # before its next checkpoint plays it again on resume, on the same starts
    evals_started: int
    last_eval: dict[str, list[float]]  # metric -> [N], of the newest evaluation logged
    dropped: dict[str, str]  # seed -> why (on_nonfinite drop)
    # env steps at which this run went on with empty buffers: its agents learnt from a
    # refilled replay (and pool), unlike an uninterrupted run's; exported with the policies
    buffers_lost: list[int]
    lost_now: bool  # resumed without its buffers, the next chunk's rows not yet marked
    evaluator: host_eval.HostEval | None  # evaluations on the host CPU (--eval-on-host)
    t_ckpt: float  # time.time() of the last checkpoint (or of the start)
    recent: list[float | None]  # [N] the newest training return of each seed


def _run(run_dir: Path, spec: RunSpec, pop: Population, resuming: bool, runtime: Runtime) -> Path:
    """Play the run from its start (or, `resuming`, its newest checkpoint) to `spec.steps`,
    then export its policies and plot its learning curve."""
    _note_start(spec, runtime.progress)
    abstract = jax.eval_shape(pop.init, pop.keys)
    rb = replay_bytes(abstract)
    save_replay = replay_in_checkpoints(spec.checkpoint_replay, rb)
    # local: the buffers also go beside each checkpoint, in BUFFERS_DIR, which bundles leave
    # out: a resume on this machine continues with them, one elsewhere refills them
    save_local = bool(rb) and spec.checkpoint_replay == "local"
    if rb and not save_replay and runtime.progress:
        _note_lean_checkpoints(spec, rb, save_local)
    ckpt = checkpoint.TrainCheckpointer(run_dir / "checkpoints", keep=2)
    bufs = checkpoint.TrainCheckpointer(run_dir / BUFFERS_DIR, keep=1) if save_local else None
    restored = resuming and ckpt.latest_step() is not None
    if restored:
        state, info, buffers_back = restore_checkpoint(
            run_dir, spec, pop, abstract, save_replay, ckpt, bufs, runtime.progress
        )
    else:
        if resuming and runtime.progress:
            print(f"note: no checkpoint in {run_dir} yet; starting from scratch", file=sys.stderr)
        state, info, buffers_back = pop.init(pop.keys), {}, False
    if resuming:  # the flags the resume applies, now that they are checked
        save_spec(run_dir, spec)
    lost = bool(restored and rb and not save_replay and not buffers_back)
    # a resumed run drops the log rows written after its checkpoint (all of them if none)
    purge = (int(info.get("chunks", 0)) if restored else -1) if resuming else None
    seeds = [spec.seed + i for i in range(spec.seeds)]
    logger = MetricsLogger(run_dir, seeds, runtime.tensorboard, purge_after=purge)
    wall_before = float(info.get("wall_s", 0.0))
    setup = _Setup(
        run_dir, spec, pop, runtime, save_replay, ckpt, bufs, logger, wall_before, time.time()
    )
    prog = _progress_from(setup, info, state, lost)
    _play(setup, prog)
    export_run(
        run_dir,
        spec,
        pop,
        prog.state,
        prog.steps_now,
        prog.last_eval,
        prog.dropped,
        prog.buffers_lost,
    )
    plot_learning_curve(run_dir)
    return run_dir


def _progress_from(setup: _Setup, info: dict[str, Any], state: Any, lost: bool) -> _Progress:
    """The loop's progress at its start, from a checkpoint's `info` ({} for a fresh run) and
    its `state`; `lost`: resumed without the buffers the run had."""
    spec, runtime = setup.spec, setup.runtime
    buffers_lost = [int(x) for x in info.get("buffers_lost", [])]
    if lost:
        buffers_lost.append(int(min(info.get("env_steps", [0]))))
        if runtime.progress:
            print(
                f"note: resumed at {buffers_lost[-1]:,} env steps WITHOUT the buffers; the run's "
                "policies record it (meta buffers_lost)",
                file=sys.stderr,
            )
    evals_done = int(info.get("evals_done", 0))
    on_host = runtime.eval_on_host and spec.evals
    host = host_eval.host_device() if on_host else None
    if on_host and host is None and runtime.progress:
        print("note: no CPU backend here; evaluations play on the device", file=sys.stderr)
    return _Progress(
        state=state,
        steps_now=np.asarray(setup.pop.env_steps(state)),
        chunks=int(info.get("chunks", 0)),
        evals_done=evals_done,
        evals_started=evals_done,
        last_eval=info.get("last_eval", {}),
        dropped=dict(info.get("dropped", {})),
        buffers_lost=buffers_lost,
        lost_now=lost,
        evaluator=host_eval.HostEval(host) if host is not None else None,
        t_ckpt=setup.t_start,
        recent=[None] * spec.seeds,
    )


def _play(setup: _Setup, prog: _Progress) -> None:
    """The evaluation before training (unless done), then chunks until every seed has
    `spec.steps` env steps, ending on a checkpoint; closes the loop's files and threads."""
    from tqdm.auto import tqdm

    spec = setup.spec
    if spec.evals and prog.evals_started == 0:
        _evaluate(setup, prog, None)
    bar = tqdm(
        total=spec.steps,
        initial=min(int(prog.steps_now.min()), spec.steps),
        unit="step",
        unit_scale=True,
        dynamic_ncols=True,
        disable=not setup.runtime.progress,
        desc=f"{spec.algo} {spec.env} x{spec.seeds}",
    )
    try:
        while int(prog.steps_now.min()) < spec.steps:
            _chunk_step(setup, prog, bar)
        if setup.ckpt.latest_step() != prog.chunks:
            _save(setup, prog)  # a finished run always ends on a checkpoint
    finally:
        if prog.evaluator is not None:  # a stopped run does not wait (a resume plays it again)
            prog.evaluator.close(wait=False)
        bar.close()
        setup.logger.close()
        setup.ckpt.close()
        if setup.bufs is not None:
            setup.bufs.close()


def _chunk_step(setup: _Setup, prog: _Progress, bar: Any) -> None:
    """One chunk: train it, check it is finite, evaluate when one is due, log it, show it, call
    the callback and checkpoint when one is due."""
    spec, pop = setup.spec, setup.pop
    prog.state, metrics = pop.chunk(prog.state)
    metrics = jax.device_get(metrics)
    prog.chunks += 1
    before = int(prog.steps_now.min())
    prog.steps_now = np.asarray(pop.env_steps(prog.state))
    rows = _rows(setup, prog, metrics)
    _check_finite(setup, prog, rows)
    done = int(prog.steps_now.min()) >= spec.steps
    if spec.evals and (done or prog.steps_now.min() >= prog.evals_started * setup.eval_every):
        _evaluate(setup, prog, rows, final=done)
    setup.logger.write(rows)
    _log_host_eval(setup, prog, wait=False)
    known = [x for x in prog.recent if x is not None]
    bar.update(min(int(prog.steps_now.min()), spec.steps) - before)
    postfix = {"ret": f"{np.mean(known):.1f}" if known else "-"}
    if prog.last_eval:
        postfix["eval"] = f"{np.mean(prog.last_eval['eval_return']):.1f}"
    bar.set_postfix(postfix, refresh=False)
    callback = setup.runtime.callback
    if callback is not None:
        try:
            callback({"chunk": prog.chunks, "env_steps": prog.steps_now, "rows": rows})
        except StopTraining:
            if done:  # only the export is left, which is quick: finish rather than stop
                print(
                    f"note: a stop came after the last chunk ({prog.chunks}); the run finishes",
                    file=sys.stderr,
                )
            else:
                if setup.ckpt.latest_step() != prog.chunks:
                    _save(setup, prog)
                raise
    if done or time.time() - prog.t_ckpt >= 60.0 * spec.checkpoint_minutes:
        # local buffers (GBs, 10-25 s a save on a GPU host) only where the run stops or ends:
        # a periodic checkpoint is there for a kill, and a kill of the machine takes them too
        _save(setup, prog, buffers=done)


def _rows(setup: _Setup, prog: _Progress, metrics: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """The chunk's log rows, one per seed, stamped with its step, chunk and wall time."""
    rows = chunk_rows(metrics, setup.seeds)
    if prog.lost_now:  # the first chunk after a resume without buffers says so
        for r in rows:
            r["resumed_without_buffers"] = True
        prog.lost_now = False
    for i, r in enumerate(rows):
        r["step"], r["chunk"] = int(prog.steps_now[i]), prog.chunks
        r["wall_s"] = setup.wall_s()
        if r.get("return") is not None:
            prog.recent[i] = r["return"]
    return rows


def _check_finite(setup: _Setup, prog: _Progress, rows: list[dict[str, Any]]) -> None:
    """Mark the chunk's non-finite values in `rows`; stop the run (NonFiniteError) on a seed
    gone non-finite, or drop it (--on-nonfinite drop) while others are left."""
    spec = setup.spec
    broken = nonfinite_seeds(rows, jax.device_get(setup.pop.finite(prog.state)), prog.dropped)
    if broken and (spec.on_nonfinite == "stop" or len(prog.dropped) + len(broken) == spec.seeds):
        setup.logger.write(rows)  # the chunk's marked rows; its state is not checkpointed
        raise nonfinite.NonFiniteError(stop_message(setup.run_dir, spec, setup.ckpt, broken))
    for seed_, why in broken.items():
        prog.dropped[str(seed_)] = why
        print(f"warning: {why}; dropped, the other seeds go on", file=sys.stderr)


# --------------------------------------------------------------------------------------------
# Evaluations and checkpoints


def _seed_rows(setup: _Setup, prog: _Progress, steps: Any, values: dict[str, list]) -> list[dict]:
    """Rows of their own for an evaluation: seed i's at env step `steps[i]`, logged in the
    current chunk (the one a resume's purge of rows after its checkpoint goes by)."""
    here = {"chunk": prog.chunks}
    return [
        {"seed": s, "step": int(steps[i])} | here | {k: v[i] for k, v in values.items()}
        for i, s in enumerate(setup.seeds)
    ]


def _log_host_eval(setup: _Setup, prog: _Progress, wait: bool) -> None:
    """Log the on-host evaluation that has finished (or, with `wait`, is in flight). One
    that fails turns the run's evaluations back onto the device, from the next chunk on."""
    try:
        got = prog.evaluator.collect(wait) if prog.evaluator is not None else None
    except Exception as e:
        print(
            f"note: an evaluation on the host failed ({type(e).__name__}: {e}); "
            "evaluating on the device from now on",
            file=sys.stderr,
        )
        prog.evaluator.close(wait=False)
        prog.evaluator, prog.evals_started = None, prog.evals_done  # played again, on the device
        return
    if got is None:
        return
    ev, tag = got
    prog.last_eval = {k: [float(x) for x in v] for k, v in ev.items()}
    prog.evals_done += 1
    # at the step its parameters are from (a purged one is not in that checkpoint's count)
    setup.logger.write(_seed_rows(setup, prog, tag["steps"], prog.last_eval))


def _relay_now(setup: _Setup, prog: _Progress) -> dict[str, list[float]]:
    """Relay failure on the --relay-states (relayjax.relay_probe), none without them."""
    probe = setup.runtime.relay_probe
    if probe is None:
        return {}
    return probe.measure(setup.pop.env, *setup.pop.eval_inputs(prog.state))


def _evaluate(
    setup: _Setup, prog: _Progress, step_rows: list[dict[str, Any]] | None, final: bool = False
) -> None:
    """Evaluate the current policies: on the host, logged later, unless `final` (the one the
    export and summary.json report plays here, on the device, and is waited for). Its results
    go into the chunk's `step_rows`, or rows of their own (None: the one before training)."""
    if prog.evaluator is not None:
        _log_host_eval(setup, prog, wait=True)  # one in flight at a time
    pop = setup.pop
    keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(pop.eval_keys, prog.evals_started)
    prog.evals_started += 1
    if prog.evaluator is not None and not final:  # its own rows once played (_log_host_eval)
        _submit_host_eval(setup, prog, keys)
        return
    ev = jax.device_get(pop.evaluate(prog.state, keys)) | _relay_now(setup, prog)
    prog.last_eval = {k: [float(x) for x in v] for k, v in ev.items()}
    prog.evals_done += 1
    if step_rows is None:  # the evaluation before training: rows of its own
        setup.logger.write(_seed_rows(setup, prog, prog.steps_now, prog.last_eval))
        return
    for i, r in enumerate(step_rows):
        r.update({k: v[i] for k, v in prog.last_eval.items()})


def _submit_host_eval(setup: _Setup, prog: _Progress, keys: jax.Array) -> None:
    """Start the evaluation on the host; the relay probe, if any, is measured here, on the
    device, and logged in rows of its own."""
    pop, spec, evaluator = setup.pop, setup.spec, prog.evaluator
    if setup.runtime.relay_probe is not None:
        setup.logger.write(_seed_rows(setup, prog, prog.steps_now, _relay_now(setup, prog)))
    arch, params, norm = pop.eval_inputs(prog.state)
    program = host_eval_program(
        evaluator.device, pop.env, arch, spec.eval_episodes, spec.eval_steps
    )
    tag = {"steps": [int(x) for x in prog.steps_now]}
    evaluator.submit(program, params, norm, keys, tag)


def _save(setup: _Setup, prog: _Progress, buffers: bool = True) -> None:
    """Checkpoint the progress (and, with --checkpoint-replay local and `buffers`, the buffers
    beside it)."""
    # an evaluation still playing is logged first: a checkpoint holds all it has started
    _log_host_eval(setup, prog, wait=True)
    payload = checkpoint_payload(prog.state, setup.save_replay, setup.lean_envs)
    # the buffers first: a kill between the two leaves a checkpoint whose token they lack
    bufs, chunks = setup.bufs if buffers else None, prog.chunks
    token = uuid.uuid4().hex if bufs is not None else None
    if bufs is not None:
        bufs.save(chunks, buffers_payload(prog.state), {"chunks": chunks, "token": token})
    setup.ckpt.save(
        chunks,
        payload,
        {
            "buffers_token": token,
            LEAN_ENVS: setup.lean_envs,
            "chunks": chunks,
            "env_steps": [int(x) for x in prog.steps_now],
            "evals_done": prog.evals_done,
            "wall_s": setup.wall_s(),
            "replay_saved": setup.save_replay,
            "buffers_lost": prog.buffers_lost,
            "last_eval": prog.last_eval,
            "dropped": prog.dropped,
        },
    )
    prog.t_ckpt = time.time()
