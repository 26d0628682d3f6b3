"""What a run is: the frozen `RunSpec` saved as run.json, built from a request (`make_spec`)
or read back (`load_spec`), and the `--set KEY=VALUE` config overrides."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from relayjax import nonfinite
from relayjax.agents import get_agent
from relayjax.agents.base import check_preset, replace_config
from relayjax.envs import ENV_NAMES, EPISODE_LENGTH
from relayjax.physics import PHYSICS
from relayjax.physics import resolve as resolve_physics
from relayjax.sources import SourceSpec

RUN_FILE = "run.json"
SMALL_PRESETS = ("cpu", "tiny")
REPLAY_MODES = ("auto", "always", "never", "local")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything that determines a run, checked when made: built by `make_spec` (the CLI, the
    study, the ablations, `train`), saved as run.json (`to_json`) and read back by --resume
    (`load_spec`), which changes a few fields with `resumed_spec`. Frozen and hashable, so the
    compiled programs of a run are memoised by the parts of its spec they depend on."""

    env: str
    algo: str
    preset: str
    seeds: int
    seed: int  # seeds are seed, seed + 1, ..., seed + seeds - 1 (PRNGKey(seed + i))
    steps: int  # env steps per seed (rounded up to whole chunks)
    config: Any  # the agent's resolved config (a frozen dataclass, as run.json gives it back)
    overrides: tuple[tuple[str, Any], ...]  # the config fields asked for, (name, value) pairs
    source: SourceSpec  # where episodes restart (run.json's "source_args")
    evals: int  # evaluations over the run besides the one before training; 0 = none
    eval_episodes: int
    eval_steps: int
    checkpoint_minutes: float
    checkpoint_replay: str
    on_nonfinite: str = "stop"  # a seed gone non-finite: stop the run, or drop it (nonfinite)
    physics: str = "jax"  # relayjax.physics.PHYSICS: MJX's JAX implementation or MuJoCo Warp

    def __post_init__(self) -> None:
        for name, low in (("seeds", 1), ("seed", 0), ("steps", 1), ("evals", 0)):
            if getattr(self, name) < low:
                raise ValueError(f"--{name} must be >= {low}, got {getattr(self, name)}")
        for name in ("eval_episodes", "eval_steps"):
            if getattr(self, name) < 1:
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"{flag} must be >= 1, got {getattr(self, name)}")
        check_checkpoint_minutes(self.checkpoint_minutes)
        check_on_nonfinite(self.on_nonfinite)
        if self.physics not in PHYSICS:
            raise ValueError(f"--physics must be one of {', '.join(PHYSICS)}, got {self.physics!r}")
        if self.checkpoint_replay not in REPLAY_MODES:
            raise ValueError(
                f"unknown --checkpoint-replay {self.checkpoint_replay!r}; choose one of "
                + ", ".join(REPLAY_MODES)
            )

    def to_json(self) -> dict[str, Any]:
        """run.json's object: the fields in order, the config and overrides as json objects,
        the source settings under "source_args"."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "config":
                value = jsonable(dataclasses.asdict(value))
            elif f.name == "overrides":
                value = jsonable(dict(value))
            elif f.name == "source":
                out["source_args"] = jsonable(value.to_dict())
                continue
            out[f.name] = value
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RunSpec:
        """Undo `to_json`; ValueError naming a bad value."""
        d = dict(d)
        d["config"] = config_from_dict(get_agent(d["algo"]), d["config"])
        d["overrides"] = frozen_items(d["overrides"])
        d["source"] = SourceSpec.from_dict(d.pop("source_args"))
        return cls(**d)


def _frozen(x: Any) -> Any:
    """json lists as tuples (hashable)."""
    return tuple(_frozen(v) for v in x) if isinstance(x, list | tuple) else x


def frozen_items(d: dict[str, Any]) -> tuple[tuple[str, Any], ...]:
    """{name: value} as the (name, value) pairs of a spec, as run.json gives them back."""
    return tuple((str(k), _frozen(v)) for k, v in jsonable(dict(d)).items())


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
    overrides: Mapping[str, Any] | None = None,
    source_args: SourceSpec | Mapping[str, Any] | None = None,
    *,
    seed: int = 0,
    evals: int | None = None,
    eval_episodes: int | None = None,
    eval_steps: int | None = None,
    checkpoint_minutes: float = 5.0,
    checkpoint_replay: str = "auto",
    on_nonfinite: str = "stop",
    physics: str | None = None,
) -> RunSpec:
    """The `RunSpec` of a request, its config resolved; raises ValueError naming the bad value.

    overrides: config fields to change, e.g. {"hidden": (64, 64), "num_envs": 16}.
    source_args: where episodes restart, a `SourceSpec` or its fields by flag dest name, e.g.
    {"sta": True} (see relayjax.sources). evals / eval_episodes: default 10 / 16, or 4 / 4
    with the cpu / tiny presets; eval_steps: default the episode length.
    on_nonfinite: a seed whose losses or parameters go non-finite stops the run with
    `nonfinite.NonFiniteError` ("stop") or is dropped, the others going on ("drop").
    physics: "jax" or "warp" (relayjax.physics); None takes $RELAYJAX_PHYSICS, else "jax".
    """
    if env_name not in ENV_NAMES:
        raise ValueError(f"unknown env {env_name!r}; choose one of {', '.join(ENV_NAMES)}")
    agent = get_agent(algo)
    check_preset(preset)
    overrides = dict(overrides or {})
    cfg = replace_config(agent.default_config(env_name, preset), overrides)
    # An explicit --steps is the run's budget: schedules that read cfg.total_steps (PPO's LR
    # annealing, SA-PPO's eps ramp) must plan for it, unless total_steps was set on its own.
    has_total = "total_steps" in {f.name for f in dataclasses.fields(cfg)}
    if steps is not None and steps >= 1 and has_total and "total_steps" not in overrides:
        cfg = replace_config(cfg, {"total_steps": int(steps)})
    if hasattr(agent, "check"):
        cfg = agent.check(cfg)
    small = preset in SMALL_PRESETS
    given = source_args
    source = given if isinstance(given, SourceSpec) else SourceSpec.from_dict(given)
    return RunSpec(
        env=env_name,
        algo=algo,
        preset=preset,
        seeds=int(seeds),
        seed=int(seed),
        steps=int(steps if steps is not None else getattr(cfg, "total_steps", 1_000_000)),
        # as run.json gives it back, so that a resumed run compiles the programs it had
        config=config_from_dict(agent, jsonable(dataclasses.asdict(cfg))),
        overrides=frozen_items(overrides),
        source=source,
        evals=(4 if small else 10) if evals is None else int(evals),
        eval_episodes=(4 if small else 16) if eval_episodes is None else int(eval_episodes),
        eval_steps=int(eval_steps or EPISODE_LENGTH),
        checkpoint_minutes=float(checkpoint_minutes),
        checkpoint_replay=checkpoint_replay,
        on_nonfinite=on_nonfinite,
        physics=resolve_physics(physics),
    )


def check_checkpoint_minutes(minutes: float) -> None:
    if not math.isfinite(minutes) or minutes < 0:
        raise ValueError(f"--checkpoint-minutes must be a finite number >= 0, got {minutes}")


def check_on_nonfinite(mode: str) -> None:
    if mode not in nonfinite.MODES:
        raise ValueError(f"--on-nonfinite {mode!r}; choose one of {', '.join(nonfinite.MODES)}")


def default_run_dir(spec: RunSpec) -> Path:
    # tagged with the reset-source options given (every one defaults to None or False)
    tags = [k for k, v in spec.source.to_dict().items() if v not in (None, False)]
    name = "-".join([spec.algo, *tags, time.strftime("%Y%m%d-%H%M%S")])
    return Path("runs") / spec.env / name


def save_spec(run_dir: Path, spec: RunSpec) -> None:
    """Write `spec` as the run.json of `run_dir`."""
    (run_dir / RUN_FILE).write_text(json.dumps(spec.to_json(), indent=1))


def resumed_spec(
    spec: RunSpec,
    steps: int | None = None,
    checkpoint_minutes: float | None = None,
    evals: int | None = None,
    on_nonfinite: str | None = None,
) -> RunSpec:
    """`spec` with the changes a resume may make (None: keep the run's own); ValueError naming
    a bad one."""
    changes: dict[str, Any] = dict(on_nonfinite=on_nonfinite)
    for name, value, kind in (
        ("steps", steps, int),
        ("checkpoint_minutes", checkpoint_minutes, float),
        ("evals", evals, int),
    ):
        changes[name] = None if value is None else kind(value)
    return dataclasses.replace(spec, **{k: v for k, v in changes.items() if v is not None})


# run.json's fields (`RunSpec.to_json`) and the json types each must have
_JSON_TYPES: dict[str, Any] = {
    "env": str,
    "algo": str,
    "preset": str,
    "seeds": int,
    "seed": int,
    "steps": int,
    "config": dict,
    "overrides": dict,
    "source_args": dict,
    "evals": int,
    "eval_episodes": int,
    "eval_steps": int,
    "checkpoint_minutes": (int, float),
    "checkpoint_replay": str,
    "on_nonfinite": str,
    "physics": str,
}
_JSON_OPTIONAL = ("on_nonfinite", "physics")  # absent from older run folders


def load_spec(run_dir: str | os.PathLike) -> RunSpec:
    """The run.json of `run_dir`; ValueError naming the file and field where it is damaged."""
    path = Path(run_dir) / RUN_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no {RUN_FILE})")
    try:
        d = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid json ({e})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: not a json object")
    required = set(_JSON_TYPES) - set(_JSON_OPTIONAL)
    if set(d) - set(_JSON_TYPES) or required - set(d):
        bad = sorted(set(d) - set(_JSON_TYPES)) + sorted(required - set(d))
        raise ValueError(f"{path}: unknown or missing fields {bad}")
    for k, v in d.items():
        want = _JSON_TYPES[k]
        if not isinstance(v, want) or isinstance(v, bool):
            kind = "json object" if want is dict else getattr(want, "__name__", "float")
            raise ValueError(f"{path}: field {k!r} is {v!r}, not a {kind}")
    try:
        return RunSpec.from_json(d)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
