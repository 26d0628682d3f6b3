"""`RelayResult`: the outcomes of L-step relay runs from given states (numpy arrays)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np


@dataclasses.dataclass
class RelayResult:
    """Outcomes of L-step runs from given states, numpy arrays. Leading axes `...` are [P]
    (agents) for `relay_evaluate`, none for one agent's row (`result[i]`).

    terminated      [..., N] bool   terminated within L steps (the paper's failure)
    length          [..., N] int32  step (1..L) of the first termination, L where none
    ret             [..., N] f32    L-step return, up to termination
    ret_at          [..., C, N] f32 return over the first c steps (c in `checkpoints`), up to
                                    termination
    ret_through_at  [..., C, N] f32 the same, playing on through terminations (appendix variant)
    """

    terminated: np.ndarray
    length: np.ndarray
    ret: np.ndarray
    ret_at: np.ndarray
    ret_through_at: np.ndarray
    checkpoints: tuple[int, ...]

    @property
    def num_steps(self) -> int:
        return max(self.checkpoints)

    @property
    def failure_step(self) -> np.ndarray:
        """Step (1..L) of the first termination, -1 where the run did not terminate."""
        return np.where(self.terminated, self.length, -1)

    def __getitem__(self, i: Any) -> RelayResult:
        """The rows of agent(s) i (indexing the leading agent axis)."""
        f = lambda x: x[i]  # noqa: E731
        return dataclasses.replace(self, **{k: f(getattr(self, k)) for k in _RESULT_ARRAYS})

    def select(self, idx: Any) -> RelayResult:
        """The results on states `idx` (indexing the last, state axis)."""
        f = lambda x: x[..., idx]  # noqa: E731
        return dataclasses.replace(self, **{k: f(getattr(self, k)) for k in _RESULT_ARRAYS})

    def _cp(self, steps: int | None) -> int:
        steps = self.num_steps if steps is None else int(steps)
        if steps not in self.checkpoints:
            raise ValueError(f"returns recorded at {self.checkpoints} steps, not at {steps}")
        return self.checkpoints.index(steps)

    def failed(self, steps: int | None = None) -> np.ndarray:
        """[..., N] bool: terminated within `steps` (any L' <= L; default L) steps."""
        steps = self.num_steps if steps is None else int(steps)
        if not 1 <= steps <= self.num_steps:
            raise ValueError(f"steps = {steps}; allowed: 1 .. {self.num_steps}")
        return self.terminated & (self.length <= steps)

    def returns(self, steps: int | None = None) -> np.ndarray:
        """[..., N]: return over the first `steps` steps (a checkpoint), up to termination."""
        return self.ret_at[..., self._cp(steps), :]

    def returns_through(self, steps: int | None = None) -> np.ndarray:
        """[..., N]: return over the first `steps` steps, playing on through terminations."""
        return self.ret_through_at[..., self._cp(steps), :]

    def failed_by_return(self, threshold: float, steps: int | None = None) -> np.ndarray:
        """[..., N] bool: appendix variant, the return playing on through terminations over
        `steps` (default L) steps is below `threshold`."""
        return self.returns_through(steps) < threshold

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        return {prefix + k: np.asarray(getattr(self, k)) for k in _RESULT_ARRAYS}

    @classmethod
    def from_arrays(cls, arrays: Any, checkpoints: Sequence[int], prefix: str = "") -> RelayResult:
        return cls(
            **{k: np.asarray(arrays[prefix + k]) for k in _RESULT_ARRAYS},
            checkpoints=tuple(int(c) for c in checkpoints),
        )

    @classmethod
    def concatenate(cls, parts: Sequence[RelayResult], axis: str = "agents") -> RelayResult:
        """Join results along the agent axis (`axis='agents'`) or the state axis ('states')."""
        if axis not in ("agents", "states"):
            raise ValueError(f"axis = {axis!r}; allowed: 'agents', 'states'")
        cps = parts[0].checkpoints
        out = {}
        for k in _RESULT_ARRAYS:
            xs = [getattr(p, k) for p in parts]
            out[k] = np.concatenate(xs, 0 if axis == "agents" else -1)
        return cls(**out, checkpoints=cps)


_RESULT_ARRAYS = ("terminated", "length", "ret", "ret_at", "ret_through_at")
