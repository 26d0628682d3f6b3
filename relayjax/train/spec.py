"""What a run is: the `RunSpec` saved as run.json, built from a request (`make_spec`) or read
back (`load_spec`), and the `--set KEY=VALUE` config overrides."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from relayjax import nonfinite
from relayjax.agents import get_agent
from relayjax.agents.base import check_preset, replace_config
from relayjax.envs import ENV_NAMES, EPISODE_LENGTH
from relayjax.sources import add_source_args

RUN_FILE = "run.json"
SMALL_PRESETS = ("cpu", "tiny")
REPLAY_MODES = ("auto", "always", "never", "local")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything that determines a run; saved as run.json and reloaded by --resume (which
    changes a few fields with `resumed_spec`)."""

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


def source_defaults() -> dict[str, Any]:
    """{dest: default} of the reset-source flags (`relayjax.sources.add_source_args`)."""
    p = argparse.ArgumentParser(add_help=False)
    add_source_args(p)
    return vars(p.parse_args([]))


def source_namespace(source_args: dict[str, Any] | argparse.Namespace | None) -> argparse.Namespace:
    """The namespace `build_source` expects, from a dict of reset-source flags (dest names)."""
    ns = source_defaults()
    given = vars(source_args) if isinstance(source_args, argparse.Namespace) else source_args
    for k, v in (given or {}).items():
        if k not in ns:
            raise ValueError(f"unknown reset-source option {k!r}; allowed: {', '.join(sorted(ns))}")
        ns[k] = v
    return argparse.Namespace(**ns)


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
    defaults = source_defaults()
    tags = [k for k, v in spec.source_args.items() if v not in (None, False, defaults.get(k))]
    name = "-".join([spec.algo, *tags, time.strftime("%Y%m%d-%H%M%S")])
    return Path("runs") / spec.env / name


def save_spec(run_dir: Path, spec: RunSpec) -> None:
    """Write `spec` as the run.json of `run_dir`."""
    (run_dir / RUN_FILE).write_text(json.dumps(dataclasses.asdict(spec), indent=1))


def resumed_spec(
    spec: RunSpec,
    steps: int | None = None,
    checkpoint_minutes: float | None = None,
    evals: int | None = None,
    on_nonfinite: str | None = None,
) -> RunSpec:
    """`spec` with the changes a resume may make (None: keep the run's own); ValueError naming
    a bad one."""
    changes: dict[str, Any] = {}
    if steps is not None:
        if steps < 1:
            raise ValueError(f"--steps must be >= 1, got {steps}")
        changes["steps"] = int(steps)
    if checkpoint_minutes is not None:
        check_checkpoint_minutes(checkpoint_minutes)
        changes["checkpoint_minutes"] = float(checkpoint_minutes)
    if evals is not None:
        if evals < 0:
            raise ValueError(f"--evals must be >= 0, got {evals}")
        changes["evals"] = int(evals)
    if on_nonfinite is not None:
        check_on_nonfinite(on_nonfinite)
        changes["on_nonfinite"] = on_nonfinite
    return dataclasses.replace(spec, **changes)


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
