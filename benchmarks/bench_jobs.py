"""Training runs side by side on one device (the study's `--jobs N`) against one at a time.

    python benchmarks/bench_jobs.py --env hopper --algo sac --jobs 1,2,3 --out $OUT/jobs.json
    python benchmarks/bench_jobs.py --quick --out /tmp/jobs_quick.json      # CPU smoke test

A vmapped SAC population (5 seeds, 128 envs each, 64 gradient updates per vectorised step) is a
long chain of small kernels, so one process leaves much of a GPU idle. For each N in --jobs this
starts N `python -m relayjax.train` processes at once (different seeds, the same config) and
reads every run's metrics.jsonl: the steady env steps/s of a process is the steps between its
first and last training chunk over the wall time between them (so compilation, which the
warm-up run has put in the persistent cache for all of them, and start-up are left out). The
aggregate is the sum over the N processes; "speedup" is the aggregate over N = 1's, i.e. how
much sooner N runs finish side by side than one after another. The makespan (launch to the last
exit) is reported too, start-up and cache loads included.

Environment for the children: XLA_PYTHON_CLIENT_PREALLOCATE=false (otherwise the first process
takes 75% of the GPU's memory and the next ones fail).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_info, print_table, write_json  # noqa: E402

from relayjax.train import read_metrics  # noqa: E402


def train_cmd(a: argparse.Namespace, out: Path, seed: int, steps: float) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "relayjax.train",
        "--env",
        a.env,
        "--algo",
        a.algo,
        "--preset",
        a.preset,
        "--seeds",
        str(a.seeds),
        "--seed",
        str(seed),
        "--steps",
        str(int(steps)),
        "--evals",
        "0",
        "--checkpoint-minutes",
        "1000",
        "--no-tensorboard",
        "--quiet",
        "--compile-cache",
        a.compile_cache,
        "--out",
        str(out),
    ]
    # the config reads --steps into total_steps unless that is set; pinning it to the timed runs'
    # keeps the warm-up's programs the same, so that the timed processes load them from the cache
    for kv in [f"total_steps={int(a.steps)}", *(a.set or ())]:
        cmd += ["--set", kv]
    return cmd


def steady_rate(run_dir: Path, seeds: int) -> dict[str, float]:
    """Env steps/s of all seeds of one run between its first and last training chunk."""
    chunks: dict[int, tuple[int, float]] = {}
    for r in read_metrics(run_dir):
        if r.get("wall_s") is not None and r.get("step") is not None:
            chunks[int(r["chunk"])] = (int(r["step"]), float(r["wall_s"]))
    if len(chunks) < 2:
        raise ValueError(f"{run_dir}: fewer than 2 training chunks; raise --steps")
    (s0, w0), (s1, w1) = chunks[min(chunks)], chunks[max(chunks)]
    return {"steps_per_s": seeds * (s1 - s0) / (w1 - w0), "chunks": len(chunks), "span_s": w1 - w0}


def seed_evaluations(run_dir: Path, seed: int) -> list[tuple[int, float]]:
    """(step, eval_return) of every evaluation of one seed of a run, by step."""
    return sorted(
        (int(r["step"]), float(r["eval_return"]))
        for r in read_metrics(run_dir)
        if r["seed"] == seed and r.get("eval_return") is not None
    )


def run_batch(a: argparse.Namespace, n: int, root: Path) -> dict[str, Any]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    dirs = [root / f"jobs{n}_{i}" for i in range(n)]
    logs = [open(root / f"jobs{n}_{i}.log", "w") for i in range(n)]  # noqa: SIM115
    t0 = time.monotonic()
    try:
        procs = [
            subprocess.Popen(
                train_cmd(a, d, 1000 * (i + 1), a.steps),
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=log,
            )
            for i, (d, log) in enumerate(zip(dirs, logs, strict=True))
        ]
        codes = [p.wait() for p in procs]
    finally:
        for log in logs:
            log.close()
    makespan = time.monotonic() - t0
    if any(codes):
        tails = [(root / f"jobs{n}_{i}.log").read_text()[-2000:] for i in range(n)]
        raise RuntimeError(f"--jobs {n}: exit codes {codes}\n" + "\n".join(tails))
    rates = [steady_rate(d, a.seeds) for d in dirs]
    return {
        "jobs": n,
        "per_process_steps_per_s": [r["steps_per_s"] for r in rates],
        "aggregate_steps_per_s": sum(r["steps_per_s"] for r in rates),
        "makespan_s": makespan,
        "steps_per_run": int(a.steps) * a.seeds,
    }


def train_parser(description: str, env: str) -> argparse.ArgumentParser:
    """The options `train_cmd` reads, and --out / --quick, for a benchmark of training runs."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--env", default=env)
    p.add_argument("--algo", default="sac")
    p.add_argument("--preset", default="default")
    p.add_argument("--seeds", type=int, default=5, help="seeds per process (vmapped)")
    p.add_argument("--steps", type=float, default=300_000, help="env steps per seed per run")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="config override")
    p.add_argument("--compile-cache", default=None, help="shared JAX cache (default: a temp dir)")
    p.add_argument("--out", default=None, help="JSON file for the results")
    p.add_argument("--quick", action="store_true", help="tiny sizes, for a CPU smoke test")
    return p


def main(argv: list[str] | None = None) -> int:
    p = train_parser(__doc__.split("\n")[0], env="hopper")
    p.add_argument("--jobs", default="1,2,3", help="comma-separated process counts")
    a = p.parse_args(argv)
    if a.quick:
        a.preset, a.seeds, a.steps, a.jobs = "tiny", 2, 2_000, "1,2"
    jobs = [int(x) for x in a.jobs.split(",") if x.strip()]
    if not jobs or min(jobs) < 1:
        p.error(f"--jobs needs process counts >= 1, got {a.jobs!r}")
    # before this process starts its own backend (device_info): it would hold 75% of the GPU
    os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        a.compile_cache = a.compile_cache or str(root / "cache")
        info = device_info()
        print(f"device: {info['device']} ({info['platform']}); {a.env} {a.algo} x{a.seeds}")
        # fills the compile cache, so that every timed process only loads its programs
        t = time.monotonic()
        subprocess.run(
            train_cmd(a, root / "warmup", 0, a.steps / 10),
            check=True,
            stdout=subprocess.DEVNULL,
        )
        warm_s = time.monotonic() - t
        cached = lambda: sum(1 for f in Path(a.compile_cache).rglob("*") if f.is_file())  # noqa: E731
        n_warm = cached()
        rows = [run_batch(a, n, root) for n in jobs]
        # 0 when the timed processes only loaded what the warm-up compiled (as intended)
        new_programs = cached() - n_warm
        print(f"programs compiled by the timed processes beyond the warm-up's: {new_programs}")
    base = next((r["aggregate_steps_per_s"] for r in rows if r["jobs"] == 1), None)
    for r in rows:
        r["speedup"] = r["aggregate_steps_per_s"] / base if base else None
    print_table(rows, ["jobs", "aggregate_steps_per_s", "speedup", "makespan_s"])
    write_json(
        a.out,
        {
            "device": info,
            "command": " ".join(["python", "benchmarks/bench_jobs.py", *(argv or sys.argv[1:])]),
            "settings": {
                k: getattr(a, k) for k in ("env", "algo", "preset", "seeds", "steps", "set")
            },
            "warmup_s": warm_s,
            "cache_entries_after_warmup": n_warm,
            "cache_entries_added_by_timed_runs": new_programs,
            "rows": rows,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
