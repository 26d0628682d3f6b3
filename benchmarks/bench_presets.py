"""Training presets at equal wall time: the return and the falls each reaches in the same seconds.

    python benchmarks/bench_presets.py --env walker2d --presets default paper \\
        --eval-every 50000 5000 --budget-s 400 --out $OUT/presets.json

Which preset gives steadier agents for the GPU time we have? For each preset this starts one
`python -m relayjax.train` process (a population of --seeds seeds), all at once on the same
device, each stopped by `--budget-s` (compilation included, as a user pays it). Each run
evaluates its seeds every --eval-every env steps (--eval-episodes deterministic episodes from
d0 per seed), and this reads every run's metrics.jsonl: per evaluation, the wall time, the env
steps per seed, the mean and std over seeds of the return and the failure (fall) rate pooled
over all episodes. The runs share the device, so each one's speed is what it gets beside the
others; the comparison is fair between them, not against a run alone.

Runs longer than one sitting go on with --resume: the same command again with --runs naming the
folder of the earlier one; each run then resumes from the checkpoint its budget stop wrote
(replay buffers included where they fit `--checkpoint-replay auto`) for --budget-s more
seconds. Wall times stay cumulative across resumes (each resume's compile counted again).

Environment for the children: XLA_PYTHON_CLIENT_PREALLOCATE=false (so that the runs can share
a GPU's memory).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_jobs import steady_rate  # noqa: E402
from common import device_info, print_table, write_json  # noqa: E402

from relayjax.agents import get_agent  # noqa: E402
from relayjax.evaluate import wilson_interval  # noqa: E402
from relayjax.train import read_metrics  # noqa: E402
from relayjax.train.stopping import EXIT_STOPPED  # noqa: E402


def split_run(run: str) -> tuple[str, list[str]]:
    """'paper' -> ('paper', []); 'paper:num_envs=128,updates_per_step=128' -> the preset and
    its config overrides."""
    preset, _, rest = run.partition(":")
    return preset, [kv for kv in rest.split(",") if kv]


def train_cmd(a: argparse.Namespace, run: str, every: int, out: Path) -> list[str]:
    preset, sets = split_run(run)
    steps = int(get_agent(a.algo).default_config(a.env, preset).total_steps)
    cmd = [sys.executable, "-m", "relayjax.train", "--env", a.env, "--algo", a.algo]
    cmd += ["--preset", preset, "--seeds", str(a.seeds), "--steps", str(steps)]
    cmd += ["--evals", str(max(1, steps // every)), "--eval-episodes", str(a.eval_episodes)]
    cmd += ["--budget-s", str(a.budget_s), "--checkpoint-minutes", "1000"]
    cmd += ["--no-tensorboard", "--quiet", "--out", str(out)]
    for kv in [*sets, *(a.set or ())]:
        cmd += ["--set", kv]
    return cmd


def resume_cmd(a: argparse.Namespace, run_dir: Path) -> list[str]:
    """The command that goes on with an earlier run for --budget-s more seconds."""
    cmd = [sys.executable, "-m", "relayjax.train", "--resume", str(run_dir)]
    cmd += ["--budget-s", str(a.budget_s), "--checkpoint-minutes", "1000"]
    return cmd + ["--no-tensorboard", "--quiet"]


def evaluations(run_dir: Path, seeds: int) -> list[dict[str, Any]]:
    """One row per evaluation that every seed reached: its wall time (s), env steps per seed,
    return (mean and std over seeds) and failure rate (mean over seeds). A seed's row logged
    again by a resume (the stop fell after it and before the checkpoint) counts once: the last."""
    by_step: dict[int, dict[int, dict[str, Any]]] = {}
    for r in read_metrics(run_dir):
        if r.get("eval_return") is not None:
            by_step.setdefault(int(r["step"]), {})[int(r.get("seed", 0))] = r
    rows = []
    for step in sorted(by_step):
        rs = [by_step[step][s] for s in sorted(by_step[step])]  # seed order
        if len(rs) < seeds:
            continue
        ret = [float(r["eval_return"]) for r in rs]
        falls = [float(r["eval_failure_rate"]) for r in rs]
        rows.append(
            {
                "env_steps": step,
                # the evaluation before training has no wall time: 0
                "wall_s": max(float(r.get("wall_s", 0.0)) for r in rs),
                "return": statistics.mean(ret),
                "return_std": statistics.pstdev(ret),
                "failure_rate": statistics.mean(falls),
                # per seed: a mean over seeds hides one that collapsed
                "returns": ret,
                "failure_rates": falls,
            }
        )
    return rows


def tail(rows: list[dict[str, Any]], n: int, episodes: int) -> dict[str, Any] | None:
    """The end of training, steadier than one evaluation: the last `n` evaluations' falls
    pooled (`episodes` per row, all seeds), with a 95% Wilson interval, their mean return, and
    each seed's mean return and failure rate over them. None before `n` evaluations."""
    last = rows[-n:]
    if n < 1 or len(last) < n:
        return None
    falls = round(sum(r["failure_rate"] * episodes for r in last))
    seeds = range(len(last[0]["returns"]))
    return {
        "from_env_steps": last[0]["env_steps"],
        "evaluations": n,
        "episodes": n * episodes,
        "falls": falls,
        "failure_rate": falls / (n * episodes),
        "ci95": list(wilson_interval(falls, n * episodes)),
        "return": statistics.mean(r["return"] for r in last),
        "per_seed_return": [statistics.mean(r["returns"][s] for r in last) for s in seeds],
        "per_seed_failure_rate": [
            statistics.mean(r["failure_rates"][s] for r in last) for s in seeds
        ],
    }


