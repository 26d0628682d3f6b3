"""Stopping a run cleanly between chunks: a wall-time budget, and SIGTERM / SIGINT.

Both stop the way `StopTraining` does: the chunk just played is checkpointed, with the
buffers where the run keeps them, so `--resume` goes on from it and loses nothing. A kill
(SIGKILL, a machine taken back) loses what came after the last periodic checkpoint instead,
and one during the final export leaves a run that `--resume` only exports. Batch schedulers
send SIGTERM some time before they kill; a budget shorter than the allocation avoids even that.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable
from types import FrameType
from typing import Any

from relayjax.train.loop import StopTraining

EXIT_STOPPED = 3  # the study's code for "budget reached, run the same command again"
RESERVE_S = 15.0  # left at the end of a budget for the final checkpoint and the summary

Callback = Callable[[dict[str, Any]], None]


def stop_before(
    left: Callable[[], float],
    what: str = "training",
    now: Callable[[], float] = time.monotonic,
    exc: type[StopTraining] = StopTraining,
    guess_s: float = 0.0,
) -> Callback:
    """A per-chunk callback that raises `exc` once the next chunk and the checkpoint after it
    might not end within `left()` seconds: the margin is two of the longest chunk seen between
    two calls (an evaluation makes a chunk several times longer, and the next one may hold an
    evaluation) plus 10 s; `guess_s` stands for that chunk until one has been timed."""
    seen: dict[str, float] = {}

    def callback(info: dict[str, Any]) -> None:
        t = now()
        if "prev" in seen:
            seen["longest"] = max(seen.get("longest", 0.0), t - seen["prev"])
        seen["prev"] = t
        if left() < 2.0 * seen.get("longest", guess_s) + 10.0:
            raise exc(f"{what} stopped at chunk {info['chunk']}")

    return callback


def budget_callback(budget_s: float, now: Callable[[], float] = time.monotonic) -> Callback:
    """`stop_before` for a budget of `budget_s` seconds of wall time from now, `RESERVE_S` of
    it kept back."""
    if not budget_s > 0:
        raise ValueError(f"--budget-s must be a positive number of seconds, got {budget_s}")
    t0 = now()
    return stop_before(lambda: budget_s - RESERVE_S - (now() - t0), now=now)


class SignalStop:
    """While entered, the first SIGTERM or SIGINT asks the run to stop after the chunk in play
    (its callback raises StopTraining there); a second SIGINT stops it at once, as Ctrl-C
    always does. The handlers before are put back on exit. Main thread only (Python's rule
    for signal handlers); elsewhere it does nothing."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self) -> None:
        self.received: str | None = None
        self._before: dict[int, Any] = {}

    def __enter__(self) -> SignalStop:
        try:
            self._before = {s: signal.signal(s, self._on_signal) for s in self.SIGNALS}
        except ValueError:  # not the main thread
            self._before = {}
        return self

    def __exit__(self, *exc: Any) -> None:
        for s, handler in self._before.items():
            signal.signal(s, handler)
        self._before = {}

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if self.received is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.received = name
        print(
            f"\n{name}: stopping after this chunk, checkpointed (Ctrl-C again: stop now)",
            file=sys.stderr,
        )

    def callback(self, info: dict[str, Any]) -> None:
        if self.received is not None:
            raise StopTraining(f"training stopped at chunk {info['chunk']} by {self.received}")


def chain(*callbacks: Callback | None) -> Callback | None:
    """One callback calling each given one in order (None where none is given)."""
    given = [cb for cb in callbacks if cb is not None]
    if not given:
        return None

    def callback(info: dict[str, Any]) -> None:
        for cb in given:
            cb(info)

    return callback
