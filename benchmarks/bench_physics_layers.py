"""The env layer on MuJoCo Warp against MJX's JAX implementation: relay evaluation and training.

    python benchmarks/bench_physics_layers.py --out results/layers.json       # GPU, ~8 min
    python benchmarks/bench_physics_layers.py --quick --out /tmp/layers.json  # CPU smoke test

Each job runs once per physics, each in a fresh process with $RELAYJAX_PHYSICS set (so what it
times is what a user of that setting gets, compile included in its own column):
  relay:ENV:B             benchmarks/bench_relay.py --env ENV --batches B --matrix 0: raw
                          `vmap(brax_env.step)` and `relay.relay_evaluate` env steps/s (8
                          random-init (256, 256) policies, L = 500)
  train:ENV:ALGO:STEPS    python -m relayjax.train --env ENV --algo ALGO --steps STEPS --evals 1
                          (the default preset): steady env steps/s over all seeds between its
                          first and last training chunk (bench_jobs.steady_rate), the wall time
                          and the last evaluation's return and falls
Rows are written to --out after each job; the same command with the same --out goes on where a
call was cut short, skipping the rows it has. `vs_jax` compares the two physics of one job.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_jobs import steady_rate  # noqa: E402
from common import device_info, previous_payload, print_table, write_json  # noqa: E402

from relayjax.train import read_metrics  # noqa: E402

HERE = Path(__file__).resolve().parent
DEFAULT_JOBS = ("relay:humanoid:4096", "train:humanoid:ppo:10e6", "train:walker2d:sac:1e5")
QUICK_JOBS = ("relay:hopper:64", "train:hopper:ppo:4096")


def _run(cmd: list[str], physics: str, timeout: float, log: Path) -> float:
    env = {**os.environ, "RELAYJAX_PHYSICS": physics, "PYTHONUNBUFFERED": "1"}
    t = time.perf_counter()
    with log.open("w") as f:
        rc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, timeout=timeout)
    if rc.returncode != 0:
        tail = log.read_text()[-1500:]
        raise RuntimeError(f"{' '.join(cmd)} (physics {physics}) exited {rc.returncode}:\n{tail}")
    return time.perf_counter() - t


def relay_row(env: str, batch: int, physics: str, quick: bool, tmp: Path, timeout: float):
    out = tmp / f"relay_{env}_{physics}.json"
    cmd = [sys.executable, str(HERE / "bench_relay.py"), "--env", env, "--batches", str(batch)]
    cmd += ["--matrix", "0", "--out", str(out)] + (["--quick"] if quick else [])
    wall = _run(cmd, physics, timeout, tmp / f"relay_{env}_{physics}.log")
    (r,) = json.loads(out.read_text())["throughput"]
    return {
        "raw_steps_per_s": r["raw"]["steps_per_s"],
        "steps_per_s": r["relay"]["steps_per_s"],
        "first_call_s": r["relay"]["first_call_s"],
        "process_s": wall,
    }


def train_row(env: str, algo: str, steps: str, physics: str, quick: bool, tmp: Path, timeout):
    run = tmp / f"train_{env}_{algo}_{physics}"
    cmd = [sys.executable, "-m", "relayjax.train", "--env", env, "--algo", algo, "--steps", steps]
    cmd += ["--evals", "1", "--out", str(run), "--no-tensorboard"]
    cmd += ["--preset", "tiny", "--seeds", "2"] if quick else []
    wall = _run(cmd, physics, timeout, tmp / f"train_{env}_{algo}_{physics}.log")
    seeds = json.loads((run / "run.json").read_text())["seeds"]
    rate = steady_rate(run, seeds)
    evals = [r for r in read_metrics(run) if "eval_return" in r]
    last = max(r["step"] for r in evals)
    final = [r for r in evals if r["step"] == last]
    return {
        "steps_per_s": rate["steps_per_s"],
        "process_s": wall,
        "seeds": seeds,
        "eval_step": last,
        "eval_return": sum(r["eval_return"] for r in final) / len(final),
        "eval_failure_rate": sum(r["eval_failure_rate"] for r in final) / len(final),
    }


def parse_job(job: str) -> tuple[str, list[str]]:
    """(kind, fields) of a job; ValueError naming a bad one."""
    kind, *parts = job.split(":")
    if (kind, len(parts)) not in (("relay", 2), ("train", 3)):
        raise ValueError(f"bad job {job!r}: relay:ENV:BATCH or train:ENV:ALGO:STEPS")
    return kind, parts


def measure(job: str, physics: str, quick: bool, tmp: Path, timeout: float) -> dict[str, Any]:
    kind, parts = parse_job(job)
    if kind == "relay":
        return relay_row(parts[0], int(parts[1]), physics, quick, tmp, timeout)
    return train_row(*parts, physics, quick, tmp, timeout)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--jobs", nargs="+", default=None, help=f"default {' '.join(DEFAULT_JOBS)}")
    p.add_argument("--physics", nargs="+", default=["warp", "jax"], choices=["warp", "jax"])
    p.add_argument("--timeout", type=float, default=300, help="seconds per job and physics")
    p.add_argument("--quick", action="store_true", help="CPU smoke test: Hopper, tiny sizes")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    jobs = args.jobs or list(QUICK_JOBS if args.quick else DEFAULT_JOBS)
    try:
        for job in jobs:
            parse_job(job)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    out = Path(args.out)
    info = device_info()
    payload = previous_payload(args.out, info) or {**info, "rows": []}
    payload["command"] = " ".join(["benchmarks/bench_physics_layers.py", *(argv or sys.argv[1:])])
    done = {(r["job"], r["physics"]) for r in payload["rows"]}
    with tempfile.TemporaryDirectory() as tmp:
        for job in jobs:
            for physics in args.physics:
                if (job, physics) in done:
                    continue
                print(f"{job} on {physics} ...", flush=True)
                row = {"job": job, "physics": physics}
                try:
                    row.update(measure(job, physics, args.quick, Path(tmp), args.timeout))
                except (RuntimeError, subprocess.TimeoutExpired) as e:
                    # reported, not retried on a rerun: the other jobs still get measured
                    print(f"{job} on {physics} failed: {e}", flush=True)
                    row.update(error=str(e)[-800:], steps_per_s=float("nan"))
                payload["rows"].append(row)
                write_json(out, payload)
                print_table([row], list(row))
    jax_rate = {r["job"]: r["steps_per_s"] for r in payload["rows"] if r["physics"] == "jax"}
    for r in payload["rows"]:
        if r["job"] in jax_rate:
            r["vs_jax"] = r["steps_per_s"] / jax_rate[r["job"]]
    write_json(out, payload)
    cols = ["job", "physics", "steps_per_s", "vs_jax", "process_s"]
    print_table(payload["rows"], cols)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
