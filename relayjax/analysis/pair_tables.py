"""Tables over a relay matrix's pairs: one column per set of test agents (a variant, or a
failure definition), rows the stranger groups, cells mean +- std over (stranger, test agent)
pairs, self pairs never counted. The paper's ablation tables and Table 4 are such tables.

Failure-definition tables (no relay run repeated: `failure_definition_tables(matrix_dir)` reads
one relay_matrix run's per-L' and per-threshold results):
  L        failure within L' = 500 / 200 / 100 / 50 steps                      appendix G
  thr      failure = L-step return (played on through terminations) < 500 / 1000 / 1500; the
           first column is the simulator's own failure definition               appendix F
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from relayjax.relay import Protocol
from relayjax.tables import Table, csv_bool, csv_float, read_csv, write_csv

FAILURE_ABLATIONS = ("L", "thr")


def number_label(x: float) -> str:
    """500.0 -> '500', 0.5 -> '0.5': a value as a column label shows it."""
    return str(int(x)) if float(x).is_integer() else str(x)


@dataclasses.dataclass
class AblationTable(Table):
    """Failure rate (%) per stranger group (rows) and column (SAC baseline and variants); `name`
    names its files (table_NAME.md / .tex / .csv, bars_NAME.png)."""

    name: str = ""
    scale: float = 100.0

    def write(self, out: str | os.PathLike, bars: bool = True) -> dict[str, Path]:
        from relayjax.analysis import plots

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        paths = {
            "md": out / f"table_{self.name}.md",
            "tex": out / f"table_{self.name}.tex",
            "csv": out / f"table_{self.name}.csv",
        }
        paths["md"].write_text(self.markdown())
        paths["tex"].write_text(self.latex())
        write_csv(paths["csv"], self.csv_rows())
        if bars and self.rows:
            paths["bars"] = plots.grouped_bars(
                self.rows,
                self.cols,
                100 * self.mean,
                100 * self.std,
                out / f"bars_{self.name}.png",
                ylabel="relay failure rate (%)",
                title=self.title,
            )
        return paths


def table_from_pairs(
    name: str,
    title: str,
    pairs: Sequence[Mapping[str, Any]],
    columns: Sequence[tuple[str, Callable[[Mapping[str, Any]], bool], str]],
    row_order: Sequence[str] | None = None,
) -> AblationTable:
    """Aggregate pairs.csv-style rows (relay_matrix) into a table.

    columns: (label, which pairs belong to it, which metric of the pair to use); self pairs
    (the reference) are never counted. Rows: the pairs' stranger groups (row_order first).
    """
    pairs = [p for p in pairs if not csv_bool(p.get("self", False))]
    groups = list(row_order or [])
    for p in pairs:
        if p["stranger_group"] not in groups:
            groups.append(str(p["stranger_group"]))
    shape = (len(groups), len(columns))
    mean, std, n = np.full(shape, np.nan), np.full(shape, np.nan), np.zeros(shape, int)
    for j, (_, belongs, metric) in enumerate(columns):
        for i, g in enumerate(groups):
            vals = [csv_float(p[metric]) for p in pairs if p["stranger_group"] == g and belongs(p)]
            vals = [v for v in vals if math.isfinite(v)]
            if vals:
                mean[i, j], std[i, j], n[i, j] = np.mean(vals), np.std(vals), len(vals)
    keep = [i for i in range(len(groups)) if n[i].sum() > 0]
    return AblationTable(
        title=title,
        metric="relay failure rate",
        rows=[groups[i] for i in keep],
        cols=[c[0] for c in columns],
        mean=mean[keep],
        std=std[keep],
        n=n[keep],
        name=name,
    )


def failure_definition_tables(
    matrix_dir: str | os.PathLike,
    test_groups: Sequence[str] = ("sac",),
    out: str | os.PathLike | None = None,
) -> dict[str, AblationTable]:
    """The 'L' and 'thr' tables from one relay_matrix run (no relay run repeated): rows stranger
    groups; columns, for each test group, failure within each L' (largest first, as the paper)
    and failure = L-step return < each threshold after the simulator's own definition. Written
    to `out` (default matrix_dir/ablations) as table_L.* and table_thr.*."""

    d = Path(matrix_dir)
    if not (d / "pairs.csv").is_file() or not (d / "summary.json").is_file():
        raise FileNotFoundError(f"{d} is not a relay_matrix output directory (no pairs.csv)")
    summary = json.loads((d / "summary.json").read_text())
    proto = Protocol(**summary["protocol"])
    pairs = read_csv(d / "pairs.csv")
    found = sorted({p["test_group"] for p in pairs})
    missing = [g for g in test_groups if g not in found]
    if missing:
        raise ValueError(f"test group(s) {missing} not in {d}; it has {found}")
    lab = lambda g: g.upper() if g.isalnum() else g  # noqa: E731
    is_group = lambda g: lambda p: p["test_group"] == g  # noqa: E731
    l_cols, t_cols = [], []
    for g in test_groups:
        for ell in sorted(set(proto.lengths) | {proto.length}, reverse=True):
            metric = "failure_rate" if ell == proto.length else f"failure_L{ell}"
            l_cols.append((f"{lab(g)}_L={ell}", is_group(g), metric))
        t_cols.append((f"{lab(g)}_Mujoco", is_group(g), "failure_rate"))
        for thr in proto.thresholds:
            t_cols.append(
                (
                    f"{lab(g)}_<{number_label(thr)}",
                    is_group(g),
                    f"failure_ret_lt{number_label(thr)}",
                )
            )
    env = summary.get("env", "?")
    tables = {
        "L": table_from_pairs(
            "L", f"{env}: relay failure rate (%) within L' steps of the take-over", pairs, l_cols
        ),
        "thr": table_from_pairs(
            "thr",
            f"{env}: failure defined by the simulator (Mujoco) or by the {proto.length}-step "
            "return below a threshold (%)",
            pairs,
            t_cols,
        ),
    }
    dest = Path(out) if out is not None else d / "ablations"
    for t in tables.values():
        t.write(dest)
    return tables
