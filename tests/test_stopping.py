"""relayjax.train.stopping: the budget's stop rule on a hand-made clock, and the signal
handler's stop after the chunk in play (the CLI end to end: tests/test_train_cli.py)."""

from __future__ import annotations

import os
import signal

import pytest

from relayjax import train
from relayjax.train import stopping


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_budget_stops_when_the_next_chunk_might_not_fit():
    clock = FakeClock()
    cb = stopping.budget_callback(100.0, now=clock)  # 100 - 15 reserved = 85 s to use
    clock.t = 40.0
    cb({"chunk": 1})  # the first chunk (compile included) is not a measure of the next
    clock.t = 50.0
    cb({"chunk": 2})  # 35 s left against 2 x 10 + 10 = 30: go on
    clock.t = 60.0
    with pytest.raises(train.StopTraining, match="stopped at chunk 3"):
        cb({"chunk": 3})  # 25 s left against 30


def test_a_guess_stands_for_the_chunk_until_one_is_timed():
    clock = FakeClock()
    cb = stopping.stop_before(lambda: 50.0 - clock.t, now=clock, guess_s=25.0)
    with pytest.raises(train.StopTraining):
        cb({"chunk": 1})  # 50 s left against 2 x 25 + 10


@pytest.mark.parametrize("bad", [0.0, -5.0, float("nan")])
def test_a_budget_must_be_positive(bad):
    with pytest.raises(ValueError, match="--budget-s must be a positive number"):
        stopping.budget_callback(bad)


def test_sigterm_stops_after_the_chunk_in_play_and_handlers_come_back():
    before = signal.getsignal(signal.SIGTERM)
    with stopping.SignalStop() as stop:
        stop.callback({"chunk": 1})  # nothing received yet
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.received == "SIGTERM"
        with pytest.raises(train.StopTraining, match="chunk 2 by SIGTERM"):
            stop.callback({"chunk": 2})
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_second_ctrl_c_stops_at_once():
    with stopping.SignalStop() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.received == "SIGINT"
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)


def test_chain_calls_each_callback_in_order():
    seen = []
    cb = stopping.chain(None, lambda info: seen.append(("a", info["chunk"])), None)
    cb({"chunk": 4})
    assert seen == [("a", 4)]
    assert stopping.chain(None, None) is None
