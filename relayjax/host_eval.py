"""Training's ordinary evaluations on the host's CPU, beside the accelerator's training.

An evaluation plays E episodes of up to 1000 steps from d0 with each seed's deterministic
policy. On a GPU that is 1000 sequential MJX steps of a small batch (5 seeds x 16 episodes):
latency-bound, about 15 s on an H100 or H200 for Walker2d, during which the card trains
nothing; a 2M-step SAC run there spent a fifth of its wall time in its 11 evaluations. Here
the policy's parameters are copied to the host when the evaluation is due, and the same
evaluation, built around an env made on the host (`relayjax.train.host_eval_program`), plays
there in a background thread while the accelerator goes on training; the results are logged
when they arrive, as rows of their own at the step the parameters were taken. The run's last
evaluation, the one its export and summary.json report, still plays on the device and is
waited for.

Off by default (`train --eval-on-host on`): on the GPU hosts timed it does not pay. MJX on a
CPU plays that evaluation far slower than the card: 82 s (the first, with its CPU compile,
115 s) on an H200 host's 16 cores against 15 s on the card (Walker2d TD3, 2026-12-23,
docs/results.md), longer than the ~50 s of training between two evaluations, so the
training waited for it at the next evaluation and at each checkpoint. It pays only where the
host plays an evaluation in less than that interval.

One evaluation is in flight at a time: one that falls due while the last is still playing
waits for it, and so does a checkpoint (which then holds every evaluation it has started), so
a host slower than the interval between evaluations gives back part of the gain (the first
of a process also waits for its CPU compile). One that fails (a device this JAX cannot place
the program on, say) turns the run's evaluations back onto the device. The numbers are the
CPU's: on another backend the same episodes round differently, so curves of on-host and
on-device evaluations need not agree to the last digit. On a CPU-only machine the host is the
device (`--eval-on-host on` moves the evaluations to a thread, which a spare core can play
beside the training).
"""

from __future__ import annotations

import concurrent.futures
import threading
from collections.abc import Callable
from typing import Any

import jax
import numpy as np


def host_device() -> jax.Device | None:
    """The host's first CPU device; None where JAX has no CPU backend (JAX_PLATFORMS=cuda)."""
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return None


class HostEval:
    """Evaluations of exported policies on `device` (the host CPU), one at a time, in a
    background thread.

    The thread is not a daemon: the process's exit waits for an evaluation abandoned by
    `close(wait=False)` (a run stopped by an error, say) to end, at most one evaluation's
    time. A daemon thread would be killed where the interpreter exit finds it, and when that
    is inside JAX's C++ code the process aborts (SIGABRT, "FATAL: exception not rethrown")
    instead of exiting with its own code."""

    def __init__(self, device: jax.Device):
        self.device = device
        self._pending: tuple[concurrent.futures.Future, dict[str, Any]] | None = None

    @property
    def busy(self) -> bool:
        return self._pending is not None

    def submit(
        self,
        program: Callable[..., dict[str, Any]],
        params: Any,
        normalizer: Any,
        keys: jax.Array,
        tag: dict[str, Any],
    ) -> None:
        """Start program(params, normalizer, keys) -> {metric: [N]} (jitted: it runs where its
        inputs are committed, here the host). The inputs are copied off the accelerator before
        this returns, so the training state they came from may be donated right after. `tag`
        comes back with the results (e.g. the step and chunk the parameters are from)."""
        if self._pending is not None:
            raise RuntimeError("an evaluation is still in flight; collect it first")
        host = jax.device_get((params, normalizer, keys))

        future: concurrent.futures.Future = concurrent.futures.Future()

        def work() -> None:
            try:
                # arrays the tracing makes go to the host too (JAX's default device is per thread)
                with jax.default_device(self.device):
                    future.set_result(jax.device_get(program(*jax.device_put(host, self.device))))
            except BaseException as e:  # raised in the caller by `collect`
                future.set_exception(e)

        threading.Thread(target=work, name="relayjax-eval", daemon=False).start()
        self._pending = (future, tag)

    def collect(self, wait: bool = False) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
        """The finished evaluation's (results, tag), or None while it plays (and `wait` is
        off) or when none is in flight. An error in it is raised here."""
        if self._pending is None:
            return None
        future, tag = self._pending
        if not wait and not future.done():
            return None
        self._pending = None
        return future.result(), tag

    def close(self, wait: bool = True) -> None:
        """Forget the evaluation in flight; with `wait`, first wait for it to end (its result or
        error is dropped). Without `wait` it is abandoned: its thread plays on until the
        episodes end, and the process's exit waits for that (see the class)."""
        pending, self._pending = self._pending, None
        if wait and pending is not None:
            concurrent.futures.wait([pending[0]])