def steps_per_s(run_dir: Path) -> float:
    """Env steps per second per seed between the run's first and last training chunk
    (`bench_jobs.steady_rate`); nan for a run stopped before its second chunk."""
    try:
        return steady_rate(run_dir, seeds=1)["steps_per_s"]
    except ValueError:
        return float("nan")


def command(a: argparse.Namespace, run: str, every: int, run_dir: Path) -> list[str]:
    """A fresh run, or with --resume the earlier run in `run_dir` going on. Raises ValueError
    where --resume finds no run there, or a fresh run would write over one."""
    has_run = (run_dir / "run.json").is_file()
    if a.resume:
        if not has_run:
            raise ValueError(f"--resume: no run of {run!r} in {run_dir} (no run.json)")
        return resume_cmd(a, run_dir)
    if has_run:
        raise ValueError(f"{run_dir} holds a run already: give --resume to go on with it")
    return train_cmd(a, run, every, run_dir)


def run_presets(a: argparse.Namespace, root: Path) -> list[dict[str, Any]]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    dirs = {p: root / f"run{i}" for i, p in enumerate(a.presets)}
    every = dict(zip(a.presets, a.eval_every, strict=True))
    cmds = {p: command(a, p, every[p], dirs[p]) for p in a.presets}
    logs = {p: open(dirs[p].with_suffix(".log"), "a") for p in a.presets}  # noqa: SIM115
    try:
        procs = {
            p: subprocess.Popen(cmds[p], env=env, stdout=logs[p], stderr=logs[p]) for p in a.presets
        }
        codes = {p: proc.wait() for p, proc in procs.items()}
    finally:
        for f in logs.values():
            f.close()
    bad = {p: c for p, c in codes.items() if c not in (0, EXIT_STOPPED)}
    if bad:
        tails = "\n".join(dirs[p].with_suffix(".log").read_text()[-2000:] for p in bad)
        raise RuntimeError(f"training failed with exit codes {bad}\n{tails}")
    rows = []
    for p in a.presets:
        evals = evaluations(dirs[p], a.seeds)
        rows.append(
            {
                "preset": p,
                "finished": codes[p] == 0,
                "steps_per_s_per_seed": steps_per_s(dirs[p]),
                "evaluations": evals,
                "tail": tail(evals, a.tail, a.seeds * a.eval_episodes),
            }
        )
    return rows


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="walker2d")
    p.add_argument("--algo", default="sac")
    p.add_argument(
        "--presets",
        nargs="+",
        default=["default", "paper"],
        help="runs: PRESET or PRESET:KEY=VALUE,... (that run's config overrides)",
    )
    p.add_argument(
        "--eval-every", nargs="+", type=int, default=[50_000, 5_000], help="env steps, per preset"
    )
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--eval-episodes", type=int, default=20, help="episodes per seed")
    p.add_argument("--budget-s", type=float, default=400.0, help="wall time of every run")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="config override, all runs")
    p.add_argument("--tail", type=int, default=5, help="evaluations pooled as the end of training")
    p.add_argument("--runs", default=None, help="folder for the runs (default: a temp dir)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="go on with the runs in --runs for --budget-s more seconds (same --presets)",
    )
    p.add_argument("--out", default=None, help="JSON file for the results")
    return p


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    if len(a.eval_every) != len(a.presets):
        raise SystemExit(f"--eval-every needs one value per preset ({len(a.presets)})")
    if a.resume and a.runs is None:
        raise SystemExit("--resume needs --runs: the folder of the runs to go on with")
    info = device_info()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(a.runs or tmp)
        root.mkdir(parents=True, exist_ok=True)
        try:
            rows = run_presets(a, root)
        except ValueError as e:
            raise SystemExit(str(e)) from None
    for r in rows:
        print(f"\n{r['preset']}: {r['steps_per_s_per_seed']:.0f} env steps/s per seed")
        cols = ["wall_s", "env_steps", "return", "return_std", "failure_rate"]
        print_table(r["evaluations"], cols)
        if r["tail"] is not None:
            t = r["tail"]
            lo, hi = (100 * x for x in t["ci95"])
            print(
                f"last {a.tail} evaluations (from {t['from_env_steps']:,} steps): return "
                f"{t['return']:.0f}, falls {100 * t['failure_rate']:.1f}% ({lo:.1f}-{hi:.1f})"
            )
    payload = {**info, "command": " ".join(sys.argv), "env": a.env, "algo": a.algo}
    payload.update(seeds=a.seeds, eval_episodes=a.eval_episodes, budget_s=a.budget_s)
    payload.update(resumed=a.resume, runs=rows)
    write_json(a.out, payload)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
