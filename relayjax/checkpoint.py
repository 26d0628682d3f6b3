"""Checkpoints (orbax, for resuming training) and the one exported policy format every tool reads.

Exported policy: a single `.policy` file (msgpack) holding
  meta        json-able dict: env, algo, seed, architecture, ordinary return and failure rate, ...
  params      the policy network's flax params
  normalizer  running observation mean / var / count, or absent
  critic      the critic's params (twin Q for SAC/TD3, V for PPO), or absent
`load_policy(path)` gives it back; `act_fn` / `value_fn` rebuild the functions from `meta` alone, so
relay evaluation, analysis and notebooks never need the trainer that made the policy.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from relayjax import networks
from relayjax.networks import Normalizer
from relayjax.zoo import specs as zoo_specs

POLICY_FORMAT = "relayjax.policy/1"
POLICY_SUFFIX = ".policy"
# meta key of the sha256 of a policy file's arrays (`arrays_sha256`); files written before it
# existed (some of the zoo's) load without one, checked for finiteness only
CHECKSUM_KEY = "arrays_sha256"
ARRAY_PARTS = ("params", "normalizer", "critic")
# meta keys that must agree for policies to be stacked and run as one vmapped program
ARCH_KEYS = ("env", "kind", "hidden", "activation", "obs_size", "action_size", "normalize")
REQUIRED_META = ARCH_KEYS + ("algo", "seed")


def method_name(algo: str, source_method: str | None) -> str:
    """What the paper's tables call an agent (its policy's meta "method"): its algorithm, or the
    reset source's name for SAC trained with one ("sta", "naive"), "td3+sta" etc. for the
    combinations the paper did not try."""
    if source_method is None:
        return algo
    return source_method if algo == "sac" else f"{algo}+{source_method}"


@dataclasses.dataclass
class Policy:
    meta: dict[str, Any]
    params: Any
    normalizer: Normalizer | None = None
    critic: Any | None = None

    @property
    def name(self) -> str:
        return str(self.meta.get("name") or f"{self.meta['algo']}_s{self.meta['seed']}")

    def arch(self) -> tuple:
        return arch_of(self.meta)


def arch_of(meta: dict[str, Any]) -> tuple:
    """The hashable architecture tuple of a policy's meta (its `ARCH_KEYS` values): policies
    with equal tuples act through the same program, stacked."""
    return tuple(_hashable(meta.get(k)) for k in ARCH_KEYS)


def params_sha256(policy: Policy) -> str:
    """Hex sha256 of what a policy does: its architecture (`ARCH_KEYS`), params and normalizer.

    Unlike the file's hash, it leaves out the rest of the meta (run_dir, name, returns, ...) and
    the critic, so the same network exported twice, or from another directory, hashes alike."""
    h = hashlib.sha256(json.dumps([policy.arch(), POLICY_FORMAT], default=str).encode())
    for leaf in jax.tree.leaves((policy.params, policy.normalizer)):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _hashable(v: Any) -> Any:
    return tuple(v) if isinstance(v, list) else v


def _to_numpy(tree: Any) -> Any:
    return jax.tree.map(np.asarray, tree)


def arrays_sha256(arrays: dict[str, Any]) -> str:
    """Hex sha256 of a policy file's arrays (`ARRAY_PARTS` present in `arrays`, as state dicts of
    numpy arrays): each leaf's path, dtype, shape and bytes, so a flipped byte or a moved array
    changes it."""
    h = hashlib.sha256()
    for part in ARRAY_PARTS:
        if arrays.get(part) is None:
            continue
        for keypath, leaf in jax.tree_util.tree_flatten_with_path(arrays[part])[0]:
            a = np.ascontiguousarray(np.asarray(leaf))
            h.update(f"{part}{jax.tree_util.keystr(keypath)}{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def non_finite_arrays(arrays: dict[str, Any]) -> list[str]:
    """Names (`params['Dense_0']['kernel']`, ...) of the float arrays in `arrays` (a policy's
    parts, as in `arrays_sha256`) that hold a NaN or an infinity."""
    bad = []
    for part in ARRAY_PARTS:
        if arrays.get(part) is None:
            continue
        for keypath, leaf in jax.tree_util.tree_flatten_with_path(arrays[part])[0]:
            a = np.asarray(leaf)
            if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
                bad.append(f"{part}{jax.tree_util.keystr(keypath)}")
    return bad


def save_policy(path: str | os.PathLike, policy: Policy) -> Path:
    """Write `policy` to `path` (the .policy suffix is added if missing); returns the path.
    Refuses a policy with a non-finite array (ValueError naming it); stores the arrays'
    sha256 in the meta (`CHECKSUM_KEY`), which `load_policy` checks."""
    missing = [k for k in REQUIRED_META if k not in policy.meta]
    if missing:
        raise ValueError(f"policy meta lacks {missing}")
    path = Path(path)
    if path.suffix != POLICY_SUFFIX:
        path = path.with_name(path.name + POLICY_SUFFIX)
    arrays = {"params": _to_numpy(serialization.to_state_dict(policy.params))}
    if policy.normalizer is not None:
        arrays["normalizer"] = _to_numpy(policy.normalizer._asdict())
    if policy.critic is not None:
        arrays["critic"] = _to_numpy(serialization.to_state_dict(policy.critic))
    bad = non_finite_arrays(arrays)
    if bad:
        raise ValueError(f"{path}: not written, {', '.join(bad)} not finite")
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {**policy.meta, "format": POLICY_FORMAT, CHECKSUM_KEY: arrays_sha256(arrays)}
    payload = {"meta": json.dumps(meta, sort_keys=True), **arrays}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(serialization.msgpack_serialize(payload))
    os.replace(tmp, path)  # atomic: a killed job never leaves half a policy behind
    return path


def drop_critic(path: str | os.PathLike) -> bool:
    """Rewrite the policy file at `path` without its critic (atomically, the rest unchanged);
    returns False, writing nothing, where it has none. Its file hash changes, its
    `params_sha256` does not."""
    policy = load_policy(path)
    if policy.critic is None:
        return False
    save_policy(path, dataclasses.replace(policy, critic=None))
    return True


def load_policy(path: str | os.PathLike) -> Policy:
    """The policy in a .policy file, or the one zoo agent a spec names (`zoo:hopper/sac_s1`)."""
    if zoo_specs.is_spec(path):
        files = zoo_specs.resolve(str(path))
        if len(files) != 1:
            names = ", ".join(f"zoo:{f.parent.name}/{f.stem}" for f in files)
            raise ValueError(f"{path} names {len(files)} agents; one policy is needed: {names}")
        path = files[0]
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no policy file at {path}")
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
        meta = json.loads(payload["meta"])
    except Exception as e:  # noqa: BLE001 - any decoding failure means "not our format"
        raise ValueError(f"{path} is not a relayjax policy file ({e})") from None
    if meta.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path}: format {meta.get('format')!r}, expected {POLICY_FORMAT!r}")
    _check_arrays(path, meta, payload)
    to_jnp = lambda t: jax.tree.map(jnp.asarray, t)  # noqa: E731
    norm = payload.get("normalizer")
    return Policy(
        meta=meta,
        params=to_jnp(payload["params"]),
        normalizer=Normalizer(**to_jnp(norm)) if norm is not None else None,
        critic=to_jnp(payload["critic"]) if payload.get("critic") is not None else None,
    )


def _check_arrays(path: Path, meta: dict[str, Any], payload: dict[str, Any]) -> None:
    """Raise ValueError naming `path` and the field where a loaded policy's arrays are not the
    ones written (their checksum, where the file has one) or not finite."""
    if not isinstance(payload.get("params"), dict):
        raise ValueError(f"{path}: field 'params' is missing or not a tree of arrays")
    want = meta.get(CHECKSUM_KEY)
    if want is not None and arrays_sha256(payload) != want:
        raise ValueError(
            f"{path}: its arrays do not match their checksum ({CHECKSUM_KEY}); the file is damaged"
        )
    bad = non_finite_arrays(payload)
    if bad:
        raise ValueError(f"{path}: {', '.join(bad[:3])} not finite; refusing a NaN/inf policy")


def find_policies(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """Policy files named directly, found (recursively, sorted) under directories, or named by a
    zoo spec (`zoo:ENV`, `zoo:ENV/METHOD`: the agents shipped in relayjax.zoo)."""
    found: list[Path] = []
    for spec in paths:
        if zoo_specs.is_spec(spec):
            found += zoo_specs.resolve(str(spec))
            continue
        p = Path(spec)
        if p.is_dir():
            hits = sorted(p.rglob(f"*{POLICY_SUFFIX}"))
            if not hits:
                raise FileNotFoundError(f"no {POLICY_SUFFIX} files under {p}")
            found += hits
        elif p.is_file():
            found.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or directory")
    return found


# --------------------------------------------------------------------------------------------
# Functions rebuilt from meta


def act_fn(meta: dict[str, Any]) -> Callable[[Any, Normalizer | None, jax.Array], jax.Array]:
    """(params, normalizer, obs [..., obs_size]) -> deterministic action [..., action_size]."""
    if hasattr(meta["kind"], "policy_act"):  # an external agent's program (relayjax.external)
        return meta["kind"].policy_act
    net = networks.policy_network(
        meta["kind"], meta["action_size"], meta["hidden"], meta["activation"]
    )
    a = int(meta["action_size"])

    def act(params: Any, norm: Normalizer | None, obs: jax.Array) -> jax.Array:
        return networks.deterministic_action(net.apply(params, networks.normalize(norm, obs)), a)

    return act


def act_of_arch(arch: tuple) -> Callable[[Any, Normalizer | None, jax.Array], jax.Array]:
    """`act_fn` of the meta that `arch_of` made `arch` from."""
    return act_fn(dict(zip(ARCH_KEYS, arch, strict=True)))


def value_fn(meta: dict[str, Any]) -> Callable[[Any, Any, Normalizer | None, jax.Array], jax.Array]:
    """(params, critic, normalizer, obs) -> the agent's own value of obs: min_i Q_i(s, pi(s)) for
    a twin-Q critic, V(s) for a value critic. Raises if the policy was exported without a critic."""
    kind = meta.get("critic_kind")
    if kind is None:
        raise ValueError(f"policy {meta.get('name')!r} was exported without a critic")
    critic = networks.critic_network(kind, meta["critic_hidden"], meta["critic_activation"])
    act = act_fn(meta)

    def value(params: Any, critic_params: Any, norm: Normalizer | None, obs: jax.Array):
        x = networks.normalize(norm, obs) if meta.get("critic_normalized", True) else obs
        if kind == "twin_q":
            q = critic.apply(critic_params, x, act(params, norm, obs))
            return jnp.min(q, -1)
        return critic.apply(critic_params, x)[..., 0]

    return value


@dataclasses.dataclass
class PolicyStack:
    """N policies of one architecture, params stacked on a leading axis for vmapped evaluation."""

    meta: dict[str, Any]  # the shared architecture (of the first policy)
    names: list[str]
    params: Any
    normalizer: Normalizer | None
    critic: Any | None

    def __len__(self) -> int:
        return len(self.names)


def stack_policies(policies: Sequence[Policy]) -> PolicyStack:
    if not policies:
        raise ValueError("no policies to stack")
    arch = policies[0].arch()
    for p in policies[1:]:
        if p.arch() != arch:
            diff = {k: (a, b) for k, a, b in zip(ARCH_KEYS, arch, p.arch(), strict=True) if a != b}
            raise ValueError(f"{p.name} differs in architecture from {policies[0].name}: {diff}")
    stack = lambda trees: jax.tree.map(lambda *x: jnp.stack(x), *trees)  # noqa: E731
    norms = [p.normalizer for p in policies]
    if any(n is None for n in norms) and not all(n is None for n in norms):
        raise ValueError("some policies have an observation normaliser and some do not")
    critics = [p.critic for p in policies]
    return PolicyStack(
        meta=dict(policies[0].meta),
        names=[p.name for p in policies],
        params=stack([p.params for p in policies]),
        normalizer=None if norms[0] is None else stack(norms),
        critic=stack(critics) if all(c is not None for c in critics) else None,
    )


# --------------------------------------------------------------------------------------------
# Training checkpoints (orbax)


class TrainCheckpointer:
    """Saves a training-state pytree plus a json dict under `directory/<step>/`; keeps the newest
    `keep`. Resuming needs a template pytree of the same structure (from the trainer's init)."""

    def __init__(self, directory: str | os.PathLike, keep: int = 2):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = Path(directory).absolute()
        self._mgr = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True),
        )

    def latest_step(self) -> int | None:
        return self._mgr.latest_step()

    def save(self, step: int, state: Any, info: dict[str, Any]) -> None:
        ocp = self._ocp
        self._mgr.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), info=ocp.args.JsonSave(info)
            ),
            force=True,
        )
        self._mgr.wait_until_finished()

    def restore(self, template: Any, step: int | None = None) -> tuple[Any, dict[str, Any]]:
        ocp = self._ocp
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        out = self._mgr.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(template), info=ocp.args.JsonRestore()
            ),
        )
        return out["state"], dict(out["info"])

    def steps(self) -> list[int]:
        """The steps saved here, newest first."""
        return sorted(self._mgr.all_steps(), reverse=True)

    def read_info(self, step: int) -> dict[str, Any]:
        """The json dict saved with checkpoint `step`, read without restoring its state;
        ValueError naming the file where it is missing or not json."""
        path = self.directory / str(step) / "info" / "metadata"
        try:
            info = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: checkpoint info unreadable ({one_line(e)})") from None
        if not isinstance(info, dict):
            raise ValueError(f"{path}: checkpoint info is not a json object")
        return info

    def restore_intact(
        self, template: Any | Callable[[int], Any]
    ) -> tuple[Any, dict[str, Any], int, list[str]]:
        """The newest checkpoint that restores: (state, info, its step, one line per newer
        damaged one, naming its step and the cause). `template`: the restore target, or a
        function of the step that gives it (checkpoints of one run may differ in form).
        Raises `CheckpointDamaged` where none does, FileNotFoundError where there is none.
        Writes nothing: `set_aside` moves the damaged ones out of the way once the caller
        goes on."""
        damaged: list[str] = []
        steps = self.steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        for step in steps:
            try:
                target = template(step) if callable(template) else template
                state, info = self.restore(target, step)
            except Exception as e:  # noqa: BLE001 - orbax and tensorstore raise many kinds
                damaged.append(f"checkpoint {step} is damaged ({one_line(e)})")
                continue
            return state, info, step, damaged
        raise CheckpointDamaged(f"{self.directory}: no intact checkpoint; " + "; ".join(damaged))

    def set_aside(self, newer_than: int) -> list[Path]:
        """Move the checkpoints after step `newer_than` (damaged ones, found by
        `restore_intact`) to `<directory>.damaged/<step>`, kept for a look but out of the way
        of the saves that will reach their steps again; returns where they went."""
        moved = []
        for step in self.steps():
            if step > newer_than:
                dest = self.directory.with_name(self.directory.name + ".damaged") / str(step)
                dest.parent.mkdir(parents=True, exist_ok=True)
                if dest.exists():
                    dest = dest.with_name(f"{step}.{uuid.uuid4().hex[:8]}")
                os.replace(self.directory / str(step), dest)
                moved.append(dest)
        self._mgr.reload()
        return moved

    def close(self) -> None:
        self._mgr.close()


class CheckpointDamaged(ValueError):
    """No checkpoint of a run restores (each one's cause in the message)."""


def one_line(e: BaseException) -> str:
    """The innermost cause of `e` (following `raise ... from` and implicit context), as one
    line: its type and the first line of its message that says something, so a deep chain of
    library tracebacks (orbax over tensorstore) reads as its cause, e.g. a ZSTD read error
    naming the array."""
    seen: set[int] = set()
    while id(e) not in seen and (e.__cause__ or e.__context__) is not None:
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    lines = [x.strip() for x in str(e).splitlines() if x.strip()]
    text = " ".join(" ".join(lines[:2]).split())
    # tensorstore's messages: a chain of "Error opening ... driver:" and a json spec in brackets
    text = re.sub(r'Error opening "\w+" driver: ', "", text.split(" [tensorstore_spec")[0])
    if len(text) > 500:
        text = text[:497] + "..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
