"""Training and evaluation speed under XLA_FLAGS variants (command buffers / CUDA graphs).

    python benchmarks/bench_xla_flags.py --env walker2d --out $OUT/xla_flags.json
    python benchmarks/bench_xla_flags.py --quick --out /tmp/xla_flags_quick.json   # CPU smoke test

An MJX step on a GPU is a long chain of small kernels and of while loops (the constraint
solver's iterations, the evaluation's episode loop), each loop iteration a launch and a copy of
its condition back to the host: latency, not arithmetic, sets the pace (a Walker2d evaluation,
1000 steps of 80 envs, takes 15 s on an H100). XLA can record runs of kernels into CUDA graphs
("command buffers", `--xla_gpu_enable_command_buffer`), by default not across while loops or
conditionals; `+WHILE,+CONDITIONAL` adds them. For each variant this runs `python -m
relayjax.train` in a fresh process (XLA reads XLA_FLAGS once, at start) with the flags added to
XLA_FLAGS, the same config and seeds each time, and reads its metrics.jsonl:

- `train_steps_per_s`: env steps/s of all seeds over the median chunk without an evaluation
  (the first chunk, which compiled, left out);
- `eval_s`: the median extra time of a chunk with an evaluation over that median chunk;
- `process_s`: the whole process, start-up and compilation included (flags change what is
  compiled, so nothing comes from a shared cache);
- `eval_returns`: seed 0's evaluations, which a variant that computes the same numbers repeats.

A variant whose process fails (an unknown flag, a crash) or runs past `--variant-timeout-s` is
reported with its error, not dropped, and the JSON is rewritten after every variant, so a call
killed at its limit still returns the variants it finished. The first variant is the baseline
of `speedup`.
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
from bench_jobs import seed_evaluations, train_cmd, train_parser  # noqa: E402
from common import device_info, print_table, write_json  # noqa: E402

from relayjax.train import chunk_times  # noqa: E402

SCRIPT = "benchmarks/bench_xla_flags.py"
VARIANTS = {
    "default": "",
    "no_graphs": "--xla_gpu_enable_command_buffer=",
    "graphs_loops": "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL",
}


def run_variant(a: argparse.Namespace, root: Path, name: str, flags: str) -> dict[str, Any]:
    out = root / name
    cmd = [*train_cmd(a, out, a.seed, a.steps), "--evals", str(a.evals)]
    xla = " ".join(x for x in (os.environ.get("XLA_FLAGS", ""), flags) if x)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "XLA_FLAGS": xla}
    t0 = time.monotonic()
    log = out.with_suffix(".log")
    with open(log, "w") as f:
        try:
            code = subprocess.run(
                cmd, env=env, stdout=subprocess.DEVNULL, stderr=f, timeout=a.variant_timeout_s
            ).returncode
            why = f"exit {code}"
        except subprocess.TimeoutExpired:
            code, why = -1, f"killed after {a.variant_timeout_s:.0f} s"
    row: dict[str, Any] = {"variant": name, "xla_flags": flags, "process_s": time.monotonic() - t0}
    if code != 0:
        return row | {"error": f"{why}: " + log.read_text()[-1500:]}
    t = chunk_times(out, a.seed)
    return row | {
        "train_steps_per_s": a.seeds * t["steps_per_chunk"] / t["chunk_s"],
        "chunk_s": t["chunk_s"],
        "eval_s": t["eval_s"],
        "eval_returns": seed_evaluations(out, a.seed),
    }


def main(argv: list[str] | None = None) -> int:
    p = train_parser(__doc__.split("\n")[0], env="walker2d")
    p.set_defaults(steps=100_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--evals", type=int, default=2, help="evaluations per run")
    p.add_argument("--variant-timeout-s", type=float, default=300.0, help="per variant (300)")
    p.add_argument(
        "--variants",
        default=",".join(VARIANTS),
        help=f"comma-separated, from {', '.join(VARIANTS)} (the first is the baseline)",
    )
    a = p.parse_args(argv)
    if a.quick:
        a.env, a.preset, a.seeds, a.steps, a.evals = "hopper", "tiny", 2, 4_000, 2
    names = [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad or not names:
        p.error(f"unknown variant(s) {bad or names}; choose from {', '.join(VARIANTS)}")
    os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"  # before device_info starts a backend
    info = device_info()
    print(f"device: {info['device']} ({info['platform']}); {a.env} {a.algo} x{a.seeds}")
    settings = ("env", "algo", "preset", "seeds", "steps", "evals", "variant_timeout_s")
    rows: list[dict[str, Any]] = []

    def record() -> None:  # after every variant: a killed call keeps what it finished
        base = rows[0].get("train_steps_per_s")
        for r in rows:
            if base and r.get("train_steps_per_s"):
                r["speedup"] = r["train_steps_per_s"] / base
        write_json(
            a.out,
            {
                "device": info,
                "command": " ".join(["python", SCRIPT, *(argv or sys.argv[1:])]),
                "settings": {k: getattr(a, k) for k in settings},
                "rows": rows,
            },
        )

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        a.compile_cache = a.compile_cache or str(root / "cache")
        for name in names:
            rows.append(run_variant(a, root, name, VARIANTS[name]))
            record()
            r = rows[-1]
            got = r.get("error") or f"{r['train_steps_per_s']:,.0f} env steps/s, eval {r['eval_s']}"
            print(f"{name}: {got} ({r['process_s']:.0f} s)", flush=True)
    ok = [r for r in rows if "error" not in r]
    print_table(ok, ["variant", "train_steps_per_s", "speedup", "chunk_s", "eval_s", "process_s"])
    for r in ok:
        print(f"evaluations ({r['variant']}), seed {a.seed}: {r['eval_returns']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
