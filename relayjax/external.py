"""Relay evaluation of agents that relayjax did not train: any jittable JAX policy, brax's PPO
and SAC inference functions, flax modules.

    res = external.relay_evaluate_act(act, states, L=500, env="hopper")       # act(obs)
    res = external.relay_evaluate_act(act, states, env=env, params=p)          # act(params, obs)
    res = external.relay_evaluate_act(act, states, env=env, params=ps, stacked=True)  # [P] agents
    pol = external.brax_agent(make_policy, params, env=env)  # brax's make_inference_fn output
    pol = external.load_brax("brax-ppo", "ppo_params.pkl", env)  # brax.io.model.save_params file
    pol = external.flax_agent(module, params, env=env)

An external agent is an ordinary `checkpoint.Policy` whose meta's `kind` is an `ActProgram` (the
function that computes its actions) instead of the name of one of our networks, so every tool
that takes policies takes it: `relay.relay_evaluate` (the same kernel, chunking, sharding and
`RelayResult` as our policies), `relay.controllable_states` (as a stranger), `evaluate`'s
ordinary episodes. Policies whose programs are equal (brax networks of one shape, the same
function with several params) stack and run as one vmapped program.

`act` maps ONE observation [obs_size] to an action [action_size] (the kernels vmap it over the
batch; a function that broadcasts over a batch, such as a flax MLP, is fine too). Actions are
clipped to [-1, 1] by the env, as for our policies. It must be deterministic (the relay
protocol plays each agent's deterministic policy): brax's adapters take its `mode`.

On the command line (`relay_matrix`, `evaluate`) an agent spec names an external agent:
  brax-ppo:PATH, brax-sac:PATH   params saved by `brax.io.model.save_params` (the `params` brax's
                                 trainers return: normaliser, policy[, value]); the network is
                                 rebuilt from the params' shapes with brax's default activation
                                 (PPO swish, SAC relu) and tanh-normal head. The file is a
                                 pickle: load only files you trust.
  MODULE:FUNCTION, FILE.py:FUNCTION   a factory called with the relayjax Env, returning `act`
                                 (for act(obs)), `(act, params)` (for act(params, obs)) or a
                                 Policy from one of the adapters here.
Its provenance: the agent's `path` is the spec, its sha256 that of the params file (brax) or of
the module's source file with the function's name, combined with the params' hash
(`checkpoint.params_sha256`), so a relay matrix's cache keys change when either does. The
policy's meta records the spec (`source`), its kind (`source_kind`: brax-ppo, brax-sac or
"module factory"), the file it came from (`source_file`: the params file or the factory's
module) and that file's own sha256 (`source_sha256`; None for a module without a file).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import os
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import checkpoint, relay, statefile
from relayjax.checkpoint import Policy, PolicyStack
from relayjax.envs import Env, Snapshot, make_env
from relayjax.relay import RelayResult, StateSet

BRAX_KINDS = ("brax-ppo", "brax-sac")
FACTORY_KIND = "module factory"  # the `source_kind` of a MODULE:FUNCTION / FILE.py:FUNCTION spec
RELAYJAX_KIND = "relayjax policy"  # `provenance`'s kind of an agent from a .policy file
# brax's defaults (make_ppo_networks / make_sac_networks)
BRAX_ACTIVATION = {"brax-ppo": "swish", "brax-sac": "relu"}
ACTIVATIONS = ("relu", "swish", "silu", "tanh", "elu", "gelu")
_FACTORY = re.compile(r"^(?P<mod>[A-Za-z_][\w.]*|[^:]+\.py):(?P<fn>[A-Za-z_]\w*)$")


@dataclasses.dataclass(frozen=True)
class ActProgram:
    """How an external agent's actions are computed: `act(params, obs [obs_size]) -> action`.

    It is a static argument of the relay kernels, so it hashes: programs with equal `key` are
    taken to compute the same function of (params, obs) and share one compiled program (their
    agents stack). `label` is what it prints as, and what `checkpoint.params_sha256` hashes."""

    label: str
    act: Callable[[Any, jax.Array], jax.Array] = dataclasses.field(compare=False, repr=False)
    key: Any = None  # equality; None: the act function itself

    def __post_init__(self) -> None:
        if self.key is None:
            object.__setattr__(self, "key", ("fn", self.act))

    def __repr__(self) -> str:
        return f"external:{self.label}"

    def policy_act(self, params: Any, normalizer: Any, obs: jax.Array) -> jax.Array:
        """The signature of `checkpoint.act_fn`'s functions: obs [..., O] -> actions [..., A]
        (`normalizer` is None: an external agent normalises inside its act)."""
        del normalizer
        flat = obs.reshape((-1, obs.shape[-1]))
        a = jax.vmap(lambda o: self.act(params, o))(flat)
        return a.reshape(obs.shape[:-1] + a.shape[-1:])


def _as_env(env: Env | str) -> Env:
    return make_env(env) if isinstance(env, str) else env


def _action_shape(program: ActProgram, params: Any, obs_size: int) -> tuple[int, ...]:
    obs = jax.ShapeDtypeStruct((obs_size,), jnp.float32)
    try:
        out = jax.eval_shape(program.act, params, obs)
    except Exception as e:  # noqa: BLE001 - any failure of the user's function, in one line
        msg = " ".join(str(e).split())[:300]
        raise ValueError(
            f"{program.label}: act failed on an observation [{obs_size}]: {msg}"
        ) from None
    return tuple(getattr(out, "shape", ()))


def external_policy(
    program: ActProgram,
    params: Any,
    env: Env | str,
    *,
    name: str,
    method: str = "external",
    **meta: Any,
) -> Policy:
    """A Policy acting through `program` with `params` (one agent's, not stacked), checked
    against the env: the action must have the env's action size. `meta` is recorded beside
    (source, file, adapter...)."""
    env = _as_env(env)
    obs_size = relay.env_obs_size(env)
    params = jax.tree.map(jnp.asarray, params)
    shape = _action_shape(program, params, obs_size)
    if shape != (env.action_size,):
        raise ValueError(
            f"{program.label}: act gives actions of shape {shape} from an observation "
            f"[{obs_size}]; env {env.name} needs ({env.action_size},)"
        )
    m = {
        "env": env.name,
        "kind": program,
        "hidden": None,
        "activation": None,
        "obs_size": obs_size,
        "action_size": env.action_size,
        "normalize": False,
        "algo": method,
        "method": method,
        "seed": None,
        "name": name,
        "external": True,
        **meta,
    }
    return Policy(meta=m, params=params)


def act_agent(
    act: Callable[..., jax.Array],
    env: Env | str,
    params: Any = None,
    *,
    name: str | None = None,
    method: str = "external",
    key: Any = None,
    **meta: Any,
) -> Policy:
    """A Policy of any jittable `act(obs)` (params None) or `act(params, obs)`. Agents made of
    the same `act` (or equal `key`s) with params of one structure stack into one program."""
    label = name or getattr(act, "__qualname__", None) or type(act).__name__
    if params is None:
        program = ActProgram(label, lambda _, obs: act(obs), ("obs", act) if key is None else key)
        params = ()
    else:
        program = ActProgram(label, act, key)
    return external_policy(program, params, env, name=str(label), method=method, **meta)


def relay_evaluate_act(
    act: Callable[..., jax.Array],
    states: Snapshot | StateSet | str | os.PathLike,
    L: int = 500,
    *,
    env: Env | str,
    params: Any = None,
    stacked: bool = False,
    checkpoints: Sequence[int] = (50, 100, 200, 500),
    max_batch: int = 8192,
    chunk: int | None = None,
    devices: Sequence[Any] | None = None,
) -> RelayResult:
    """Relay evaluation of `act` from every state: `act(obs)` (params None) or `act(params,
    obs)`; with `stacked`, params carry a leading axis [P] of P agents, vmapped in one program.

    states: a batched Snapshot [N], a StateSet, or a state file (relayjax's or the neutral
    format of `relayjax.statefile`, validated against the env). Returns `relay.relay_evaluate`'s
    RelayResult, [P, N] fields (P = 1 unless stacked): the same kernel, chunks and devices."""
    env = _as_env(env)
    snaps = as_snapshots(states, env)
    if not stacked:
        return relay.relay_evaluate(
            [act_agent(act, env, params)], snaps, L, env=env, checkpoints=checkpoints,
            max_batch=max_batch, chunk=chunk, devices=devices,
        )  # fmt: skip
    sizes = {np.shape(x)[0] for x in jax.tree.leaves(params)}
    if len(sizes) != 1:
        raise ValueError(f"stacked params: leaves have leading axes {sorted(sizes)}; need one P")
    (p,) = sizes
    one = act_agent(act, env, jax.tree.map(lambda x: x[0], params))
    stack = PolicyStack(
        meta=one.meta,
        names=[f"{one.name}[{i}]" for i in range(p)],
        params=jax.tree.map(jnp.asarray, params),
        normalizer=None,
        critic=None,
    )
    return relay.relay_evaluate(
        stack, snaps, L, env=env, checkpoints=checkpoints, max_batch=max_batch, chunk=chunk,
        devices=devices,
    )  # fmt: skip


def as_snapshots(states: Snapshot | StateSet | str | os.PathLike, env: Env) -> Snapshot:
    """A batched Snapshot from a Snapshot, a StateSet or a state file of either format."""
    if isinstance(states, Snapshot):
        return states
    if isinstance(states, StateSet):
        return states.snapshots
    return statefile.load_any(states, env)


# --------------------------------------------------------------------------------------------
# brax


def brax_agent(
    make_policy: Callable[..., Any],
    params: Sequence[Any],
    env: Env | str,
    *,
    name: str = "brax",
    method: str = "brax",
    key: Any = None,
    **meta: Any,
) -> Policy:
    """An agent of brax's `make_inference_fn(networks)` output (PPO's, SAC's: what brax's
    trainers return first) and the params they return second (normaliser, policy[, value]).
    It acts with `make_policy(params, deterministic=True)`; only the normaliser and policy
    params are kept. Agents of one `make_policy` (or equal `key`s) stack."""
    if not isinstance(params, Sequence) or len(params) < 2:
        raise ValueError(
            f"{name}: brax params should be (normalizer_params, policy_params, ...), as brax's "
            f"trainers return them; got {type(params).__name__}"
        )
    kept = (params[0], params[1])

    def act(p: Any, obs: jax.Array) -> jax.Array:
        return make_policy(p, deterministic=True)(obs, jax.random.PRNGKey(0))[0]

    program = ActProgram(name, act, ("brax", make_policy) if key is None else key)
    return external_policy(program, kept, env, name=name, method=method, **meta)


def _brax_layers(params: Any, where: str) -> tuple[list[dict[str, Any]], bool]:
    """The Dense layers of a brax MLP's params ({'params': {'hidden_0': ..., ...}}), in order,
    and whether it has layer norms."""
    tree = params.get("params", params) if isinstance(params, dict) else None
    if not isinstance(tree, dict) or "hidden_0" not in tree:
        raise ValueError(
            f"{where}: policy params are not a brax MLP (no 'hidden_0' layer); build the "
            "network yourself and use relayjax.external.brax_agent(make_policy, params)"
        )
    n = sum(1 for k in tree if re.fullmatch(r"hidden_\d+", k))
    return [tree[f"hidden_{i}"] for i in range(n)], any(k.startswith("LayerNorm") for k in tree)


def brax_inference(
    kind: str, obs_size: int, action_size: int, hidden: Sequence[int], activation: str,
    layer_norm: bool = False,
) -> Callable[..., Any]:  # fmt: skip
    """brax's make_inference_fn of a PPO or SAC network (tanh-normal head, observation
    normaliser) of these sizes."""
    from brax.training.acme import running_statistics
    from flax import linen

    act_fn = getattr(linen, activation)
    norm = running_statistics.normalize
    if kind == "brax-ppo":
        if layer_norm:
            raise ValueError("brax-ppo: brax's PPO policy has no layer norm; these params do")
        from brax.training.agents.ppo import networks as ppo

        nets = ppo.make_ppo_networks(
            obs_size, action_size, norm, policy_hidden_layer_sizes=tuple(hidden),
            activation=act_fn,
        )  # fmt: skip
        return ppo.make_inference_fn(nets)
    from brax.training.agents.sac import networks as sac

    nets = sac.make_sac_networks(
        obs_size, action_size, norm, hidden_layer_sizes=tuple(hidden), activation=act_fn,
        policy_network_layer_norm=layer_norm,
    )  # fmt: skip
    return sac.make_inference_fn(nets)


def brax_params_agent(
    kind: str,
    params: Sequence[Any],
    env: Env | str,
    *,
    activation: str | None = None,
    name: str | None = None,
    **meta: Any,
) -> Policy:
    """An agent of brax PPO or SAC params alone (`kind` "brax-ppo" / "brax-sac"): the network
    is rebuilt from the params' shapes, with brax's default `activation` unless told."""
    if kind not in BRAX_KINDS:
        raise ValueError(f"kind {kind!r}; allowed: {', '.join(BRAX_KINDS)}")
    activation = activation or BRAX_ACTIVATION[kind]
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation {activation!r}; allowed: {', '.join(ACTIVATIONS)}")
    name = name or kind
    if not isinstance(params, Sequence) or len(params) < 2 or not hasattr(params[0], "mean"):
        raise ValueError(
            f"{name}: not brax params (normalizer_params, policy_params, ...) as brax's "
            "trainers return and brax.io.model.save_params saves them"
        )
    layers, layer_norm = _brax_layers(params[1], name)
    obs_size = int(np.shape(params[0].mean)[-1])
    hidden = [int(np.shape(lay["kernel"])[1]) for lay in layers[:-1]]
    out = int(np.shape(layers[-1]["kernel"])[1])
    env = _as_env(env)
    if obs_size != relay.env_obs_size(env) or out != 2 * env.action_size:
        raise ValueError(
            f"{name}: params for observations [{obs_size}] and {out // 2} actions; env "
            f"{env.name} has [{relay.env_obs_size(env)}] and {env.action_size}"
        )
    make_policy = brax_inference(kind, obs_size, out // 2, hidden, activation, layer_norm)
    key = (kind, obs_size, out // 2, tuple(hidden), activation, layer_norm)
    label = f"{kind}({obs_size}->{'x'.join(map(str, hidden))}->{out // 2}, {activation})"
    pol = brax_agent(make_policy, params, env, name=name, method=kind, key=key, **meta)
    pol.meta["kind"] = dataclasses.replace(pol.meta["kind"], label=label)
    pol.meta.update(hidden=hidden, activation=activation, adapter=kind)
    return pol


def load_brax(
    kind: str, path: str | os.PathLike, env: Env | str, activation: str | None = None
) -> Policy:
    """The agent of a brax params file (`brax.io.model.save_params`; a pickle)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{kind}:{path}: no such file")
    from brax.io import model

    try:
        params = model.load_params(str(path))
    except Exception as e:  # noqa: BLE001 - any unpickling failure: not a params file
        raise ValueError(f"{kind}:{path}: not a brax params file ({e})") from None
    return brax_params_agent(
        kind, params, env, activation=activation, name=path.stem, file=str(path)
    )


