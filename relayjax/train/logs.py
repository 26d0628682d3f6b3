"""A run's logs: metrics.jsonl and TensorBoard as training writes them (`MetricsLogger`), and
reading them back (`read_metrics`, `chunk_times`, `plot_learning_curve`)."""

from __future__ import annotations

import json
import math
import os
import statistics
from pathlib import Path
from typing import Any

import numpy as np

from relayjax import nonfinite
from relayjax.train.spec import jsonable, load_spec

METRICS_FILE = "metrics.jsonl"


class MetricsLogger:
    """metrics.jsonl + TensorBoard (one writer per seed). Rows after `purge_after` (a resumed
    run's checkpoint) are dropped, so a resumed run's logs read as an uninterrupted run's."""

    def __init__(self, run_dir: Path, seeds: list[int], tensorboard: bool, purge_after: int | None):
        self.path = run_dir / METRICS_FILE
        if purge_after is not None and self.path.exists():
            rows = [json.loads(x) for x in self.path.read_text().splitlines() if x.strip()]
            keep = [r for r in rows if r.get("chunk", 0) <= purge_after]
            self.path.write_text("".join(json.dumps(r) + "\n" for r in keep))
        self._file = self.path.open("a")
        self._tb = {}
        if tensorboard:
            from tensorboardX import SummaryWriter

            purge = self._purge_step(purge_after) if purge_after is not None else None
            for s in seeds:
                self._tb[s] = SummaryWriter(str(run_dir / "tb" / f"seed_{s}"), purge_step=purge)

    def _purge_step(self, chunk: int) -> int | None:
        rows = [json.loads(x) for x in self.path.read_text().splitlines() if x.strip()]
        steps = [r["step"] for r in rows if r.get("chunk", 0) <= chunk]
        return (max(steps) + 1) if steps else 0

    def write(self, rows: list[dict[str, Any]]) -> None:
        for r in rows:
            self._file.write(json.dumps(jsonable(r)) + "\n")
            tb = self._tb.get(r["seed"])
            if tb is not None:
                for k, v in r.items():
                    if k in ("seed", "step", "chunk") or not isinstance(v, int | float):
                        continue
                    if math.isfinite(v):
                        group = "eval" if k.startswith("eval_") else "train"
                        tb.add_scalar(f"{group}/{k}", v, r["step"])
        self._file.flush()
        for tb in self._tb.values():
            tb.flush()

    def close(self) -> None:
        self._file.close()
        for tb in self._tb.values():
            tb.close()


def chunk_rows(metrics: dict[str, np.ndarray], seeds: list[int]) -> list[dict[str, Any]]:
    """Per-seed rows from a chunk's metrics ([N] each): ratios from the episode sums."""
    rows = []
    for i, s in enumerate(seeds):
        m = {k: float(np.asarray(v)[i]) for k, v in metrics.items()}
        eps, pool = m.get("episodes", 0.0), m.get("pool_segments", 0.0)
        row: dict[str, Any] = {"seed": s}
        if "episodes" in m:
            row["return"] = m["return_sum"] / eps if eps > 0 else None
            row["length"] = m["length_sum"] / eps if eps > 0 else None
            row["failure_rate"] = m["terminations"] / eps if eps > 0 else None
        if "pool_segments" in m:
            row["pool_failure_rate"] = m["pool_terminations"] / pool if pool > 0 else None
        row.update(m)
        rows.append(row)
    return rows


def read_metrics(run_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """metrics.jsonl's rows; a watched metric logged as not finite ("nan") comes back a float
    (`nonfinite.read_value`), one with no update yet as None."""
    path = Path(run_dir) / METRICS_FILE
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return [{k: nonfinite.read_value(v) for k, v in r.items()} for r in rows]


def chunk_times(run_dir: str | os.PathLike, seed: int | None = None) -> dict[str, Any]:
    """What one seed's training chunks cost, from a run's metrics.jsonl: the median seconds of a
    chunk without an evaluation (`chunk_s`), its env steps (`steps_per_chunk`, the seed's), the
    median extra seconds of one with an evaluation (`eval_s`, None without any) and how many
    plain intervals were timed (`chunks`). `seed`: the run's first seed by default.

    A chunk's `wall_s` is stamped before the evaluation its row reports is played, so that
    evaluation's seconds fall in the interval to the next row: the interval after a row with an
    `eval_return` is the one with an evaluation in it (the final one is in none). The first
    chunk's time (compilation) has no interval; intervals across a resume (compilation, a
    replay refill) are outliers that the median passes over."""
    rows = [r for r in read_metrics(run_dir) if r.get("wall_s") is not None]
    if seed is None and rows:
        seed = min(int(r["seed"]) for r in rows)
    rows = sorted((r for r in rows if r["seed"] == seed), key=lambda r: r["chunk"])
    plain, with_eval = [], []
    for prev, r in zip(rows, rows[1:], strict=False):
        (with_eval if prev.get("eval_return") is not None else plain).append(
            (r["wall_s"] - prev["wall_s"], r["step"] - prev["step"])
        )
    if not plain:
        raise ValueError(f"{run_dir}: no timed chunk without an evaluation; raise --steps")
    chunk_s = statistics.median(t for t, _ in plain)
    return {
        "chunk_s": chunk_s,
        "steps_per_chunk": statistics.median(n for _, n in plain),
        "eval_s": statistics.median(t - chunk_s for t, _ in with_eval) if with_eval else None,
        "chunks": len(plain),
    }


def plot_learning_curve(run_dir: str | os.PathLike, path: str | os.PathLike | None = None) -> Path:
    """Training return (ordinary episodes) and deterministic evaluation per seed, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    rows = read_metrics(run_dir)
    spec = load_spec(run_dir)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for s in sorted({r["seed"] for r in rows}):
        mine = [r for r in rows if r["seed"] == s]
        tr = [(r["step"], r["return"]) for r in mine if r.get("return") is not None]
        ev = [r for r in mine if r.get("eval_return") is not None]
        if tr:
            axes[0].plot(*zip(*tr, strict=True), lw=1, label=f"seed {s}")
        if ev:
            x = [r["step"] for r in ev]
            axes[1].plot(x, [r["eval_return"] for r in ev], "o-", lw=1, ms=3, label=f"seed {s}")
            axes[2].plot(x, [r["eval_failure_rate"] for r in ev], "o-", lw=1, ms=3)
        relay_ = [r for r in mine if r.get("eval_relay_failure_rate") is not None]
        if relay_:  # train --relay-states: failure from the fixed states, dashed
            y = [r["eval_relay_failure_rate"] for r in relay_]
            axes[2].plot([r["step"] for r in relay_], y, "s--", lw=1, ms=3)
    titles = ("training return (episodes from d0)", "evaluation return", "evaluation failure rate")
    if any(r.get("eval_relay_failure_rate") is not None for r in rows):
        titles = titles[:2] + ("failure rate: from d0 (o), relay states (s, dashed)",)
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title)
        ax.set_xlabel("env steps per seed")
        ax.grid(alpha=0.3)
    if len(axes[1].lines) <= 10 and axes[1].lines:
        axes[1].legend(fontsize=7)
    fig.suptitle(f"{spec.algo} on {spec.env} ({spec.preset} preset, {spec.seeds} seeds)")
    fig.tight_layout()
    out = Path(path) if path is not None else run_dir / "learning_curve.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
