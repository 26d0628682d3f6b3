"""study.md: the settings, the stage table, every table and figure, and the paper's claims.

Written from what the study directory holds, after every call (a partial study gets a partial
report); the tables it computes on the way (table4.*, agents.*) are written beside it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from relayjax.study.agents import agent_rows, agents_markdown, buffers_lost, plot_agents
from relayjax.study.claims import claim_numbers, claims_markdown, training_cost
from relayjax.study.config import FAMILY_NAMES, StudyConfig
from relayjax.study.paper_tables import beside_paper_markdown, table4
from relayjax.tables import read_csv, write_csv
from relayjax.train import RUN_FILE, jsonable

# the analyses study.md shows: (stage, title, the Markdown file it wrote; None: its figures)
ANALYSES = (
    ("q_detection", "Q detection (paper Table 2), SAC test agents", "detection.md"),
    ("tsne", "t-SNE of the strangers' states (paper Figure 1)", None),
)


def run_progress(run_dir: Path) -> tuple[int, int] | None:
    """(env steps its slowest seed has logged, the run's steps) of the training run in
    `run_dir`; None where no run started there (or for a stage that is not a run)."""
    from relayjax import train

    if not (run_dir / RUN_FILE).is_file():
        return None
    last: dict[int, int] = {}
    logged = (run_dir / train.METRICS_FILE).is_file()
    for r in train.read_metrics(run_dir) if logged else []:
        if r.get("step") is not None:
            last[int(r["seed"])] = max(last.get(int(r["seed"]), 0), int(r["step"]))
    return (min(last.values()) if last else 0), int(train.load_spec(run_dir).steps)


def progress_cell(steps: tuple[int, int] | None) -> str:
    """'done of total' while a run trains; its steps alone once there (whole chunks overshoot)."""
    if steps is None:
        return ""
    return f"{steps[0]:,}" if steps[0] >= steps[1] else f"{steps[0]:,} of {steps[1]:,}"


def naive_files_used(run_dir: Path) -> list[str]:
    """The state files the naive method's run in `run_dir` restarts from (none before it)."""
    if not (run_dir / RUN_FILE).is_file():
        return []
    spec = json.loads((run_dir / RUN_FILE).read_text())
    return list(spec["source_args"].get("init_states", []))


def write_report(
    config: StudyConfig,
    state: dict[str, Any],
    runs: dict[str, Path],
    evaluation: dict[str, Any] | None,
    final: bool,
) -> tuple[Path, dict[str, Any] | None]:
    """Write study.md (and table4.*, agents.*) into `config.out`; returns its path and the
    claims (None without a relay matrix).

    config: the study's, resolved; state: study.json's; runs: the finished runs by method;
    evaluation: the ordinary stage's summary.json where it evaluated exactly these runs;
    final: the study is complete (else partial: a budget stop or --train-only)."""
    lines = _header(config, state, final) + _stage_table(config, state)
    claims = None
    if (config.matrix_dir / "pairs.csv").is_file():
        more, claims = _matrix_sections(config, runs, evaluation)
        lines += more
    else:
        lines += ["No relay matrix yet.", ""]
    lines += _analysis_sections(config.out, state["stages"])
    path = config.out / "study.md"
    config.out.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
    return path, claims


def _status(config: StudyConfig, final: bool) -> str:
    if final:
        return "complete"
    if config.train_only:
        return f"partial (--train-only {config.train_only})"
    return "partial (budget reached; rerun the command)"


def _header(config: StudyConfig, state: dict[str, Any], final: bool) -> list[str]:
    """The title and the settings: device, command, presets, budgets, overrides, protocol."""
    calls = state["calls"]
    last = calls[-1] if calls else {}
    protocol, keep_bad = config.relay_protocol
    shown = state.get("settings", {}).get("protocol", protocol.to_dict())
    other_presets = "".join(
        f", {FAMILY_NAMES[f]} `{p}`" for f, p in config.presets.items() if p != config.preset
    )
    return [
        f"# Relay-race reproduction study: {config.env}",
        "",
        f"- status: **{_status(config, final)}**",
        f"- device: {last.get('device', '?')} ({last.get('backend', '?')}); "
        f"date: {last.get('started', '?')}",
        f"- command: `{config.command}`",
        f"- preset `{config.preset}`{other_presets}; {config.seeds} seed(s) per algorithm, "
        f"algorithms {', '.join(config.algos)} + STA + naive",
        f"- env steps per agent: off-policy (SAC, TD3, STA, naive) {config.steps['off']:,}, "
        f"on-policy (PPO, SA-PPO, ATLA-PPO) {config.steps['on']:,}",
        *(
            f"- {FAMILY_NAMES[f]} config overrides: `{json.dumps(jsonable(o))}`"
            for f, o in config.overrides.items()
            if o
        ),
        f"- relay protocol: {json.dumps(shown)}; keep_bad_strangers={keep_bad}",
        "",
    ]


def _stage_table(config: StudyConfig, state: dict[str, Any]) -> list[str]:
    """Every stage's wall time over all calls, how far each training run has come, the calls."""
    lines = [
        "## Stages (wall time summed over calls)",
        "",
        "| stage | done | wall s | env steps per agent |",
        "|---|---|---|---|",
    ]
    for name, rec in state["stages"].items():
        if name == "report":  # written while this table is: its time is in study.json
            continue
        run = name.removeprefix("train:")
        steps = run_progress(config.run_dir(run)) if run != name else None
        lines.append(
            f"| {name} | {'yes' if rec.get('done') else 'no'} | "
            f"{float(rec.get('wall_s', 0.0)):.1f} | " + progress_cell(steps) + " |"
        )
    calls = state["calls"]
    shown = ", ".join(
        f"{c.get('wall_s', 0):.0f} s on {c.get('device', '?')} (exit {c.get('exit_code', '?')})"
        for c in calls
    )
    return [*lines, "", f"Calls: {len(calls)}; {shown}", ""]


def _matrix_sections(
    config: StudyConfig, runs: dict[str, Path], evaluation: dict[str, Any] | None
) -> tuple[list[str], dict[str, Any]]:
    """Table 1, Table 4, the claims, the test agents' own falls and the paper's tables beside
    ours, from the relay matrix; writes table4.* and agents.* on the way."""
    out, mdir, env = config.out, config.matrix_dir, config.env
    pairs = read_csv(mdir / "pairs.csv")
    lines = ["## Table 1: relay failure rate", "", (mdir / "matrix_failure.md").read_text()]
    lines += ["", (mdir / "matrix_return.md").read_text(), ""]
    failure_rows = read_csv(mdir / "matrix_failure.csv")
    t4 = table4(pairs, runs, [r["stranger"] for r in failure_rows], evaluation)
    (out / "table4.md").write_text(t4.markdown(env))
    write_csv(out / "table4.csv", t4.csv_rows())
    lines += ["## Table 4: SAC vs the naive method vs STA", "", t4.markdown(env)]
    if "naive" in t4.cols:
        lines += [
            f"The naive method restarts from the state files of "
            f"{len(naive_files_used(config.run_dir('naive')))} SAC strangers of this study (the "
            "paper: 16 pretrained SAC agents); it has seen the SAC strangers' states, so its SAC "
            "row is in-distribution for it.",
            "",
        ]
    claims = claim_numbers(pairs, t4, config.algos, evaluation, training_cost(runs))
    lines.append(claims_markdown(claims))
    lost = buffers_lost(runs)
    if lost:
        lines += [
            "**Resumed without buffers:** "
            + ", ".join(f"{a} (at {', '.join(map(str, s))} env steps)" for a, s in lost.items())
            + ": these agents' training went on with empty replay buffers (and STA pools) "
            "after a resume on another machine; the tables above include them, marked † below.",
            "",
        ]
    if evaluation is not None:
        rows = agent_rows(pairs, evaluation, lost)
        write_csv(out / "agents.csv", rows)
        (out / "agents.md").write_text(agents_markdown(env, rows))
        lines += ["## Test agents: their own falls against their relay falls", ""]
        lines.append(agents_markdown(env, rows))
        plot_agents(env, rows, out / "agents.png")
        lines += ["![agents](agents.png)", ""]
    lines += ["## Beside the paper", "", beside_paper_markdown(env, failure_rows, t4)]
    return lines, claims


def _analysis_sections(out: Path, stages: dict[str, dict[str, Any]]) -> list[str]:
    """Q detection's table and t-SNE's figures, or why there are none."""
    lines: list[str] = []
    for name, title, md in ANALYSES:
        lines += [f"## {title}", ""]
        rec = stages.get(name, {})
        if rec.get("error"):
            lines += [f"Not produced: {rec['error']}", ""]
        elif md and (out / name / md).is_file():
            lines += [(out / name / md).read_text(), ""]
        elif not md and rec.get("figures"):
            lines += [f"![{Path(f).stem}]({f})" for f in rec["figures"] if f.endswith(".png")]
            lines.append("")
        else:
            lines += ["Not run yet.", ""]
    return lines
