"""Result tables and CSV files shared by the relay matrix and the analyses.

`Table` is a matrix of mean +- std cells (rows: stranger groups; columns: test groups or
variants) rendered as Markdown, LaTeX (booktabs) and CSV rows; `write_csv` / `read_csv` are the
one CSV format of every output directory (floats to 6 significant digits, NaN as 'nan',
written atomically so that a killed run never leaves half a file).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


@dataclasses.dataclass
class Table:
    """An aggregated matrix: rows stranger groups, columns 'Reference' + test groups."""

    title: str
    metric: str
    rows: list[str]
    cols: list[str]
    mean: np.ndarray  # [R, C]
    std: np.ndarray
    n: np.ndarray  # pairs (strangers for Reference) behind each cell
    scale: float = 1.0  # 100 for rates shown in %

    def cell(self, i: int, j: int, digits: int = 1) -> str:
        if self.n[i, j] == 0 or not math.isfinite(self.mean[i, j]):
            return "-"
        m, s = self.scale * self.mean[i, j], self.scale * self.std[i, j]
        return f"{m:.{digits}f} ± {s:.{digits}f}"

    def markdown(self) -> str:
        head = ["Stranger \\ Test", *self.cols]
        lines = [f"**{self.title}**", "", "| " + " | ".join(head) + " |"]
        lines.append("|" + "---|" * len(head))
        for i, r in enumerate(self.rows):
            cells = [self.cell(i, j) for j in range(len(self.cols))]
            lines.append("| " + " | ".join([r, *cells]) + " |")
        return "\n".join(lines) + "\n"

    def latex(self) -> str:
        esc = lambda s: s.replace("_", r"\_").replace("%", r"\%")  # noqa: E731
        cols = "l" + "c" * len(self.cols)
        lines = [f"% {self.title}", rf"\begin{{tabular}}{{{cols}}}", r"\toprule"]
        lines.append(" & ".join(["Stranger", *map(esc, self.cols)]) + r" \\")
        lines.append(r"\midrule")
        for i, r in enumerate(self.rows):
            cells = [self.cell(i, j).replace("±", r"$\pm$") for j in range(len(self.cols))]
            lines.append(" & ".join([esc(r), *cells]) + r" \\")
        lines += [r"\bottomrule", r"\end{tabular}"]
        return "\n".join(lines) + "\n"

    def csv_rows(self) -> list[dict[str, Any]]:
        rows = []
        for i, r in enumerate(self.rows):
            row: dict[str, Any] = {"stranger": r}
            for j, c in enumerate(self.cols):
                row[c] = self.scale * self.mean[i, j]
                row[f"{c}_std"] = self.scale * self.std[i, j]
                row[f"{c}_n"] = int(self.n[i, j])
            rows.append(row)
        return rows


def _fmt(v: Any) -> Any:
    if isinstance(v, float | np.floating):
        return "nan" if not math.isfinite(v) else f"{float(v):.6g}"
    return v


def write_csv(path: str | os.PathLike, rows: Sequence[Mapping[str, Any]]) -> Path:
    """Rows of dicts to CSV (union of keys, first-appearance order), written atomically."""
    path = Path(path)
    fields: list[str] = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(v) for k, v in r.items()})
    os.replace(tmp, path)
    return path


def read_csv(path: str | os.PathLike) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def csv_float(cell: Any) -> float:
    """A CSV cell as a float; NaN for an empty or non-numeric one."""
    try:
        return float(cell)
    except (TypeError, ValueError):
        return float("nan")


def csv_bool(cell: Any) -> bool:
    """A CSV cell (or a bool) as a bool: True, 'true', '1' or 'yes' in any case."""
    return cell is True or str(cell).strip().lower() in ("true", "1", "yes")
