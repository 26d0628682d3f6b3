"""`python -m relayjax.train`: train a population of agents (one jitted program over seeds).

    python -m relayjax.train --env hopper --algo sac --seeds 8
    python -m relayjax.train --env inverted_pendulum --algo td3 --preset cpu --out runs/pend
    python -m relayjax.train --resume runs/pend            # continue a killed run exactly

Generic over algorithms: everything algorithm-specific sits behind `relayjax.agents.get_agent`
(init / train_chunk / env_steps / export), and everything about where episodes restart behind
`relayjax.sources` (`add_source_args` / `build_source`). `--seeds N` vmaps init and train_chunk
over a leading seed axis, so N agents (own keys, params, buffers, envs) train in one program;
on several devices the seed axis is sharded over them when they divide N (relayjax.sharding).

A run directory holds
  run.json             what was asked for (env, algo, preset, resolved config, seeds, ...)
  metrics.jsonl        one row per seed per chunk: training stats, losses, evaluations (with
                       --eval-on-host on they play on the host CPU beside the training and
                       come as rows of their own, at the step their parameters are from:
                       relayjax.host_eval)
  tb/seed_<s>/         TensorBoard event files, one directory per seed
  checkpoints/         orbax checkpoints of the whole population state (every few minutes)
  policies/*.policy    one exported policy per seed (relayjax.checkpoint.load_policy)
  learning_curve.png   training and evaluation return per seed
  summary.json         final evaluation per seed and the policy paths

The Python entry points are `train(...)` and `resume(...)`, both returning the run directory.
"""

from __future__ import annotations

import argparse
import ast
import copy
import dataclasses
import functools
import json
import math
import os
import statistics
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import (
    checkpoint,
    compile_cache,
    host_eval,
    nonfinite,
    outputs,
    replay,
    rollout,
    sharding,
    sta,
)
from relayjax.agents import ALGOS, get_agent
from relayjax.agents.base import PRESETS, check_preset, env_sizes, replace_config, start_envs
from relayjax.envs import ENV_NAMES, EPISODE_LENGTH, Env, make_env
from relayjax.relay_probe import RelayProbe
from relayjax.sources import add_source_args, build_source

RUN_FILE = "run.json"
METRICS_FILE = "metrics.jsonl"
SMALL_PRESETS = ("cpu", "tiny")
REPLAY_MODES = ("auto", "always", "never", "local")
BUFFERS_DIR = "buffers"  # beside checkpoints/: --checkpoint-replay local's buffers (this machine)
REPLAY_AUTO_LIMIT = 4 << 30  # bytes of replay (all seeds) that 'auto' still puts in checkpoints
_EVAL_TAG = 0x5EED  # folded into each seed's key for evaluation keys, apart from training keys


class StopTraining(Exception):
    """Raised by a `train` / `resume` callback to stop the run where it is: the chunk just
    played is checkpointed first and the exception goes on up, so a resume continues from
    that chunk and loses nothing (the study's budget stop). Any other exception in a callback
    stops the run like a crash: a resume goes back to the last periodic checkpoint."""


# --------------------------------------------------------------------------------------------
# What a run is


@dataclasses.dataclass
class RunSpec:
    """Everything that determines a run; saved as run.json and reloaded by --resume."""

    env: str
    algo: str
    preset: str
    seeds: int
    seed: int  # seeds are seed, seed + 1, ..., seed + seeds - 1 (PRNGKey(seed + i))
    steps: int  # env steps per seed (rounded up to whole chunks)
    config: dict[str, Any]  # the agent's resolved config
    overrides: dict[str, Any]
    source_args: dict[str, Any]
    evals: int  # evaluations over the run besides the one before training; 0 = none
    eval_episodes: int
    eval_steps: int
    checkpoint_minutes: float
    checkpoint_replay: str
    on_nonfinite: str = "stop"  # a seed gone non-finite: stop the run, or drop it (nonfinite)


def _source_defaults() -> dict[str, Any]:
    p = argparse.ArgumentParser(add_help=False)
    add_source_args(p)
    return vars(p.parse_args([]))


def source_namespace(source_args: dict[str, Any] | argparse.Namespace | None) -> argparse.Namespace:
    """The namespace `build_source` expects, from a dict of reset-source flags (dest names)."""
    ns = _source_defaults()
    given = vars(source_args) if isinstance(source_args, argparse.Namespace) else source_args
    for k, v in (given or {}).items():
        if k not in ns:
            raise ValueError(f"unknown reset-source option {k!r}; allowed: {', '.join(sorted(ns))}")
        ns[k] = v
    return argparse.Namespace(**ns)


def is_finished(run_dir: str | os.PathLike) -> bool:
    """Whether `run_dir` holds a finished run: its summary and exported policies are written."""
    d = Path(run_dir)
    return (d / "summary.json").is_file() and any((d / "policies").glob("*.policy"))


