"""The wall-time budget of one call (--budget-s): when a stage may start, when one stops."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from relayjax.train import StopTraining
from relayjax.train.stopping import stop_before

EXIT_BUDGET = 3
BUDGET_MESSAGE = "budget reached; rerun the same command to continue"
# Conservative minimum seconds a stage needs to be worth starting (compile plus some progress);
# training and relay evaluation stop inside when time is up, so this is not their full length.
# State generation cannot stop inside: relay_matrix gets STATES_S more per stranger without one.
STAGE_ESTIMATE_S = {"train": 120.0, "matrix": 120.0, "analysis": 60.0}
STATES_S = 5.0
RESERVE_S = 15.0  # kept back at the end for tables, study.md and the bundle
CALL_SHARE = 0.8  # of a call's --budget-s: the most one stage is expected to use of a call


class BudgetReached(StopTraining):
    """Raised inside a stage (a training callback, a relay pair hook) when time is up. From a
    training callback it is train's StopTraining: the run checkpoints the chunk just played
    before it stops, so the next call resumes from there."""


class Clock:
    """Wall time of this call against --budget-s (None: no budget)."""

    def __init__(
        self,
        budget_s: float | None,
        checkpoint_s: float,
        now: Callable[[], float] = time.monotonic,
    ):
        self.now = now  # seconds; a test's own clock
        self.t0 = now()
        self.budget_s = budget_s
        self.checkpoint_s = checkpoint_s

    def elapsed(self) -> float:
        return self.now() - self.t0

    def left(self) -> float:
        if self.budget_s is None:
            return math.inf
        return self.budget_s - RESERVE_S - self.elapsed()

    def check(self, stage: str, estimate_s: float) -> None:
        """Raise BudgetReached unless a stage of about `estimate_s` seconds should start now."""
        if self.budget_s is None:
            return
        need = self.start_needs(estimate_s)
        if self.elapsed() + need > self.budget_s:
            raise BudgetReached(
                f"{stage} needs about {need:.0f} s to start; {self.elapsed():.0f} of "
                f"{self.budget_s:.0f} s used"
            )

    def start_needs(self, estimate_s: float) -> float:
        """Seconds a stage of `estimate_s` should have left in this call to start now. One
        that fits a call (at most `CALL_SHARE` of the budget) needs all of it. One longer than
        that is split over calls whatever happens (k calls from a fresh one, k = ceil(estimate
        / cap)); started in this call's last t seconds it takes no more pieces than from a
        fresh call where the rest fits k - 1 calls, t >= estimate - (k - 1) cap: so it starts
        in the tail of a call instead of leaving that idle (a split off-policy run loses its
        replay buffer at each piece, so the number of pieces is what is kept). Never less than
        a short stage's estimate: a tail shorter than a start-up is not worth a piece."""
        assert self.budget_s is not None
        cap = CALL_SHARE * self.budget_s
        if estimate_s <= cap or cap <= 0:
            return estimate_s
        calls = math.ceil(estimate_s / cap)
        return min(cap, max(STAGE_ESTIMATE_S["train"], estimate_s - (calls - 1) * cap))

    def train_callback(self, run_dir: Path) -> Callable[[dict[str, Any]], None] | None:
        """train.py's per-chunk callback: stop once the next chunk might not end in time. The
        stop is train's StopTraining, so the chunk just played is checkpointed and nothing is
        lost (the periodic checkpoints only guard against a kill)."""
        if self.budget_s is None:
            return None
        return stop_before(
            self.left,
            f"training {run_dir.name}",
            now=self.now,
            exc=BudgetReached,
            guess_s=0.25 * self.checkpoint_s,
        )

    def pair_callback(self) -> Callable[[str, str], None] | None:
        if self.budget_s is None:
            return None

        def cb(stranger: str, test: str) -> None:
            if self.left() <= 0:
                raise BudgetReached(f"relay matrix stopped after pair ({stranger}, {test})")

        return cb
