"""What fits an env: the shapes of its states (snapshots) and of the policies that play it."""

from __future__ import annotations

import functools
from typing import Any

import jax
import numpy as np

from relayjax.envs import Env, Snapshot


@functools.lru_cache(maxsize=16)
def env_obs_size(env: Env) -> int:
    """`env.obs_size` without its cost: brax's `observation_size` runs a reset op by op (each op
    compiled on its own: a minute or more on a busy CPU); an abstract trace gives the same number
    in about a second. Memoised per env (Env hashes by name and options): a pure function."""
    return int(jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1])


def check_fits(env: Env, meta: dict[str, Any], name: str) -> None:
    for key, want in (("env", env.name), ("obs_size", env_obs_size(env))):
        if meta.get(key) != want:
            raise ValueError(f"policy {name}: {key} = {meta.get(key)!r}, but env has {want!r}")
    if meta.get("action_size") != env.action_size:
        got = meta.get("action_size")
        raise ValueError(f"policy {name}: action_size = {got!r}, env has {env.action_size}")


def snapshot_shapes(env: Env) -> dict[str, tuple[int, ...]]:
    """Each Snapshot field's shape per state for the env. From the model's sizes (the layout of
    relayjax.envs.Snapshot), not from env.snapshot_spec(), which traces a reset: seconds per
    call on a CPU."""
    sys_ = env.brax_env.sys
    nb = int(sys_.nbody) - 1
    return {
        "qpos": (int(sys_.nq),),
        "qvel": (int(sys_.nv),),
        "ctrl": (int(sys_.nu),),
        "qacc_warmstart": (int(sys_.nv),),
        "xpos": (nb, 3),
        "xquat": (nb, 4),
        "obs": (env_obs_size(env),),
        "t": (),
    }


def check_states(env: Env, snaps: Snapshot, where: str = "states") -> None:
    """Snapshots [n] of the env's shapes; `where` (a file) is named in the error."""
    for name, shape in snapshot_shapes(env).items():
        got = tuple(np.shape(getattr(snaps, name))[1:])
        if got != shape:
            raise ValueError(
                f"{where}: field {name} has shape {got} per state; env {env.name} has {shape}"
            )
