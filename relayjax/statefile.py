"""A neutral state-file format that other tools can write, validated and converted to our
snapshots; and an exporter of relayjax's own state files to it.

The format (`relay-states/1`): one `.npz` (numpy's zip of arrays; n = number of states; nq,
nv, nu = the MuJoCo model's sizes; O = the env's observation size; nb = bodies, world excluded):

  qpos            [n, nq]    float   joint positions (MuJoCo's qpos)
  qvel            [n, nv]    float   joint velocities
  ctrl            [n, nu]    float   the last control applied (the action, clipped to [-1, 1])
  obs             [n, O]     float   the observation at that state, as the policy saw it
  t               [n]        int     steps since the start of the episode it was recorded in
  qacc_warmstart  [n, nv]    float   optional: the constraint solver's warm start (MuJoCo's
                                     qacc_warmstart); without it zeros, and the first step
                                     after a restore differs at float-rounding level
  xpos, xquat     [n, nb, 3], [n, nb, 4]  optional: brax's link transforms (pipeline_state.x),
                                     which brax keeps one substep behind qpos; without them
                                     they are recomputed from qpos, and the first reward of
                                     envs that difference link positions (forward velocity)
                                     differs
  meta            0-d str    JSON: {"format": "relay-states/1", "env": "<relayjax env name>",
                                     anything else (the writing tool, the agent...)}

Written from any brax loop (MJX backend), with `state` a batched brax State:

    ps = state.pipeline_state
    np.savez("states.npz", qpos=ps.qpos, qvel=ps.qvel, ctrl=ps.ctrl, obs=state.obs, t=t,
             qacc_warmstart=ps.qacc_warmstart, xpos=ps.x.pos, xquat=ps.x.rot,
             meta=json.dumps({"format": "relay-states/1", "env": "hopper"}))

With all optional fields, a restored state continues exactly as the original (relayjax.envs).
`load(path, env)` checks every field against the env (present, shape, finite; the env named)
and raises a one-line ValueError naming the file and field; it returns a batched Snapshot.
`export(src, dst)` writes a relayjax state file (`relay.save_states`'s) in this format.

    python -m relayjax.statefile export runs/matrix/states/sac_s0.*.npz sac_s0_states.npz
    python -m relayjax.statefile check states.npz --env hopper
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import atomic, relay, statecheck
from relayjax.envs import Env, Snapshot, make_env
from relayjax.relay import StateSet

FORMAT = "relay-states/1"
REQUIRED = ("qpos", "qvel", "ctrl", "obs", "t")
OPTIONAL = ("qacc_warmstart", "xpos", "xquat")


def field_shapes(env: Env) -> dict[str, tuple[int, ...]]:
    """Each field's shape per state for the env (from the model's sizes: no tracing)."""
    return relay.snapshot_shapes(env)


def save(
    path: str | os.PathLike,
    env: str,
    *,
    qpos: Any,
    qvel: Any,
    ctrl: Any,
    obs: Any,
    t: Any,
    qacc_warmstart: Any = None,
    xpos: Any = None,
    xquat: Any = None,
    **meta: Any,
) -> Path:
    """Write a neutral state file (the arrays as above; None optional fields are left out)."""
    arrays = dict(qpos=qpos, qvel=qvel, ctrl=ctrl, obs=obs, t=t)
    extra = zip(OPTIONAL, (qacc_warmstart, xpos, xquat), strict=True)
    arrays |= {k: v for k, v in extra if v is not None}
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    arrays["meta"] = np.array(json.dumps({"format": FORMAT, "env": env, **meta}, sort_keys=True))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.savez(path, arrays)
    return path


def _read(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    arrays = statecheck.read_npz(path, "state file")
    return arrays, statecheck.read_meta(arrays, str(path), f"JSON with format {FORMAT!r} and env")


def validate(arrays: dict[str, np.ndarray], meta: dict[str, Any], env: Env, where: str) -> int:
    """Check a neutral file's arrays against the env; returns n. Raises a one-line ValueError
    naming the file and the field."""
    if meta.get("format") != FORMAT:
        raise ValueError(f"{where}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("env") != env.name:
        raise ValueError(f"{where}: states of env {meta.get('env')!r}, not {env.name!r}")
    statecheck.require(arrays, REQUIRED, where)
    unknown = sorted(set(arrays) - set(REQUIRED) - set(OPTIONAL))
    if unknown:
        raise ValueError(
            f"{where}: unknown field {unknown[0]!r}; allowed: {', '.join(REQUIRED + OPTIONAL)}"
        )
    n = int(np.shape(arrays["t"])[0]) if np.ndim(arrays["t"]) else -1
    if n < 1:
        raise ValueError(f"{where}: field 't' has shape {np.shape(arrays['t'])}; need [n >= 1]")
    for name, shape in field_shapes(env).items():
        if name not in arrays:
            continue
        statecheck.check_field(arrays[name], name, where, (n,) + shape, env.name)
    if (np.asarray(arrays["t"]) < 0).any():
        raise ValueError(f"{where}: field 't' has negative steps")
    return n


def load(path: str | os.PathLike, env: Env | str) -> Snapshot:
    """The states of a neutral file as a batched Snapshot [n] (numpy leaves), validated
    against the env; missing optional fields filled in (see the module docstring)."""
    env = make_env(env) if isinstance(env, str) else env
    path = Path(path)
    arrays, meta = _read(path)
    n = validate(arrays, meta, env, str(path))
    f32 = {k: np.asarray(v, np.float32) for k, v in arrays.items() if k != "t"}
    shapes = field_shapes(env)
    if "qacc_warmstart" not in f32:
        f32["qacc_warmstart"] = np.zeros((n,) + shapes["qacc_warmstart"], np.float32)
    if "xpos" not in f32 or "xquat" not in f32:
        pos, rot = _links(env, jnp.asarray(f32["qpos"]))
        f32.setdefault("xpos", np.asarray(pos))
        f32.setdefault("xquat", np.asarray(rot))
    return Snapshot(**f32, t=np.asarray(arrays["t"], np.int32))


@functools.partial(jax.jit, static_argnames="env")
def _links(env: Env, qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """brax's link transforms (x.pos, x.rot) [n, nb, 3 / 4] at these qpos: its pipeline_init
    (a forward pass) at zero velocity."""

    def one(q: jax.Array) -> tuple[jax.Array, jax.Array]:
        ps = env.brax_env.pipeline_init(q, jnp.zeros(env.brax_env.sys.nv))
        return ps.x.pos, ps.x.rot

    return jax.vmap(one)(qpos)


def is_neutral(path: str | os.PathLike) -> bool:
    """Whether a file is in this format (by its meta's format), not relayjax's own."""
    try:
        _, meta = _read(Path(path))
    except (ValueError, FileNotFoundError):
        return False
    return meta.get("format") == FORMAT


def load_any(path: str | os.PathLike, env: Env) -> Snapshot:
    """States from a state file of either format (neutral, or `relay.save_states`'s), checked
    against the env."""
    if is_neutral(path):
        return load(path, env)
    return relay.load_states(path, env).snapshots


def export(src: str | os.PathLike | StateSet, dst: str | os.PathLike) -> Path:
    """Write a relayjax state file (or StateSet) in the neutral format, every field included,
    so that a restore from it is exact; the meta keeps the stranger's provenance."""
    s = relay.load_states(src) if not isinstance(src, StateSet) else src
    if not s.meta.get("env"):
        raise ValueError(f"{src}: the state file names no env")
    snap = {k: np.asarray(v) for k, v in s.snapshots.to_numpy().items()}
    keep = ("agent", "algo", "seed", "policy_file", "policy_sha256", "protocol")
    meta = {k: s.meta[k] for k in keep if k in s.meta}
    if not isinstance(src, StateSet):
        meta["source"] = str(src)
    return save(dst, s.meta["env"], **snap, writer="relayjax", **meta)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m relayjax.statefile", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    sub = p.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="a relayjax state file -> the neutral format")
    ex.add_argument("src")
    ex.add_argument("dst")
    ck = sub.add_parser("check", help="validate a neutral state file against an env")
    ck.add_argument("file")
    ck.add_argument("--env", required=True)
    args = p.parse_args(argv)
    try:
        if args.cmd == "export":
            print(f"wrote {export(args.src, args.dst)}")
        else:
            snaps = load(args.file, args.env)
            print(f"{args.file}: {len(snaps)} valid states of {args.env}")
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