def jsonable(x: Any) -> Any:
    """`x` with dict keys as strings, tuples as lists, numpy scalars as Python numbers and
    non-finite floats as None (json has no NaN)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def config_from_dict(agent: Any, d: dict[str, Any]) -> Any:
    """Rebuild an agent config from run.json (json lists back to tuples, so it stays hashable)."""
    fields = {f.name for f in dataclasses.fields(agent.config_cls)}
    bad = sorted(set(d) - fields)
    if bad:
        raise ValueError(f"run.json config has unknown fields {bad} for {agent.name}")
    return agent.config_cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def add_overrides_flag(parser: argparse.ArgumentParser, help_text: str) -> None:
    """The repeatable `--set KEY=VALUE` flag, collected in `args.overrides` for
    `parse_overrides`."""
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help_text
    )


def parse_overrides(cfg: Any, items: Sequence[str]) -> dict[str, Any]:
    """`KEY=VALUE` strings to typed config overrides, e.g. hidden=64,64 lr=3e-4 learn_alpha=false.

    Values are Python literals (ints, floats, tuples, True/False/None; true/false also work),
    coerced to the type of the field's current value.
    """
    fields = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        key, text = (s.strip() for s in item.split("=", 1))
        if key not in fields:
            raise ValueError(f"unknown config field {key!r}; allowed: {', '.join(sorted(fields))}")
        out[key] = _coerce(key, text, fields[key])
    return out


def _coerce(key: str, text: str, current: Any) -> Any:
    low = text.lower()
    if low in ("true", "false"):
        value: Any = low == "true"
    elif low == "none":
        value = None
    elif low in ("nan", "inf", "+inf", "-inf", "infinity", "-infinity"):
        value = float(low)  # (not Python literals; refused below for a finite field)
    else:
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{key} takes true/false, got {text!r}")
    elif isinstance(current, int) and not isinstance(current, bool):
        if isinstance(value, float) and value.is_integer():
            value = int(value)  # 1e6 for an int field
        if not isinstance(value, int) or isinstance(value, bool):
            raise ValueError(f"{key} takes an integer, got {text!r}")
    elif isinstance(current, float):
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ValueError(f"{key} takes a number, got {text!r}")
        value = float(value)
        if not math.isfinite(value) and math.isfinite(current):
            raise ValueError(f"{key} takes a finite number, got {text!r}")
    elif isinstance(current, tuple) or (current is None and isinstance(value, int | list | tuple)):
        value = (value,) if isinstance(value, int | float) else value
        kinds = {type(x) for x in current or ()} & {int, float, str}
        if not isinstance(value, list | tuple) or not all(
            isinstance(x, tuple(kinds) or (int, float)) and not isinstance(x, bool) for x in value
        ):
            want = "/".join(sorted(k.__name__ for k in kinds)) or "number"
            raise ValueError(f"{key} takes a comma-separated list of {want}s, got {text!r}")
        value = tuple(value)
    elif isinstance(current, str) and not isinstance(value, str):
        value = text
    return value


def make_spec(
    env_name: str,
    algo: str,
    seeds: int = 1,
    steps: int | None = None,
    preset: str = "default",
    overrides: dict[str, Any] | None = None,
    source_args: dict[str, Any] | argparse.Namespace | None = None,
    *,
    seed: int = 0,
    evals: int | None = None,
    eval_episodes: int | None = None,
    eval_steps: int | None = None,
    checkpoint_minutes: float = 5.0,
    checkpoint_replay: str = "auto",
    on_nonfinite: str = "stop",
) -> RunSpec:
    """Validate a request and resolve its config; raises ValueError naming the bad value."""
    if env_name not in ENV_NAMES:
        raise ValueError(f"unknown env {env_name!r}; choose one of {', '.join(ENV_NAMES)}")
    agent = get_agent(algo)
    check_preset(preset)
    cfg = replace_config(agent.default_config(env_name, preset), dict(overrides or {}))
    # An explicit --steps is the run's budget: schedules that read cfg.total_steps (PPO's LR
    # annealing, SA-PPO's eps ramp) must plan for it, unless total_steps was set on its own.
    has_total = "total_steps" in {f.name for f in dataclasses.fields(cfg)}
    if steps is not None and steps >= 1 and has_total and "total_steps" not in (overrides or {}):
        cfg = replace_config(cfg, {"total_steps": int(steps)})
    if hasattr(agent, "check"):
        cfg = agent.check(cfg)
    if seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {seeds}")
    if seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    steps = int(steps if steps is not None else getattr(cfg, "total_steps", 1_000_000))
    if steps < 1:
        raise ValueError(f"--steps must be >= 1, got {steps}")
    small = preset in SMALL_PRESETS
    evals = (4 if small else 10) if evals is None else int(evals)
    eval_episodes = (4 if small else 16) if eval_episodes is None else int(eval_episodes)
    if evals < 0:
        raise ValueError(f"--evals must be >= 0, got {evals}")
    if eval_episodes < 1:
        raise ValueError(f"--eval-episodes must be >= 1, got {eval_episodes}")
    eval_steps = int(eval_steps or EPISODE_LENGTH)
    if eval_steps < 1:
        raise ValueError(f"--eval-steps must be >= 1, got {eval_steps}")
    check_checkpoint_minutes(checkpoint_minutes)
    check_on_nonfinite(on_nonfinite)
    if checkpoint_replay not in REPLAY_MODES:
        raise ValueError(
            f"unknown --checkpoint-replay {checkpoint_replay!r}; choose one of "
            + ", ".join(REPLAY_MODES)
        )
    ns = source_namespace(source_args)
    return RunSpec(
        env=env_name,
        algo=algo,
        preset=preset,
        seeds=int(seeds),
        seed=int(seed),
        steps=steps,
        config=jsonable(dataclasses.asdict(cfg)),
        overrides=jsonable(dict(overrides or {})),
        source_args=jsonable(vars(ns)),
        evals=evals,
        eval_episodes=eval_episodes,
        eval_steps=eval_steps,
        checkpoint_minutes=float(checkpoint_minutes),
        checkpoint_replay=checkpoint_replay,
        on_nonfinite=on_nonfinite,
    )


def check_checkpoint_minutes(minutes: float) -> None:
    if not math.isfinite(minutes) or minutes < 0:
        raise ValueError(f"--checkpoint-minutes must be a finite number >= 0, got {minutes}")


def check_on_nonfinite(mode: str) -> None:
    if mode not in nonfinite.MODES:
        raise ValueError(f"--on-nonfinite {mode!r}; choose one of {', '.join(nonfinite.MODES)}")


def default_run_dir(spec: RunSpec) -> Path:
    # tag the directory with the reset-source options that differ from their defaults
    defaults = _source_defaults()
    tags = [k for k, v in spec.source_args.items() if v not in (None, False, defaults.get(k))]
    name = "-".join([spec.algo, *tags, time.strftime("%Y%m%d-%H%M%S")])
    return Path("runs") / spec.env / name


def load_spec(run_dir: str | os.PathLike) -> RunSpec:
    """The run.json of `run_dir`; ValueError naming the file and field where it is damaged."""
    path = Path(run_dir) / RUN_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no {RUN_FILE})")
    try:
        d = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid json ({e})") from None
    fields = {f.name: f for f in dataclasses.fields(RunSpec)}
    if not isinstance(d, dict):
        raise ValueError(f"{path}: not a json object")
    required = {k for k, f in fields.items() if f.default is dataclasses.MISSING}
    if set(d) - set(fields) or required - set(d):
        bad = sorted(set(d) - set(fields)) + sorted(required - set(d))
        raise ValueError(f"{path}: unknown or missing fields {bad}")
    types = {"int": int, "float": (int, float), "str": str}
    for k, v in d.items():
        want = types.get(str(fields[k].type))
        if want is not None and (not isinstance(v, want) or isinstance(v, bool)):
            raise ValueError(f"{path}: field {k!r} is {v!r}, not a {fields[k].type}")
        if str(fields[k].type).startswith("dict") and not isinstance(v, dict):
            raise ValueError(f"{path}: field {k!r} is {v!r}, not a json object")
    return RunSpec(**d)


# --------------------------------------------------------------------------------------------
# The compiled population


@dataclasses.dataclass(frozen=True)
class Population:
    """The jitted programs of one run: init, chunk, env_steps and evaluation, over N seeds."""

    agent: Any
    cfg: Any
    env: Env
    source: Any
    keys: jax.Array  # [N, 2] uint32: PRNGKey(seed + i)
    eval_keys: jax.Array  # [N, 2]
    sharding: Any  # of the state: the seed axis over devices, or the one device
    init: Callable[[jax.Array], Any]
    chunk: Callable[[Any], tuple[Any, dict[str, jax.Array]]]
    env_steps: Callable[[Any], jax.Array]
    evaluate: Callable[[Any, jax.Array], dict[str, jax.Array]]
    # state -> (policy architecture, params, normalizer): what `evaluate` plays
    eval_inputs: Callable[[Any], tuple[tuple, Any, Any]]
    # state -> {"policy" / "normalizer" / "critic": bool [N]}: whether each seed's are finite
    finite: Callable[[Any], dict[str, jax.Array]]


def build_population(spec: RunSpec) -> Population:
    """The programs of a run. Runs of the same env / algo / config / source / evaluation in one
    process share their jitted functions, so a second run (a notebook cell, a resume, a test)
    does not trace MJX again."""
    # the seed axis over all devices when they divide --seeds (else one device, with a note)
    shard = sharding.is_sharded(sharding.seed_sharding(spec.seeds))
    progs = _programs(
        spec.env,
        spec.algo,
        json.dumps(spec.config, sort_keys=True),
        json.dumps(spec.source_args, sort_keys=True),
        spec.eval_episodes,
        spec.eval_steps,
        shard,
    )
    seeds = [spec.seed + i for i in range(spec.seeds)]
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    eval_keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), _EVAL_TAG) for s in seeds])
    return dataclasses.replace(progs, keys=keys, eval_keys=eval_keys)


@functools.lru_cache(maxsize=8)
def _programs(
    env_name: str,
    algo: str,
    config_json: str,
    source_json: str,
    eval_episodes: int,
    eval_steps: int,
    shard: bool,
) -> Population:
    env = make_env(env_name)
    agent = get_agent(algo)
    cfg = config_from_dict(agent, json.loads(config_json))
    source = build_source(env, source_namespace(json.loads(source_json)))
    # An explicit sharding even on one device: the state is then always *committed* to it, from
    # init and from a checkpoint alike, and jit does not recompile the chunk after a resume.
    placement: Any = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    if shard:
        placement = sharding.leading_axis_sharding(sharding.mesh(sharding.SEED_AXIS))

    start = _start_program(env, *env_sizes(cfg), placement)
    init_rest = jax.jit(
        jax.vmap(lambda k, e: agent.init(cfg, env, source, k, env_state=e)),
        out_shardings=placement,
    )

    def init(keys: jax.Array) -> Any:
        return init_rest(keys, start(keys))

    def eval_inputs(state: Any) -> tuple[tuple, Any, Any]:
        # the export of a stacked state is the stack of the seeds' exports (it only selects)
        parts = agent.export(cfg, env, state)
        return checkpoint.arch_of(parts.meta), parts.params, parts.normalizer

    def evaluate(state: Any, keys: jax.Array) -> dict[str, jax.Array]:
        arch, params, normalizer = eval_inputs(state)
        return _eval_program(env, arch, eval_episodes, eval_steps)(params, normalizer, keys)

    none = jnp.zeros((0, 2), jnp.uint32)
    return Population(
        agent=agent,
        cfg=cfg,
        env=env,
        source=source,
        keys=none,
        eval_keys=none,
        sharding=placement,
        init=init,
        # donating the state lets XLA update replay buffers and env states in place
        # out_shardings: the state leaves as it came in. Left to XLA, zero-size leaves (MJX has
        # some) come out replicated, and the next call, seeing new input shardings, recompiles.
        chunk=jax.jit(
            jax.vmap(partial(agent.train_chunk, cfg, env, source)),
            donate_argnums=0,
            out_shardings=(placement, None),
        ),
        env_steps=jax.jit(jax.vmap(partial(agent.env_steps, cfg))),
        evaluate=evaluate,
        eval_inputs=eval_inputs,
        finite=jax.jit(lambda state: nonfinite.finite_flags(agent.export(cfg, env, state))),
    )


# Programs that do not depend on the algorithm or the reset source, shared by every run of the
# process that needs them (and, with the same shapes, found in the compile cache by later
# processes): SAC, STA and the naive method of a study compile their MJX resets and their
# evaluation once, not three times.


@functools.lru_cache(maxsize=16)
def _start_program(env: Env, num_envs: int, d0_size: int | None, placement: Any) -> Callable:
    """keys [N, 2] -> the N seeds' first envs and d0 banks (`agents.base.start_envs`)."""
    start = partial(start_envs, env, num_envs=num_envs, d0_size=d0_size)
    return jax.jit(jax.vmap(start), out_shardings=placement)


