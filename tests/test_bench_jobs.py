"""benchmarks/bench_jobs.py's arithmetic: a run's steady env steps/s from its metrics.jsonl.

The side-by-side runs themselves are measured on the GPU (docs/results.md), not here.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_jobs  # noqa: E402


def test_steady_rate_spans_first_to_last_training_chunk(tmp_path):
    rows = [
        {"seed": 0, "step": 0, "chunk": 0, "eval_return": 1.0},  # the evaluation before training
        *(
            {"seed": s, "step": 1000 * c, "chunk": c, "wall_s": 30.0 + 2.0 * c, "return": 1.0}
            for c in (1, 2, 3, 4)
            for s in (0, 1)
        ),
    ]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    got = bench_jobs.steady_rate(tmp_path, seeds=2)
    # chunks 1..4: 3000 steps per seed in 6 s; the 30 s of compile before chunk 1 left out
    assert got["steps_per_s"] == pytest.approx(2 * 3000 / 6.0)
    assert got["chunks"] == 4 and got["span_s"] == pytest.approx(6.0)

    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows[:3]))
    with pytest.raises(ValueError, match="fewer than 2 training chunks"):
        bench_jobs.steady_rate(tmp_path, seeds=2)


def test_xla_flags_bench_splits_chunks_with_and_without_an_evaluation(tmp_path):
    import bench_xla_flags

    # 3 s chunks, 15 s evaluations; as in `train`, a row's wall_s is stamped before the
    # evaluation it reports is played, so chunk 3's evaluation lands in the interval 3 -> 4,
    # chunk 5's in 5 -> 6, and chunk 6's (the final one) in none
    walls = {1: 40.0, 2: 43.0, 3: 46.0, 4: 64.0, 5: 67.0, 6: 85.0}
    rows = [
        {"seed": 0, "step": 1000 * c, "chunk": c, "wall_s": w}
        | ({"eval_return": 5.0} if c in (3, 5, 6) else {})
        for c, w in walls.items()
    ]
    rows.append({"seed": 1, "step": 1000, "chunk": 1, "wall_s": 99.0})  # another seed: not read
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    got = bench_xla_flags.chunk_times(tmp_path, seed=0)
    # chunk 1 (40 s: the compile) left out; intervals to chunks 2, 3, 5 plain; to 4 and 6 with
    # an evaluation
    assert got == {"chunk_s": 3.0, "steps_per_chunk": 1000, "eval_s": 15.0, "chunks": 3}
    (tmp_path / "metrics.jsonl").write_text(json.dumps(rows[0]))
    with pytest.raises(ValueError, match="no timed chunk without an evaluation"):
        bench_xla_flags.chunk_times(tmp_path, seed=0)


def test_seed_evaluations_are_one_seeds_evaluations_by_step(tmp_path):
    rows = [
        {"seed": 0, "step": 2000, "chunk": 2, "wall_s": 5.0, "eval_return": 7.5},
        {"seed": 0, "step": 1000, "chunk": 1, "wall_s": 3.0},  # no evaluation
        {"seed": 1, "step": 2000, "chunk": 2, "eval_return": 9.0},  # another seed
        {"seed": 0, "step": 0, "chunk": 0, "eval_return": 1.0},  # before training
    ]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    assert bench_jobs.seed_evaluations(tmp_path, seed=0) == [(0, 1.0), (2000, 7.5)]
