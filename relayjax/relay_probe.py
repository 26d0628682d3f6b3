"""Relay failure during training: the learner's failure rate on a fixed set of states, measured
at each of the run's evaluations (`train --relay-states FILE...`).

The states are those of one or more state files (relayjax's, e.g. a relay matrix's
`states/*.npz` or `zoo:ENV[/METHOD]`, or the neutral format of relayjax.statefile), all of
them, at most `max_states` (a fixed, seeded subset). At each evaluation every seed's
deterministic policy takes over from every state and plays L steps (`--relay-length`, default
the first state file's protocol L, else 500) through `relay.relay_evaluate`, the kernel of
relay evaluation. Logged per seed, beside the ordinary evaluation: `eval_relay_failure_rate`
(fraction of states with a termination within L steps) and `eval_relay_return` (mean L-step
return), in metrics.jsonl, TensorBoard (eval/) and learning_curve.png.

Cost per evaluation: seeds x states x L env steps, in one batch (20 states, 5 seeds, L = 500:
50k steps, one relay program compiled once per run); run where the evaluations run, on the
device.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from relayjax import checkpoint, relay, statefile
from relayjax.checkpoint import PolicyStack
from relayjax.envs import Env, Snapshot
from relayjax.zoo import specs as zoo

DEFAULT_LENGTH = 500


@dataclasses.dataclass(frozen=True)
class RelayProbe:
    """A fixed state set and L for measuring relay failure during training."""

    files: tuple[str, ...]
    length: int
    snapshots: Snapshot = dataclasses.field(compare=False, repr=False)  # numpy leaves, [N]

    def __len__(self) -> int:
        return len(self.snapshots)

    @classmethod
    def from_files(
        cls,
        env: Env,
        files: Sequence[str | os.PathLike],
        length: int | None = None,
        max_states: int | None = None,
        seed: int = 0,
    ) -> RelayProbe:
        """The states of `files` (either format, checked against the env)."""
        paths = zoo.expand_state_files(files)
        if not paths:
            raise ValueError("--relay-states: no state files")
        parts = [statefile.load_any(p, env) for p in paths]
        snaps = jax.tree.map(lambda *x: np.concatenate([np.asarray(a) for a in x]), *parts)
        if length is None:
            first = None if statefile.is_neutral(paths[0]) else relay.load_states(paths[0])
            length = (first.meta.get("protocol") or {}).get("length") if first else None
            length = int(length or DEFAULT_LENGTH)
        if not 1 <= length <= env.episode_length:
            raise ValueError(f"--relay-length {length}; allowed: 1 .. {env.episode_length}")
        if max_states is not None and len(snaps) > max_states:
            idx = np.sort(np.random.default_rng(seed).choice(len(snaps), max_states, False))
            snaps = snaps.take(idx)
        return cls(tuple(str(p) for p in paths), int(length), snaps)

    def measure(self, env: Env, arch: tuple, params: Any, normalizer: Any) -> dict[str, Any]:
        """Each seed's (params / normalizer stacked [S], architecture `arch`) failure rate and
        mean return from the states: {"eval_relay_failure_rate": [S], "eval_relay_return": [S]}."""
        meta = dict(zip(checkpoint.ARCH_KEYS, arch, strict=True))
        s = int(jax.tree.leaves(params)[0].shape[0])
        stack = PolicyStack(meta, [str(i) for i in range(s)], params, normalizer, None)
        res = relay.relay_evaluate(stack, self.snapshots, self.length, env=env, checkpoints=())
        return {
            "eval_relay_failure_rate": [float(x) for x in res.failed().mean(-1)],
            "eval_relay_return": [float(x) for x in res.returns().mean(-1)],
        }