# --------------------------------------------------------------------------------------------
# flax


def flax_agent(
    module: Any,
    params: Any,
    env: Env | str,
    *,
    to_action: Callable[[jax.Array], jax.Array] | None = None,
    name: str | None = None,
    method: str = "flax",
    **meta: Any,
) -> Policy:
    """An agent of a flax (linen) module and its params: action = to_action(module.apply(params,
    obs)) (`to_action` default: the output itself; e.g. `lambda y: jnp.tanh(y[:A])` for a
    Gaussian head's mean). Modules of equal configuration (repr) and `to_action` stack."""
    name = name or type(module).__name__

    def act(p: Any, obs: jax.Array) -> jax.Array:
        y = module.apply(p, obs)
        return y if to_action is None else to_action(y)

    key = ("flax", type(module), repr(module), to_action)
    program = ActProgram(f"flax:{type(module).__name__}", act, key)
    return external_policy(program, params, env, name=name, method=method, **meta)


# --------------------------------------------------------------------------------------------
# Agent specs (the CLIs)


def is_spec(text: str | os.PathLike) -> bool:
    """Whether a CLI agent argument names an external agent (see the module docstring), not a
    policy file, directory or zoo spec."""
    s = str(text)
    if s.startswith("zoo:") or os.path.exists(s):
        return False
    if any(s.startswith(k + ":") for k in BRAX_KINDS):
        return True
    return _FACTORY.match(s) is not None


