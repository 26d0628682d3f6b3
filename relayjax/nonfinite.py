"""Training that watches its own numbers: a NaN or an infinity in a seed's losses, gradient norms
or parameters is found in the chunk it appears in, never trained on silently or exported.

After every chunk the trainer asks `finite_flags` of the seeds' exports (policy, normaliser,
critic: a NaN gradient shows up there one update later, whatever the algorithm reports) and reads
the chunk's loss and gradient-norm metrics (`is_watched`). A seed with a non-finite one either
stops the run (`stop`, the default: nothing of that chunk is checkpointed, so the last checkpoint
is finite) or is dropped and the rest go on (`drop`: it is not exported, and summary.json says
why). In metrics.jsonl a watched value is `null` where no update has happened yet and the string
"nan" / "inf" / "-inf" where it was not finite (`read_value` turns those back into floats).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

MODES = ("stop", "drop")
PARTS = ("policy", "normalizer", "critic")  # `finite_flags` keys, for the ExportParts' trees
_SAC_WATCHED = ("alpha", "q_mean", "entropy")
_WORDS = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


class NonFiniteError(ValueError):
    """A seed's training went non-finite (the message names the seed, step and quantity)."""


def is_watched(key: str) -> bool:
    """Metrics whose non-finite value means the training broke (not "no data"): losses,
    gradient norms, SAC's temperature, Q estimate and entropy. Others (source pool ratios,
    returns of no episode) are NaN where there is nothing to measure."""
    return "loss" in key or key.endswith("grad_norm") or key in _SAC_WATCHED


def finite_flags(parts: Any) -> dict[str, jax.Array]:
    """{part: bool [N]} for the stacked export `parts` (an `agents.base.ExportParts` of a
    population state, leading seed axis): whether each seed's policy params, normaliser and
    critic are all finite. Traceable (the trainer jits it)."""
    out = {}
    for name, tree in zip(PARTS, (parts.params, parts.normalizer, parts.critic), strict=True):
        leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
        if leaves:
            per_leaf = [jnp.isfinite(x.reshape(x.shape[0], -1)).all(axis=1) for x in leaves]
            out[name] = jnp.stack(per_leaf).all(axis=0)
    return out


def mark_rows(rows: list[dict[str, Any]]) -> None:
    """In place, each row's watched metrics: None where no update has happened in its chunk
    (`update_iters` 0), the word "nan" / "inf" / "-inf" where not finite."""
    for r in rows:
        no_update = r.get("update_iters") == 0
        for k, v in r.items():
            if is_watched(k) and isinstance(v, float) and not math.isfinite(v):
                r[k] = None if no_update else str(v)


def read_value(v: Any) -> Any:
    """A metrics.jsonl value as logged by `mark_rows`: the words back to floats."""
    return _WORDS.get(v, v) if isinstance(v, str) else v


def problems(row: dict[str, Any], flags: dict[str, bool]) -> list[str]:
    """What is not finite in one seed's marked chunk row and finiteness `flags` (`finite_flags`
    for that seed), e.g. ["actor_loss = nan", "policy parameters"]; empty if all is well."""
    bad = [f"{k} = {v}" for k, v in row.items() if is_watched(k) and isinstance(v, str)]
    return bad + [f"{name} parameters" for name, ok in flags.items() if not bool(ok)]


def describe(seed: int, step: int, chunk: int, what: list[str]) -> str:
    """One line naming the seed, the step and the quantities."""
    return f"seed {seed} went non-finite by step {step} (chunk {chunk}): {', '.join(what)}"
