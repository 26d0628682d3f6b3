"""Table 4 (SAC vs the naive method vs STA) and the paper's tables beside ours."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from relayjax.analysis import pair_tables
from relayjax.study.config import LABELS
from relayjax.study.stats import mean_std, pm


def ordinary_stats(run_dir: Path) -> dict[str, tuple[float, float, int]]:
    """Ordinary (d0) evaluation of a run's exported policies: mean, std, n over seeds."""
    from relayjax import checkpoint

    metas = [checkpoint.load_policy(p).meta for p in checkpoint.find_policies([run_dir])]
    return {
        "return": mean_std([m.get("eval_return", math.nan) for m in metas]),
        "failure": mean_std([m.get("eval_failure_rate", math.nan) for m in metas]),
    }


def ordinary_from_evaluation(
    summary: dict[str, Any], runs: dict[str, Path]
) -> dict[str, dict[str, tuple[float, float, int]]]:
    """Per run (method) in `runs`: mean, std, n over its agents of the return and failure rate
    that `relayjax.evaluate` measured (`summary`: its summary.json), agents matched to runs by
    the sha256 of their policy files."""
    from relayjax import checkpoint, relay

    by_sha = {a["sha256"]: a for a in summary["agents"]}
    out = {}
    for m, d in runs.items():
        rows = [by_sha.get(relay.file_sha256(p)) for p in checkpoint.find_policies([d])]
        rows = [r for r in rows if r is not None]
        out[m] = {
            "return": mean_std([r["return_mean"] for r in rows]),
            "failure": mean_std([r["failure_rate"] for r in rows]),
        }
    return out