def load_spec(spec: str, env: Env) -> tuple[Policy, str]:
    """(the Policy, its sha256) of an external agent spec, for the env. The sha256 is the
    source's (params file, or module file and function name) combined with the params'."""
    kind, _, rest = str(spec).partition(":")
    if kind in BRAX_KINDS:
        pol = load_brax(kind, rest, env)
        file, file_sha = rest, relay.file_sha256(rest)
        source = file_sha
    else:
        pol, source, file, file_sha = _from_factory(spec, env)
        kind = FACTORY_KIND
    pol.meta.update(source=str(spec), source_kind=kind, source_file=file, source_sha256=file_sha)
    h = hashlib.sha256(f"{source}:{checkpoint.params_sha256(pol)}".encode()).hexdigest()
    return pol, h


def provenance(meta: dict[str, Any], path: str | os.PathLike, sha256: str) -> dict[str, Any]:
    """Where an agent came from, as the CLIs' outputs record it: `kind` (RELAYJAX_KIND, or an
    external spec's: brax-ppo, brax-sac, FACTORY_KIND), `source_file` (the policy file, the brax
    params file, the factory's module) and `source_sha256` (that file's own sha256). `path`
    and `sha256`: the agent's file or spec and its identity (a policy file's sha256 is both)."""
    if not meta.get("external"):
        return {"kind": RELAYJAX_KIND, "source_file": str(path), "source_sha256": sha256}
    return {
        "kind": meta.get("source_kind", "external"),
        "source_file": meta.get("source_file"),
        "source_sha256": meta.get("source_sha256"),
    }


