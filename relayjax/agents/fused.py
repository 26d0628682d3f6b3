"""The fused off-policy update's building blocks: the same math as the plain SAC / TD3 update in
fewer, larger XLA kernels (on a GPU the plain update is a chain of tiny launch-bound kernels).

Levers (each an `OffPolicyConfig` field, see `relayjax.agents.offpolicy`):

- `ensemble_critic`: the twin Q networks as one ensemble, their parameters stacked on a leading
  axis [2, ...]: each layer is one matmul for both heads (the first, whose input both heads
  share, a plain matmul against the [in, 2, out] kernels; the others one batched matmul) instead
  of one per head.
- `fused_optimizer`: one Adam step over one flat vector per group of parameters updated at the
  same point of the update (SAC: the critic; then actor + log-temperature; TD3: critic; actor),
  and one polyak step over one flat vector of all target parameters, instead of one elementwise
  kernel per parameter array. Adam's per-parameter math is optax.adam's, operation for operation
  (moments, per-network step count and bias correction, learning rate per network).
- `fused_actor_pass` (SAC): one actor forward over [next_obs; obs] for both the critic target's
  a' ~ pi(s') and the policy loss (the same actor params); the policy gradient flows back
  through the obs half (a zero cotangent on the other).
- `update_unroll` (existing): unrolls the scan over the updates; the fused carry unrolls too.
- `matmul_precision`: the precision of every matmul of the update ('default' = jax's own,
  which is what the plain update uses; on recent NVIDIA GPUs that default may already be TF32).

The learner state keeps its layout (TwinQ's q0 / q1 trees, one optax.adam state per network),
so checkpoints, exported policies and value functions are unchanged: `sac` / `td3` convert to the
fused layout once per `update` call (once per vectorised step, i.e. per updates_per_step
updates) and back. The fused update equals the plain one to float32 rounding: the same products
and sums, only grouped into other kernels (a batched matmul may sum in another order), which
tests/test_fused.py bounds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from relayjax import networks

ADAM_B1, ADAM_B2, ADAM_EPS = 0.9, 0.999, 1e-8  # optax.adam's defaults, which the plain path uses
PRECISIONS = ("default", "highest", "float32", "high", "tensorfloat32", "bfloat16")


def check_precision(name: str) -> str:
    if name not in PRECISIONS:
        raise ValueError(f"matmul_precision must be one of {', '.join(PRECISIONS)}, got {name!r}")
    return name


def precision_scope(name: str):
    """A context for tracing an update under matmul precision `name` ('default': no change)."""
    check_precision(name)
    if name == "default":
        return _NullScope()
    return jax.default_matmul_precision(name)


class _NullScope:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


# --------------------------------------------------------------------------------------------
# The twin critic as one ensemble


def stack_heads(critic: Any) -> Any:
    """TwinQ params {'params': {'q0': T, 'q1': T}} -> one tree T with leaves [n_heads, ...]."""
    heads = critic["params"]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *(heads[f"q{i}"] for i in range(len(heads))))


def unstack_heads(stacked: Any) -> Any:
    """The inverse of `stack_heads`."""
    n = jax.tree.leaves(stacked)[0].shape[0]
    return {"params": {f"q{i}": jax.tree.map(lambda x, i=i: x[i], stacked) for i in range(n)}}


def ensemble_q(stacked: Any, obs: jax.Array, action: jax.Array, activation: str) -> jax.Array:
    """Q of every head of stacked TwinQ params (`stack_heads`) at (obs [B, O], action [B, A])
    -> [B, n_heads], the same numbers as `networks.TwinQ.apply` on the unstacked params."""
    act = networks.ACTIVATIONS[activation]
    layers = [stacked[f"Dense_{i}"] for i in range(len(stacked))]
    x = jnp.concatenate([obs, action], -1)
    for i, layer in enumerate(layers):
        if i == 0:  # one input for all heads: one matmul against the heads' kernels side by side
            x = jnp.einsum("bi,kio->kbo", x, layer["kernel"])
        else:
            x = jnp.einsum("kbi,kio->kbo", x, layer["kernel"])
        x = x + layer["bias"][:, None, :]
        if i < len(layers) - 1:
            x = act(x)
    return jnp.moveaxis(x[..., 0], 0, -1)


# --------------------------------------------------------------------------------------------
# Adam and polyak over flat vectors


class FlatAdam(NamedTuple):
    """optax.adam's state for a group of networks, their moments in one flat vector."""

    count: jax.Array  # int32 [n_networks]: each network's own step count, as optax keeps it
    mu: jax.Array  # [P] float32, the networks' first moments raveled one after another
    nu: jax.Array  # [P]