@dataclasses.dataclass
class Table4:
    """SAC vs naive vs STA: ordinary return / failure rate, relay failure per stranger group."""

    cols: list[str]  # methods present, of sac / naive / sta
    ordinary: dict[str, dict[str, tuple[float, float, int]]]
    relay: pair_tables.AblationTable
    ordinary_note: str = "the training runs' last evaluation"

    def relay_cell(self, row: str, col: str) -> tuple[float, float, int]:
        if row not in self.relay.rows or LABELS[col] not in self.relay.cols:
            return math.nan, math.nan, 0
        i, j = self.relay.rows.index(row), self.relay.cols.index(LABELS[col])
        return float(self.relay.mean[i, j]), float(self.relay.std[i, j]), int(self.relay.n[i, j])

    def markdown(self, env: str) -> str:
        head = ["", *(LABELS[c] for c in self.cols)]
        lines = [
            f"**{env}: ordinary evaluation (d0) and relay failure rate (%) of SAC, the naive "
            "method and STA** (mean ± std over seeds / over (stranger, test agent) pairs; "
            f"ordinary rows: {self.ordinary_note})",
            "",
            "| " + " | ".join(head) + " |",
            "|" + "---|" * len(head),
        ]
        ret = [pm(*self.ordinary[c]["return"][:2]) for c in self.cols]
        fail = [pm(*self.ordinary[c]["failure"][:2], scale=100) for c in self.cols]
        lines.append("| ordinary return | " + " | ".join(ret) + " |")
        lines.append("| ordinary failure (%) | " + " | ".join(fail) + " |")
        for r in self.relay.rows:
            cells = [pm(*self.relay_cell(r, c)[:2], scale=100) for c in self.cols]
            lines.append(f"| relay, stranger {r} (%) | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"

    def csv_rows(self) -> list[dict[str, Any]]:
        rows = []
        for key, name, scale in (
            ("return", "ordinary_return", 1),
            ("failure", "ordinary_fail", 100),
        ):
            row: dict[str, Any] = {"row": name}
            for c in self.cols:
                m, s, n = self.ordinary[c][key]
                row.update({c: scale * m, f"{c}_std": scale * s, f"{c}_n": n})
            rows.append(row)
        for r in self.relay.rows:
            row = {"row": f"relay_{r}"}
            for c in self.cols:
                m, s, n = self.relay_cell(r, c)
                row.update({c: 100 * m, f"{c}_std": 100 * s, f"{c}_n": n})
            rows.append(row)
        return rows


def table4(
    pairs: list[dict[str, Any]],
    runs: dict[str, Path],
    row_order: Sequence[str],
    evaluation: dict[str, Any] | None = None,
) -> Table4:
    """Table 4 from the matrix's pairs; the ordinary rows from `evaluation` (a relayjax.evaluate
    summary.json) where given, else from the exported policies' own last evaluation."""
    cols = [c for c in ("sac", "naive", "sta") if c in runs]
    is_group = lambda g: lambda p: p["test_group"] == g  # noqa: E731
    relay = pair_tables.table_from_pairs(
        "table4",
        "relay failure rate (%)",
        pairs,
        [(LABELS[c], is_group(c), "failure_rate") for c in cols],
        row_order=row_order,
    )
    if evaluation is None:
        return Table4(cols, {c: ordinary_stats(runs[c]) for c in cols}, relay)
    note = f"{evaluation['episodes']} episodes of up to {evaluation['steps']} steps per agent"
    ordinary = ordinary_from_evaluation(evaluation, {c: runs[c] for c in cols})
    return Table4(cols, ordinary, relay, note)


def _pair(ours: float, theirs: float | None, digits: int) -> str:
    a = f"{ours:.{digits}f}" if math.isfinite(ours) else "-"
    return f"{a} / {'-' if theirs is None else f'{theirs:.{digits}f}'}"


def beside_paper_markdown(env: str, failure_rows: list[dict[str, str]], t4: Table4 | None) -> str:
    """The paper's Table 1 and Table 4 cell by cell, as 'ours / the paper's' means.

    failure_rows: matrix_failure.csv (rows by stranger group, % with _n counts); the paper's
    figures come from `relayjax.paper`, its rows and columns only (SA-PPO on Humanoid, ATLA-PPO
    elsewhere, as in the paper)."""
    from relayjax import paper

    p1, p4 = paper.table1(env), paper.table4(env)
    if not p1:
        return f"The paper has no tables for {env}.\n"
    ours = {r["stranger"]: r for r in failure_rows}

    def mine(stranger: str, col: str) -> float:
        row = ours.get(stranger, {})
        n = float(row.get(f"{col}_n", 0) or 0)
        return float(row.get(col, "nan")) if n > 0 else math.nan

    cols = list(next(iter(p1.values())))
    lines = [
        "**Table 1, relay failure rate (%): ours / the paper's** (means over pairs; the paper: "
        "gym MuJoCo, SAC and TD3 at 3M env steps, PPO at 1M)",
        "",
        "| stranger | " + " | ".join(cols) + " |",
        "|" + "---|" * (len(cols) + 1),
    ]
    for s, row in p1.items():
        cells = [_pair(mine(s, c), row[c][0], 1) for c in cols]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines.append("")
    if t4 is not None and p4:
        methods = list(paper.TABLE4_COLS)
        lines += [
            "**Table 4: ours / the paper's** (means; the paper's naive method had 16 pretrained "
            "agents)",
            "",
            "| | " + " | ".join(LABELS[m] for m in methods) + " |",
            "|" + "---|" * (len(methods) + 1),
        ]

        def ordinary(m: str, key: str) -> float:
            if m not in t4.cols:
                return math.nan
            return (100.0 if key == "failure" else 1.0) * t4.ordinary[m][key][0]

        for key, label, digits in (
            ("return", "ordinary return", 0),
            ("failure", "ordinary failure (%)", 1),
        ):
            cells = [_pair(ordinary(m, key), p4["ordinary"][m][key][0], digits) for m in methods]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        for r in (r for r in p4 if r != "ordinary"):
            cells = [
                _pair(100.0 * t4.relay_cell(r, m)[0], p4[r][m]["failure"][0], 1) for m in methods
            ]
            lines.append(f"| relay, stranger {r} (%) | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)