def _from_factory(spec: str, env: Env) -> tuple[Policy, str, str | None, str | None]:
    """(the factory's Policy, its source id, its module's file and that file's sha256; None
    for a module without a file)."""
    m = _FACTORY.match(spec)
    if m is None:
        raise ValueError(f"{spec}: not MODULE:FUNCTION or FILE.py:FUNCTION")
    mod_name, fn_name = m["mod"], m["fn"]
    try:
        if mod_name.endswith(".py"):
            if not os.path.isfile(mod_name):
                raise FileNotFoundError(f"{spec}: no such file {mod_name}")
            name = "relayjax_agent_" + re.sub(r"\W", "_", Path(mod_name).stem)
            loader = importlib.util.spec_from_file_location(name, mod_name)
            module = importlib.util.module_from_spec(loader)
            loader.loader.exec_module(module)
        else:
            if "" not in sys.path and os.getcwd() not in sys.path:
                sys.path.insert(0, os.getcwd())  # as `python -m` would: the cwd's modules
            module = importlib.import_module(mod_name)
    except ImportError as e:
        raise ValueError(f"{spec}: cannot import {mod_name} ({e})") from None
    factory = getattr(module, fn_name, None)
    if not callable(factory):
        raise ValueError(f"{spec}: {mod_name} has no function {fn_name}")
    made = factory(env)
    prov = {"file": getattr(module, "__file__", None), "factory": spec}
    if isinstance(made, Policy):
        pol = made
        pol.meta.update({k: v for k, v in prov.items() if k not in pol.meta})
    elif isinstance(made, tuple) and len(made) == 2 and callable(made[0]):
        pol = act_agent(made[0], env, made[1], name=fn_name, **prov)
    elif callable(made):
        pol = act_agent(made, env, name=fn_name, **prov)
    else:
        raise ValueError(
            f"{spec}: the factory returned {type(made).__name__}; allowed: act, (act, params) "
            "or a Policy (relayjax.external's adapters)"
        )
    file = prov["file"]
    file_sha = relay.file_sha256(file) if file and os.path.isfile(file) else None
    return pol, f"{file_sha or spec}:{fn_name}", file, file_sha