def adam_to_flat(states: Sequence[Any]) -> FlatAdam:
    """optax.adam states (ScaleByAdamState, EmptyState), one per network -> FlatAdam."""
    counts = jnp.stack([jnp.asarray(s[0].count, jnp.int32) for s in states])
    mu = ravel_all([s[0].mu for s in states])
    nu = ravel_all([s[0].nu for s in states])
    return FlatAdam(counts, mu, nu)


def adam_from_flat(flat: FlatAdam, templates: Sequence[Any]) -> tuple[Any, ...]:
    """The inverse of `adam_to_flat`; `templates` are the original states (their structure)."""
    mus = unravel_all(flat.mu, [t[0].mu for t in templates])
    nus = unravel_all(flat.nu, [t[0].nu for t in templates])
    out = []
    for i, (t, mu, nu) in enumerate(zip(templates, mus, nus, strict=True)):
        out.append((t[0]._replace(count=flat.count[i], mu=mu, nu=nu), *t[1:]))
    return tuple(out)


def shapes(tree: Any) -> Any:
    """A tree's leaves as ShapeDtypeStructs: a template for `unravel_all`."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), tree)


def ravel_all(trees: Sequence[Any]) -> jax.Array:
    """Trees -> one flat vector [P] of their leaves in jax.tree.leaves order, tree after tree."""
    return jnp.concatenate([jnp.ravel(x) for t in trees for x in jax.tree.leaves(t)])


def unravel_all(flat: jax.Array, templates: Sequence[Any]) -> list[Any]:
    """Split flat [P] into trees shaped like `templates` (P = their sizes summed)."""
    out, start = [], 0
    for t in templates:
        leaves, treedef = jax.tree.flatten(t)
        parts = []
        for x in leaves:
            n = math.prod(x.shape)
            parts.append(flat[start : start + n].reshape(x.shape))
            start += n
        out.append(jax.tree.unflatten(treedef, parts))
    if start != flat.shape[0]:
        raise ValueError(f"flat vector has {flat.shape[0]} entries, the templates {start}")
    return out


def _segments(sizes: Sequence[int], values: Sequence[jax.Array]) -> jax.Array:
    """One value per network broadcast over its entries -> [P] (fused into the consumer)."""
    return jnp.concatenate([jnp.broadcast_to(v, (n,)) for v, n in zip(values, sizes, strict=True)])


def tree_size(tree: Any) -> int:
    return sum(math.prod(x.shape) for x in jax.tree.leaves(tree))


def flat_adam_step(
    g: jax.Array, p: jax.Array, state: FlatAdam, sizes: Sequence[int], lrs: Sequence[float]
) -> tuple[jax.Array, FlatAdam]:
    """optax.adam(lrs[i]) on each network i of the flat params p [P] (network i: the next
    sizes[i] entries) with flat gradient g [P], as one elementwise step over all of them."""
    mu = (1 - ADAM_B1) * g + ADAM_B1 * state.mu
    nu = (1 - ADAM_B2) * (g**2) + ADAM_B2 * state.nu
    count = optax.safe_increment(state.count)
    # per network, exactly optax's bias correction: 1 - decay**count, in float32
    bc1 = _segments(sizes, [1 - ADAM_B1 ** count[i] for i in range(len(sizes))])
    bc2 = _segments(sizes, [1 - ADAM_B2 ** count[i] for i in range(len(sizes))])
    mu_hat = mu / bc1.astype(mu.dtype)
    nu_hat = nu / bc2.astype(nu.dtype)
    upd = mu_hat / (jnp.sqrt(nu_hat + 0.0) + ADAM_EPS)
    step = _segments(sizes, [jnp.asarray(-1 * lr, jnp.float32) for lr in lrs])
    return jnp.asarray(p + step * upd).astype(p.dtype), FlatAdam(count, mu, nu)


class Group(NamedTuple):
    """Networks that one Adam step updates (SAC: the critic; actor + log-temperature): their
    params and optimiser state, as one flat vector and a FlatAdam (`fused_optimizer`) or as a
    tuple of trees and a tuple of optax.adam states. `templates` (the trees, shapes only
    matter) go beside it as a static argument."""

    params: Any
    opt: Any


def group_init(flat: bool, params: Sequence[Any], opts: Sequence[Any]) -> Group:
    if flat:
        return Group(ravel_all(params), adam_to_flat(opts))
    return Group(tuple(params), tuple(opts))


def group_params(flat: bool, g: Group, templates: Sequence[Any]) -> list[Any]:
    """The group's networks as trees (slices of the flat vector, which XLA fuses into their
    consumers where it can)."""
    return unravel_all(g.params, templates) if flat else list(g.params)


def group_adam(
    flat: bool, g: Group, grads: Sequence[Any], templates: Sequence[Any], lrs: Sequence[float]
) -> Group:
    """One Adam step of every network of the group, network i at learning rate lrs[i]."""
    if flat:
        sizes = [tree_size(t) for t in templates]
        p, opt = flat_adam_step(ravel_all(grads), g.params, g.opt, sizes, lrs)
        return Group(p, opt)
    new_p, new_s = [], []
    for grad, p, s, lr in zip(grads, g.params, g.opt, lrs, strict=True):
        upd, s = optax.adam(lr).update(grad, s, p)
        new_p.append(optax.apply_updates(p, upd))
        new_s.append(s)
    return Group(tuple(new_p), tuple(new_s))


def group_export(
    flat: bool, g: Group, templates: Sequence[Any], opt_templates: Sequence[Any]
) -> tuple[list[Any], tuple[Any, ...]]:
    """The inverse of `group_init`: (params trees, optax states)."""
    if flat:
        return unravel_all(g.params, templates), adam_from_flat(g.opt, opt_templates)
    return list(g.params), tuple(g.opt)


def targets_init(flat: bool, targets: Sequence[Any]) -> Any:
    """Target networks, flat (`fused_optimizer`) or as a tuple of trees."""
    return ravel_all(targets) if flat else tuple(targets)


def targets_trees(flat: bool, t: Any, templates: Sequence[Any]) -> list[Any]:
    return unravel_all(t, templates) if flat else list(t)


def polyak_targets(flat: bool, t: Any, groups: Sequence[Group], polyak: float) -> Any:
    """target <- polyak * target + (1 - polyak) * online, the online networks being those of
    `groups` in order (as `targets_init` was given their targets); one elementwise step when
    flat."""
    if flat:
        return polyak * t + (1.0 - polyak) * jnp.concatenate([g.params for g in groups])
    online = [p for g in groups for p in g.params]
    return tuple(
        jax.tree.map(lambda a, b: polyak * a + (1.0 - polyak) * b, x, o)
        for x, o in zip(t, online, strict=True)
    )


class Layout(NamedTuple):
    """Static templates (shapes) of a fused carry's networks, to read its flat vectors."""

    critic: tuple[Any, ...]
    actor: tuple[Any, ...]


def critic_in(ensemble: bool, critic: Any, target: Any, opt: Any) -> tuple[Any, Any, Any]:
    """(critic, target critic, critic optax state) in the fused layout: heads stacked if
    `ensemble`, else as they are."""
    if not ensemble:
        return critic, target, opt
    return stack_heads(critic), stack_heads(target), stack_adam(opt)


def critic_out(ensemble: bool, critic: Any, target: Any, opt: Any) -> tuple[Any, Any, Any]:
    """The inverse of `critic_in`."""
    if not ensemble:
        return critic, target, opt
    return unstack_heads(critic), unstack_heads(target), unstack_adam(opt)


def stack_adam(state: Any) -> Any:
    """An optax.adam state of TwinQ params -> the same state of the stacked params."""
    return (state[0]._replace(mu=stack_heads(state[0].mu), nu=stack_heads(state[0].nu)), *state[1:])


def unstack_adam(state: Any) -> Any:
    return (
        state[0]._replace(mu=unstack_heads(state[0].mu), nu=unstack_heads(state[0].nu)),
        *state[1:],
    )