@functools.lru_cache(maxsize=16)
def _eval_program(env: Env, arch: tuple, episodes: int, steps: int) -> Callable:
    """(policy params [N], normalizers [N], keys [N, 2]) -> each seed's ordinary evaluation
    (`rollout.evaluate` of its deterministic policy), for policies of architecture `arch`."""
    return _make_eval_program(env, arch, episodes, steps)


@functools.lru_cache(maxsize=8)
def _host_eval_program(
    device: jax.Device, env: Env, arch: tuple, episodes: int, steps: int
) -> Callable:
    """`_eval_program` for `relayjax.host_eval` on `device`: around an env made there, so that
    no array the program closes over (the MJX model) lives on the accelerator. On a machine
    whose default device it is, the device's own program (nothing to compile twice)."""
    if device == jax.devices()[0]:
        return _eval_program(env, arch, episodes, steps)
    with jax.default_device(device):
        host_env = make_env(env.name, env.episode_length, **dict(env.options))
    return _make_eval_program(host_env, arch, episodes, steps)


def _make_eval_program(env: Env, arch: tuple, episodes: int, steps: int) -> Callable:
    act = checkpoint.act_of_arch(arch)

    def evaluate(params: Any, normalizer: Any, keys: jax.Array) -> dict[str, jax.Array]:
        # the seeds' episodes as one batch (not a vmap over seeds): stepping stops at the last end
        act_all = partial(jax.vmap(act), params, normalizer)  # obs [N, E, O] -> [N, E, A]
        return rollout.evaluate_batched(env, act_all, keys, episodes, steps)

    return jax.jit(evaluate)


def is_buffer(x: Any) -> bool:
    """Replay buffers and STA's state pool and history: the large parts of a training state,
    which training refills by itself, so checkpoints may leave them out (--checkpoint-replay).
    An STA pool restored empty (size 0) and a history with nothing waiting are valid states;
    the naive method's pool is not one of these (its rows come from files, and zeros are not
    states), and it is small."""
    return replay.is_replay(x) or isinstance(x, (sta.Pool, sta.History))


def buffer_nodes(state: Any) -> list[Any]:
    """The buffers (`is_buffer`) inside a (population) state, in tree order; works on arrays
    and on ShapeDtypeStructs."""
    return [n for n in jax.tree.leaves(state, is_leaf=is_buffer) if is_buffer(n)]


def replay_bytes(state: Any) -> int:
    """Bytes of all buffers (`is_buffer`: replay, STA's pool and history) inside a (population)
    state; works on arrays and on ShapeDtypeStructs."""
    return sum(replay.nbytes(n) for n in buffer_nodes(state))


def _is_empty(x: Any) -> bool:
    return hasattr(x, "shape") and math.prod(x.shape) == 0


def checkpoint_payload(state: Any, with_replay: bool) -> Any:
    """What goes into a checkpoint: `state` without zero-size leaves (orbax refuses them; MJX
    states have some) and, unless `with_replay`, without its buffers (`is_buffer`: replay,
    STA's pool and history; None instead)."""

    def drop(n: Any) -> Any:
        if (is_buffer(n) and not with_replay) or _is_empty(n):
            return None
        return _without_empty(n) if is_buffer(n) else n

    return jax.tree.map(drop, state, is_leaf=is_buffer)


def _without_empty(buffer: Any) -> Any:
    """A buffer node with its zero-size leaves None (orbax refuses them)."""
    return jax.tree.map(lambda x: None if _is_empty(x) else x, buffer)


def _fill(a: Any, r: Any, sharding: Any) -> Any:
    """Restored node `r` of abstract node `a`, zeros where the payload left it out (None: a
    dropped buffer, a zero-size leaf)."""

    def zeros(x: Any) -> Any:
        z = jax.tree.map(lambda y: jnp.zeros(y.shape, y.dtype), x)
        return jax.device_put(z, sharding)

    if is_buffer(a):
        return zeros(a) if r is None else jax.tree.map(lambda x, y: _fill(x, y, sharding), a, r)
    return zeros(a) if _is_empty(a) else r


def from_payload(abstract: Any, restored: Any, sharding: Any) -> Any:
    """Undo `checkpoint_payload`: zero-size leaves and dropped buffers come back as zeros
    shaped as in `abstract` (a replay buffer or STA pool of size 0, a history with nothing
    waiting)."""
    return jax.tree.map(lambda a, r: _fill(a, r, sharding), abstract, restored, is_leaf=is_buffer)


def buffers_payload(state: Any) -> list[Any]:
    """The buffers (`is_buffer`) of `state` alone, in tree order, zero-size leaves left out:
    what --checkpoint-replay local saves beside a lean checkpoint."""
    return [_without_empty(n) for n in buffer_nodes(state)]


def with_buffers(state: Any, abstract: Any, restored: list[Any], sharding: Any) -> Any:
    """`state` with its buffers replaced by `restored` (a `buffers_payload`, as restored)."""
    leaves, treedef = jax.tree.flatten(state, is_leaf=is_buffer)
    it = iter(zip(buffer_nodes(abstract), restored, strict=True))
    out = [_fill(*next(it), sharding) if is_buffer(n) else n for n in leaves]
    return jax.tree.unflatten(treedef, out)


def _with_sharding(abstract: Any, sharding: Any) -> Any:
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), abstract
    )


def unstack(tree: Any, i: int) -> Any:
    """Seed i of a population pytree."""
    return jax.tree.map(lambda x: x[i], tree)


# --------------------------------------------------------------------------------------------
# Logging


class _Logger:
    """metrics.jsonl + TensorBoard (one writer per seed). Rows after `purge_after` (a resumed
    run's checkpoint) are dropped, so a resumed run's logs read as an uninterrupted run's."""

    def __init__(self, run_dir: Path, seeds: list[int], tensorboard: bool, purge_after: int | None):
        self.path = run_dir / METRICS_FILE
        if purge_after is not None and self.path.exists():
            rows = [json.loads(x) for x in self.path.read_text().splitlines() if x.strip()]
            keep = [r for r in rows if r.get("chunk", 0) <= purge_after]
            self.path.write_text("".join(json.dumps(r) + "\n" for r in keep))
        self._file = self.path.open("a")
        self._tb = {}
        if tensorboard:
            from tensorboardX import SummaryWriter

            purge = self._purge_step(purge_after) if purge_after is not None else None
            for s in seeds:
                self._tb[s] = SummaryWriter(str(run_dir / "tb" / f"seed_{s}"), purge_step=purge)

    def _purge_step(self, chunk: int) -> int | None:
        rows = [json.loads(x) for x in self.path.read_text().splitlines() if x.strip()]
        steps = [r["step"] for r in rows if r.get("chunk", 0) <= chunk]
        return (max(steps) + 1) if steps else 0

    def write(self, rows: list[dict[str, Any]]) -> None:
        for r in rows:
            self._file.write(json.dumps(jsonable(r)) + "\n")
            tb = self._tb.get(r["seed"])
            if tb is not None:
                for k, v in r.items():
                    if k in ("seed", "step", "chunk") or not isinstance(v, int | float):
                        continue
                    if math.isfinite(v):
                        group = "eval" if k.startswith("eval_") else "train"
                        tb.add_scalar(f"{group}/{k}", v, r["step"])
        self._file.flush()
        for tb in self._tb.values():
            tb.flush()

    def close(self) -> None:
        self._file.close()
        for tb in self._tb.values():
            tb.close()


def chunk_rows(metrics: dict[str, np.ndarray], seeds: list[int]) -> list[dict[str, Any]]:
    """Per-seed rows from a chunk's metrics ([N] each): ratios from the episode sums."""
    rows = []
    for i, s in enumerate(seeds):
        m = {k: float(np.asarray(v)[i]) for k, v in metrics.items()}
        eps, pool = m.get("episodes", 0.0), m.get("pool_segments", 0.0)
        row: dict[str, Any] = {"seed": s}
        if "episodes" in m:
            row["return"] = m["return_sum"] / eps if eps > 0 else None
            row["length"] = m["length_sum"] / eps if eps > 0 else None
            row["failure_rate"] = m["terminations"] / eps if eps > 0 else None
        if "pool_segments" in m:
            row["pool_failure_rate"] = m["pool_terminations"] / pool if pool > 0 else None
        row.update(m)
        rows.append(row)
    return rows


def read_metrics(run_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """metrics.jsonl's rows; a watched metric logged as not finite ("nan") comes back a float
    (`nonfinite.read_value`), one with no update yet as None."""
    path = Path(run_dir) / METRICS_FILE
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return [{k: nonfinite.read_value(v) for k, v in r.items()} for r in rows]


def chunk_times(run_dir: str | os.PathLike, seed: int | None = None) -> dict[str, Any]:
    """What one seed's training chunks cost, from a run's metrics.jsonl: the median seconds of a
    chunk without an evaluation (`chunk_s`), its env steps (`steps_per_chunk`, the seed's), the
    median extra seconds of one with an evaluation (`eval_s`, None without any) and how many
    plain intervals were timed (`chunks`). `seed`: the run's first seed by default.

    A chunk's `wall_s` is stamped before the evaluation its row reports is played, so that
    evaluation's seconds fall in the interval to the next row: the interval after a row with an
    `eval_return` is the one with an evaluation in it (the final one is in none). The first
    chunk's time (compilation) has no interval; intervals across a resume (compilation, a
    replay refill) are outliers that the median passes over."""
    rows = [r for r in read_metrics(run_dir) if r.get("wall_s") is not None]
    if seed is None and rows:
        seed = min(int(r["seed"]) for r in rows)
    rows = sorted((r for r in rows if r["seed"] == seed), key=lambda r: r["chunk"])
    plain, with_eval = [], []
    for prev, r in zip(rows, rows[1:], strict=False):
        (with_eval if prev.get("eval_return") is not None else plain).append(
            (r["wall_s"] - prev["wall_s"], r["step"] - prev["step"])
        )
    if not plain:
        raise ValueError(f"{run_dir}: no timed chunk without an evaluation; raise --steps")
    chunk_s = statistics.median(t for t, _ in plain)
    return {
        "chunk_s": chunk_s,
        "steps_per_chunk": statistics.median(n for _, n in plain),
        "eval_s": statistics.median(t - chunk_s for t, _ in with_eval) if with_eval else None,
        "chunks": len(plain),
    }


def plot_learning_curve(run_dir: str | os.PathLike, path: str | os.PathLike | None = None) -> Path:
    """Training return (ordinary episodes) and deterministic evaluation per seed, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    rows = read_metrics(run_dir)
    spec = load_spec(run_dir)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for s in sorted({r["seed"] for r in rows}):
        mine = [r for r in rows if r["seed"] == s]
        tr = [(r["step"], r["return"]) for r in mine if r.get("return") is not None]
        ev = [r for r in mine if r.get("eval_return") is not None]
        if tr:
            axes[0].plot(*zip(*tr, strict=True), lw=1, label=f"seed {s}")
        if ev:
            x = [r["step"] for r in ev]
            axes[1].plot(x, [r["eval_return"] for r in ev], "o-", lw=1, ms=3, label=f"seed {s}")
            axes[2].plot(x, [r["eval_failure_rate"] for r in ev], "o-", lw=1, ms=3)
        relay_ = [r for r in mine if r.get("eval_relay_failure_rate") is not None]
        if relay_:  # train --relay-states: failure from the fixed states, dashed
            y = [r["eval_relay_failure_rate"] for r in relay_]
            axes[2].plot([r["step"] for r in relay_], y, "s--", lw=1, ms=3)
    titles = ("training return (episodes from d0)", "evaluation return", "evaluation failure rate")
    if any(r.get("eval_relay_failure_rate") is not None for r in rows):
        titles = titles[:2] + ("failure rate: from d0 (o), relay states (s, dashed)",)
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title)
        ax.set_xlabel("env steps per seed")
        ax.grid(alpha=0.3)
    if len(axes[1].lines) <= 10 and axes[1].lines:
        axes[1].legend(fontsize=7)
    fig.suptitle(f"{spec.algo} on {spec.env} ({spec.preset} preset, {spec.seeds} seeds)")
    fig.tight_layout()
    out = Path(path) if path is not None else run_dir / "learning_curve.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# --------------------------------------------------------------------------------------------
# Training


def train(
    env_name: str = "hopper",
    algo: str = "sac",
    seeds: int = 1,
    steps: int | None = None,
    out: str | os.PathLike | None = None,
    preset: str = "default",
    overrides: dict[str, Any] | None = None,
    source_args: dict[str, Any] | argparse.Namespace | None = None,
    *,
    seed: int = 0,
    evals: int | None = None,
    eval_episodes: int | None = None,
    eval_steps: int | None = None,
    checkpoint_minutes: float = 5.0,
    checkpoint_replay: str = "auto",
    on_nonfinite: str = "stop",
    progress: bool = True,
    tensorboard: bool = True,
    callback: Callable[[dict[str, Any]], None] | None = None,
    eval_on_host: bool = False,
    relay_probe: RelayProbe | None = None,
) -> Path:
    """Train `seeds` agents of `algo` on `env_name` for `steps` env steps each; returns the run
    directory (see the module docstring for what it holds).

    overrides: config fields to change, e.g. {"hidden": (64, 64), "num_envs": 16}.
    source_args: reset-source options by dest name, e.g. {"sta": True} (see relayjax.sources).
    callback(info): called after every chunk with chunk, env_steps [N] and rows (per-seed
    metrics); for live plots in notebooks. `StopTraining` raised in it stops the run after a
    checkpoint of that chunk; any other exception stops it like a crash.
    eval_on_host: play the training's evaluations on the host CPU beside the accelerator's
    training (`relayjax.host_eval`; off by default: slower than the card on the hosts timed).
    on_nonfinite: a seed whose losses or parameters go non-finite stops the run with
    `nonfinite.NonFiniteError` ("stop") or is dropped, the others going on ("drop").
    relay_probe: also measure relay failure from its states at each evaluation
    (relayjax.relay_probe; `train --relay-states`).
    """
    spec = make_spec(
        env_name,
        algo,
        seeds,
        steps,
        preset,
        overrides,
        source_args,
        seed=seed,
        evals=evals,
        eval_episodes=eval_episodes,
        eval_steps=eval_steps,
        checkpoint_minutes=checkpoint_minutes,
        checkpoint_replay=checkpoint_replay,
        on_nonfinite=on_nonfinite,
    )
    run_dir = Path(out) if out is not None else default_run_dir(spec)
    if (run_dir / RUN_FILE).exists():
        raise FileExistsError(
            f"{run_dir} already holds a run; continue it with --resume {run_dir} "
            "or choose another --out"
        )
    outputs.check_writable(run_dir)
    pop = build_population(spec)  # the reset source may still reject its options here
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / RUN_FILE).write_text(json.dumps(dataclasses.asdict(spec), indent=1))
    extras = (callback, eval_on_host, relay_probe)
    return _run(run_dir, spec, pop, False, progress, tensorboard, *extras)


def resume(
    run_dir: str | os.PathLike,
    steps: int | None = None,
    *,
    progress: bool = True,
    tensorboard: bool = True,
    callback: Callable[[dict[str, Any]], None] | None = None,
    checkpoint_minutes: float | None = None,
    evals: int | None = None,
    on_nonfinite: str | None = None,
    eval_on_host: bool = False,
    relay_probe: RelayProbe | None = None,
) -> Path:
    """Continue the run in `run_dir` from its newest intact checkpoint (to `steps`, default its
    own, never fewer than it has done; saving every `checkpoint_minutes` from now on, default
    its own: a caller that stops the run for a deadline must know when the next checkpoint
    falls due; `evals` evaluations over the whole run; `on_nonfinite` from now on). run.json
    takes the changes only once the checkpoint has restored and they are checked."""
    run_dir = Path(run_dir)
    spec = load_spec(run_dir)
    if steps is not None:
        if steps < 1:
            raise ValueError(f"--steps must be >= 1, got {steps}")
        spec.steps = int(steps)
    if checkpoint_minutes is not None:
        check_checkpoint_minutes(checkpoint_minutes)
        spec.checkpoint_minutes = float(checkpoint_minutes)
    if evals is not None:
        if evals < 0:
            raise ValueError(f"--evals must be >= 0, got {evals}")
        spec.evals = int(evals)
    if on_nonfinite is not None:
        check_on_nonfinite(on_nonfinite)
        spec.on_nonfinite = on_nonfinite
    pop = build_population(spec)
    extras = (callback, eval_on_host, relay_probe)
    return _run(run_dir, spec, pop, True, progress, tensorboard, *extras)


def _restore(
    run_dir: Path,
    spec: RunSpec,
    pop: Population,
    abstract: Any,
    save_replay: bool,
    ckpt: checkpoint.TrainCheckpointer,
    bufs: checkpoint.TrainCheckpointer | None,
    progress: bool,
) -> tuple[Any, dict[str, Any], bool]:
    """The state and info of the newest intact checkpoint of a run being resumed, and whether
    its buffers came back with it, after the checks that it may go on to `spec.steps`. A
    damaged newer one is reported, with what is played again, and moved aside (to
    checkpoints.damaged/); nothing else is written."""
    template = checkpoint_payload(abstract, save_replay)
    payload, info, step, damaged = ckpt.restore_intact(_with_sharding(template, pop.sharding))
    done = min(int(x) for x in info.get("env_steps", [0]))
    if spec.steps < done:
        raise ValueError(
            f"--steps {spec.steps} is fewer than the {done} env steps per seed that {run_dir} "
            "has done; give at least that many"
        )
    state = from_payload(abstract, payload, pop.sharding)
    if damaged:
        moved = ckpt.set_aside(step)
        print(
            f"warning: {'; '.join(damaged)}; resuming from checkpoint {step} ({done} env steps "
            f"per seed), the chunks after it are trained again; the damaged ones are in "
            f"{moved[0].parent}",
            file=sys.stderr,
        )
    token = info.get("buffers_token")
    back = False
    if bufs is not None and token and bufs.latest_step() == step:
        b_template = _with_sharding(buffers_payload(abstract), pop.sharding)
        try:
            b_payload, b_info = bufs.restore(b_template)
        except Exception as e:  # noqa: BLE001 - a damaged buffer file: refill, as elsewhere
            print(
                f"warning: the buffers in {BUFFERS_DIR}/ are damaged ({checkpoint.one_line(e)}); "
                "the resumed run refills them",
                file=sys.stderr,
            )
            b_info = {}
        if b_info.get("token") == token:  # saved with this very checkpoint
            state = with_buffers(state, abstract, b_payload, pop.sharding)
            back = True
            if progress:
                print(f"note: resumed with the buffers kept in {BUFFERS_DIR}/", file=sys.stderr)
    return state, info, back


def _run(
    run_dir: Path,
    spec: RunSpec,
    pop: Population,
    resuming: bool,
    progress: bool,
    tensorboard: bool,
    callback: Callable[[dict[str, Any]], None] | None,
    eval_on_host: bool = False,
    relay_probe: RelayProbe | None = None,
) -> Path:
    from tqdm.auto import tqdm

    seeds = [spec.seed + i for i in range(spec.seeds)]
    if spec.preset == "default" and jax.default_backend() == "cpu" and progress:
        print(
            "note: the 'default' preset is sized for a GPU; on a CPU try --preset cpu",
            file=sys.stderr,
        )

    if progress:
        print(
            f"{spec.algo} on {spec.env}, {spec.seeds} seed(s): tracing and compiling (minutes on a "
            "CPU the first time; the compile cache makes reruns faster)",
            file=sys.stderr,
            flush=True,
        )
    abstract = jax.eval_shape(pop.init, pop.keys)
    rb = replay_bytes(abstract)
    save_replay = spec.checkpoint_replay == "always" or (
        spec.checkpoint_replay == "auto" and rb <= REPLAY_AUTO_LIMIT
    )
    # local: the buffers also go beside each checkpoint, in BUFFERS_DIR, which bundles leave
    # out: a resume on this machine continues with them, one elsewhere refills them
    save_local = bool(rb) and spec.checkpoint_replay == "local"
    if rb and not save_replay and progress:
        where = (
            f"; they are kept beside them in {BUFFERS_DIR}/, so a resume on this machine goes "
            "on with them, and one elsewhere starts with empty buffers"
            if save_local
            else "; a resumed run starts with empty buffers"
        )
        print(
            f"note: checkpoints leave out the replay buffers (and STA's pools; "
            f"{rb / 2**30:.1f} GiB for {spec.seeds} seeds){where}, refills them before updating "
            "again, and is no longer identical to an uninterrupted run (--checkpoint-replay "
            "always keeps them)",
            file=sys.stderr,
        )
    ckpt = checkpoint.TrainCheckpointer(run_dir / "checkpoints", keep=2)
    bufs = checkpoint.TrainCheckpointer(run_dir / BUFFERS_DIR, keep=1) if save_local else None
    info: dict[str, Any] = {}
    restored = resuming and ckpt.latest_step() is not None
    buffers_back = False  # the restored state holds its buffers (replay, STA's pool)
    if restored:
        state, info, buffers_back = _restore(
            run_dir, spec, pop, abstract, save_replay, ckpt, bufs, progress
        )
    else:
        if resuming and progress:
            print(f"note: no checkpoint in {run_dir} yet; starting from scratch", file=sys.stderr)
        state = pop.init(pop.keys)
        info = {}
    if resuming:  # the flags the resume applies, now that they are checked
        (run_dir / RUN_FILE).write_text(json.dumps(dataclasses.asdict(spec), indent=1))
    dropped: dict[str, str] = dict(info.get("dropped", {}))  # seed -> why (on_nonfinite drop)

    chunks = int(info.get("chunks", 0))
    # env steps at which this run went on with empty buffers: its agents learnt from a refilled
    # replay (and pool), unlike an uninterrupted run's; exported with the policies
    buffers_lost = [int(x) for x in info.get("buffers_lost", [])]
    lost_now = bool(restored and rb and not save_replay and not buffers_back)
    if lost_now:
        buffers_lost.append(int(min(info.get("env_steps", [0]))))
        if progress:
            print(
                f"note: resumed at {buffers_lost[-1]:,} env steps WITHOUT the buffers; the run's "
                "policies record it (meta buffers_lost)",
                file=sys.stderr,
            )
    # evaluations whose results are logged; `evals_started` counts one still playing on the
    # host too (a checkpoint waits for it, so a run stopped before its next checkpoint plays
    # it again on resume, on the same starts)
    evals_done = int(info.get("evals_done", 0))
    evals_started = evals_done
    host = host_eval.host_device() if eval_on_host and spec.evals else None
    if eval_on_host and spec.evals and host is None and progress:
        print("note: no CPU backend here; evaluations play on the device", file=sys.stderr)
    evaluator = host_eval.HostEval(host) if host is not None else None
    wall_before = float(info.get("wall_s", 0.0))
    # a resumed run drops the log rows written after its checkpoint (all of them if none)
    purge = (chunks if restored else -1) if resuming else None
    logger = _Logger(run_dir, seeds, tensorboard, purge_after=purge)
    last_eval: dict[str, list[float]] = info.get("last_eval", {})
    eval_every = spec.steps / spec.evals if spec.evals else math.inf
    t_start = time.time()
    t_ckpt = t_start

    def log_host_eval(wait: bool) -> None:
        """Log the on-host evaluation that has finished (or, with `wait`, is in flight). One
        that fails turns the run's evaluations back onto the device, from the next chunk on."""
        nonlocal evals_done, evals_started, last_eval, evaluator
        try:
            got = evaluator.collect(wait) if evaluator is not None else None
        except Exception as e:
            print(
                f"note: an evaluation on the host failed ({type(e).__name__}: {e}); "
                "evaluating on the device from now on",
                file=sys.stderr,
            )
            evaluator.close(wait=False)
            evaluator, evals_started = None, evals_done  # played again, on the device
            return
        if got is None:
            return
        ev, tag = got
        last_eval = {k: [float(x) for x in v] for k, v in ev.items()}
        evals_done += 1
        # the step its parameters are from; the chunk it is logged in, which a resume's purge
        # of rows after its checkpoint goes by (a purged one is not in that checkpoint's count)
        logger.write(
            [
                {"seed": s, "step": tag["steps"][i], "chunk": chunks}
                | {k: v[i] for k, v in last_eval.items()}
                for i, s in enumerate(seeds)
            ]
        )

    def relay_now() -> dict[str, list[float]]:
        """Relay failure on the --relay-states (relayjax.relay_probe), none without them."""
        if relay_probe is None:
            return {}
        return relay_probe.measure(pop.env, *pop.eval_inputs(state))

    def run_eval(
        step_rows: list[dict[str, Any]] | None, steps_now: np.ndarray, final: bool = False
    ) -> None:
        """Evaluate the current policies: on the host, logged later, unless `final` (the one
        the export and summary.json report plays here, on the device, and is waited for)."""
        nonlocal evals_done, evals_started, last_eval
        if evaluator is not None:
            log_host_eval(wait=True)  # one in flight at a time
        keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(pop.eval_keys, evals_started)
        evals_started += 1
        if evaluator is not None and not final:  # its own rows once played (log_host_eval)
            if relay_probe is not None:  # measured here, on the device: rows of its own
                got = relay_now()
                logger.write(
                    [
                        {"seed": s, "step": int(steps_now[i]), "chunk": chunks}
                        | {k: v[i] for k, v in got.items()}
                        for i, s in enumerate(seeds)
                    ]
                )
            arch, params, norm = pop.eval_inputs(state)
            prog = _host_eval_program(
                evaluator.device, pop.env, arch, spec.eval_episodes, spec.eval_steps
            )
            tag = {"steps": [int(x) for x in steps_now]}
            evaluator.submit(prog, params, norm, keys, tag)
            return
        ev = jax.device_get(pop.evaluate(state, keys)) | relay_now()
        last_eval = {k: [float(x) for x in v] for k, v in ev.items()}
        evals_done += 1
        if step_rows is None:  # the evaluation before training: rows of its own
            step_rows = [
                {"seed": s, "step": int(steps_now[i]), "chunk": chunks} for i, s in enumerate(seeds)
            ]
            for i, r in enumerate(step_rows):
                r.update({k: v[i] for k, v in last_eval.items()})
            logger.write(step_rows)
            return
        for i, r in enumerate(step_rows):
            r.update({k: v[i] for k, v in last_eval.items()})

    def save(steps_now: np.ndarray) -> None:
        nonlocal t_ckpt
        # an evaluation still playing is logged first: a checkpoint holds all it has started
        log_host_eval(wait=True)
        payload = checkpoint_payload(state, save_replay)
        # the buffers first: a kill between the two leaves a checkpoint whose token they lack
        token = uuid.uuid4().hex if bufs is not None else None
        if bufs is not None:
            bufs.save(chunks, buffers_payload(state), {"chunks": chunks, "token": token})
        ckpt.save(
            chunks,
            payload,
            {
                "buffers_token": token,
                "chunks": chunks,
                "env_steps": [int(x) for x in steps_now],
                "evals_done": evals_done,
                "wall_s": wall_before + time.time() - t_start,
                "replay_saved": save_replay,
                "buffers_lost": buffers_lost,
                "last_eval": last_eval,
                "dropped": dropped,
            },
        )
        t_ckpt = time.time()

    steps_now = np.asarray(pop.env_steps(state))
    if spec.evals and evals_started == 0:
        run_eval(None, steps_now)
    bar = tqdm(
        total=spec.steps,
        initial=min(int(steps_now.min()), spec.steps),
        unit="step",
        unit_scale=True,
        dynamic_ncols=True,
        disable=not progress,
        desc=f"{spec.algo} {spec.env} x{spec.seeds}",
    )
    recent: list[float | None] = [None] * spec.seeds
    try:
        while int(steps_now.min()) < spec.steps:
            state, metrics = pop.chunk(state)
            metrics = jax.device_get(metrics)
            chunks += 1
            before = int(steps_now.min())
            steps_now = np.asarray(pop.env_steps(state))
            rows = chunk_rows(metrics, seeds)
            if lost_now:  # the first chunk after a resume without buffers says so
                for r in rows:
                    r["resumed_without_buffers"] = True
                lost_now = False
            for i, r in enumerate(rows):
                r["step"], r["chunk"] = int(steps_now[i]), chunks
                r["wall_s"] = wall_before + time.time() - t_start
                if r.get("return") is not None:
                    recent[i] = r["return"]
            broken = _watch(rows, jax.device_get(pop.finite(state)), dropped)
            if broken and (spec.on_nonfinite == "stop" or len(dropped) + len(broken) == len(seeds)):
                logger.write(rows)  # the chunk's marked rows; its state is not checkpointed
                raise nonfinite.NonFiniteError(_stop_message(run_dir, spec, ckpt, broken))
            for seed_, why in broken.items():
                dropped[str(seed_)] = why
                print(f"warning: {why}; dropped, the other seeds go on", file=sys.stderr)
            done = int(steps_now.min()) >= spec.steps
            if spec.evals and (done or steps_now.min() >= evals_started * eval_every):
                run_eval(rows, steps_now, final=done)
            logger.write(rows)
            log_host_eval(wait=False)
            known = [x for x in recent if x is not None]
            bar.update(min(int(steps_now.min()), spec.steps) - before)
            postfix = {"ret": f"{np.mean(known):.1f}" if known else "-"}
            if last_eval:
                postfix["eval"] = f"{np.mean(last_eval['eval_return']):.1f}"
            bar.set_postfix(postfix, refresh=False)
            if callback is not None:
                try:
                    callback({"chunk": chunks, "env_steps": steps_now, "rows": rows})
                except StopTraining:
                    if ckpt.latest_step() != chunks:
                        save(steps_now)
                    raise
            if done or time.time() - t_ckpt >= 60.0 * spec.checkpoint_minutes:
                save(steps_now)
        if ckpt.latest_step() != chunks:
            save(steps_now)  # a finished run always ends on a checkpoint
    finally:
        if evaluator is not None:  # a stopped run does not wait (a resume plays it again)
            evaluator.close(wait=False)
        bar.close()
        logger.close()
        ckpt.close()
        if bufs is not None:
            bufs.close()

    _export(run_dir, spec, pop, state, steps_now, last_eval, dropped, buffers_lost)
    plot_learning_curve(run_dir)
    return run_dir


def _watch(
    rows: list[dict[str, Any]], flags: dict[str, np.ndarray], dropped: dict[str, str]
) -> dict[int, str]:
    """Mark the chunk's `rows` (`nonfinite.mark_rows`) and return {seed: why} for the seeds not
    yet dropped whose losses, gradient norms or parameters (`flags`, [N] each) are not finite."""
    nonfinite.mark_rows(rows)
    broken = {}
    for i, r in enumerate(rows):
        what = nonfinite.problems(r, {k: v[i] for k, v in flags.items()})
        if what and str(r["seed"]) not in dropped:
            broken[r["seed"]] = nonfinite.describe(r["seed"], r["step"], r["chunk"], what)
    return broken


def _stop_message(
    run_dir: Path, spec: RunSpec, ckpt: checkpoint.TrainCheckpointer, broken: dict[int, str]
) -> str:
    last = ckpt.latest_step()
    kept = (
        f"the last checkpoint (chunk {last}) is finite and kept"
        if last is not None
        else "no checkpoint was written yet"
    )
    how = (
        f"; resume with --resume {run_dir} --on-nonfinite drop to go on without "
        f"{'it' if len(broken) == 1 else 'them'}"
        if last is not None and len(broken) < spec.seeds
        else ""
    )
    return (
        f"{'; '.join(broken.values())}; the run stopped, nothing exported; {kept}{how} (or "
        "lower the learning rates)"
    )


def _export(
    run_dir: Path,
    spec: RunSpec,
    pop: Population,
    state: Any,
    steps_now: np.ndarray,
    last_eval: dict[str, list[float]],
    dropped: dict[str, str],
    buffers_lost: Sequence[int] = (),
) -> None:
    summary: list[dict[str, Any]] = []
    source_name = type(pop.source).__name__
    method = checkpoint.method_name(spec.algo, getattr(pop.source, "method", None))
    for i in range(spec.seeds):
        s = spec.seed + i
        if str(s) in dropped:  # gone non-finite (on_nonfinite drop): no policy to export
            row = {"seed": s, "policy": None, "env_steps": int(steps_now[i])}
            summary.append(row | {"dropped": dropped[str(s)]})
            continue
        parts = pop.agent.export(pop.cfg, pop.env, unstack(state, i))
        meta = dict(parts.meta)
        meta.setdefault("env", spec.env)
        meta.setdefault("algo", spec.algo)
        meta.setdefault("obs_size", pop.env.obs_size)
        meta.setdefault("action_size", pop.env.action_size)
        meta.update(
            seed=s,
            name=f"{method}_s{s}",
            preset=spec.preset,
            train_steps=int(steps_now[i]),
            source=source_name,
            method=method,
            source_args=spec.source_args,
            config=spec.config,
            run_dir=str(run_dir),
            buffers_lost=list(buffers_lost),
        )
        for k, v in last_eval.items():
            meta[k] = v[i]
        meta["eval_episodes"] = spec.eval_episodes if last_eval else 0
        pol = checkpoint.Policy(
            meta=jsonable(meta),
            params=jax.device_get(parts.params),
            normalizer=jax.device_get(parts.normalizer),
            critic=jax.device_get(parts.critic),
        )
        path = checkpoint.save_policy(run_dir / "policies" / meta["name"], pol)
        summary.append(
            {
                "seed": s,
                "policy": str(path),
                "env_steps": int(steps_now[i]),
                "buffers_lost": list(buffers_lost),
                **{k: v[i] for k, v in last_eval.items()},
            }
        )
    (run_dir / "summary.json").write_text(json.dumps(jsonable(summary), indent=1))


# --------------------------------------------------------------------------------------------
# CLI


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
    g = p.add_argument_group("evaluation (deterministic policy, episodes from d0)")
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
    g = p.add_argument_group("checkpoints and logging")
    g.add_argument(
        "--checkpoint-minutes",
        type=float,
        default=5.0,
        help="minutes between orbax checkpoints (default 5; 0: after every chunk); always one at "
        "the end",
    )
    g.add_argument(
        "--checkpoint-replay",
        default="auto",
        choices=REPLAY_MODES,
        help=f"put replay buffers (and STA's pools) in checkpoints: auto (default) = when all "
        f"seeds' buffers take <= {REPLAY_AUTO_LIMIT >> 30} GiB (otherwise a resume starts with "
        f"empty buffers); local = beside them in {BUFFERS_DIR}/, for a resume on this machine, "
        "while the checkpoints stay small enough to travel (the study's bundles)",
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
        "--on-nonfinite",
        default="stop",
        choices=nonfinite.MODES,
        help="a seed whose losses, gradient norms or parameters go NaN/inf: stop (default) the "
        "run with an error naming it, its last finite checkpoint kept; drop: go on without "
        "that seed (not exported; summary.json says why)",
    )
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
    g.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard logs")
    g.add_argument("--quiet", action="store_true", help="no progress bar or notes")
    compile_cache.add_argument(g)
    add_source_args(p)
    return p


def _fail(msg: str) -> SystemExit:
    return SystemExit(f"error: {msg}")


# flags a resume applies; the rest would change the run and are refused when given
RESUME_APPLIES = ("steps", "checkpoint_minutes", "evals", "on_nonfinite", "resume")
# the relay probe is not part of the run (not in run.json): a resume names it again
RESUME_RUNTIME = (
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
    source = set(_source_defaults())
    bad = []
    for dest in sorted(given):
        if dest in RESUME_APPLIES or dest in RESUME_RUNTIME:
            continue
        have = spec.source_args.get(dest) if dest in source else getattr(spec, dest, None)
        was = f" (the run has {have})" if dest in source or hasattr(spec, dest) else ""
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
    except (ValueError, NotImplementedError) as e:
        raise _fail(" ".join(str(e).split())) from None


def _main(
    parser: argparse.ArgumentParser, args: argparse.Namespace, argv: Sequence[str] | None
) -> Path | None:
    source_keys = _source_defaults().keys()
    source_args = {k: getattr(args, k) for k in source_keys}
    steps = _parse_steps(args.steps)
    on_host = args.eval_on_host == "on"
    common = dict(
        progress=not args.quiet, tensorboard=not args.no_tensorboard, eval_on_host=on_host
    )

    if args.resume is not None:
        spec = load_spec(args.resume)
        given = given_flags(parser, argv)
        check_resume_flags(given, spec)
        outputs.check_writable(args.resume)
        common["relay_probe"] = _relay_probe(args, spec.env)
        run_dir = resume(
            args.resume,
            steps,
            checkpoint_minutes=given.get("checkpoint_minutes"),
            evals=given.get("evals"),
            on_nonfinite=given.get("on_nonfinite"),
            **common,
        )
    else:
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
            source_args,
            seed=args.seed,
            evals=args.evals,
            eval_episodes=args.eval_episodes,
            eval_steps=args.eval_steps,
            checkpoint_minutes=args.checkpoint_minutes,
            checkpoint_replay=args.checkpoint_replay,
            on_nonfinite=args.on_nonfinite,
        )
        common["relay_probe"] = _relay_probe(args, spec.env)
        out = Path(args.out) if args.out else default_run_dir(spec)
        if (out / RUN_FILE).exists():
            raise ValueError(
                f"{out} already holds a run; continue it with --resume {out} or choose another "
                "--out"
            )
        run_dir = train(
            spec.env,
            spec.algo,
            spec.seeds,
            spec.steps,
            out,
            spec.preset,
            overrides,
            source_args,
            seed=spec.seed,
            evals=spec.evals,
            eval_episodes=spec.eval_episodes,
            eval_steps=spec.eval_steps,
            checkpoint_minutes=spec.checkpoint_minutes,
            checkpoint_replay=spec.checkpoint_replay,
            on_nonfinite=spec.on_nonfinite,
            **common,
        )
    if not args.quiet:
        _print_summary(run_dir)
    return run_dir


def _relay_probe(args: argparse.Namespace, env_name: str) -> RelayProbe | None:
    """The --relay-states probe (relayjax.relay_probe), None without the flag."""
    if not args.relay_states:
        if args.relay_length is not None or args.relay_max_states is not None:
            raise ValueError("--relay-length / --relay-max-states need --relay-states")
        return None
    probe = RelayProbe.from_files(
        make_env(env_name), args.relay_states, args.relay_length, args.relay_max_states
    )
    if not args.quiet:
        print(f"relay failure at each evaluation: {len(probe)} states, L = {probe.length}")
    return probe


def _print_summary(run_dir: Path) -> None:
    summary = json.loads((run_dir / "summary.json").read_text())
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


if __name__ == "__main__":
    main()
