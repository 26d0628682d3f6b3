"""Q detection's records, tables and figure (paper Table 2): per-pair per-state values and
outcomes (`PairRecord`, `OwnRecord`, `DetectionResult` and the files it writes), the table
aggregated by (test group, stranger group), and the value histograms. Aggregation: see
relayjax.analysis.q_detection."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from relayjax.tables import write_csv
from relayjax.train import jsonable


def roc_auc(value: np.ndarray, failed: np.ndarray) -> float:
    """ROC-AUC of the value as a failure predictor (lower value => failure): the probability
    that a random failed state has a lower value than a random passed one (ties count half).
    NaN when there are no failed or no passed states (the AUC is undefined)."""
    from sklearn.metrics import roc_auc_score

    value = np.asarray(value, float)
    failed = np.asarray(failed, bool)
    if value.shape != failed.shape:
        raise ValueError(f"value {value.shape} and failed {failed.shape} must have one shape")
    ok = np.isfinite(value)
    value, failed = value[ok], failed[ok]
    if failed.all() or not failed.any():
        return float("nan")
    return float(roc_auc_score(failed, -value))


# --------------------------------------------------------------------------------------------
# Per-state data


@dataclasses.dataclass
class PairRecord:
    """One (stranger, test agent) pair, per state [n]: the states the test agent got."""

    stranger: str
    stranger_group: str
    test: str
    test_group: str
    state_index: np.ndarray  # [n] int: rows of the stranger's state set
    value: np.ndarray  # [n] the test agent's Q(s, pi(s)) (or V(s)) at take-over
    failed: np.ndarray  # [n] bool: the test agent terminated within L steps
    test_return: np.ndarray  # [n] its L-step return (up to termination)
    ref_return: np.ndarray  # [n] the stranger's own L-step return from the state (reference)

    def __len__(self) -> int:
        return int(self.state_index.shape[0])

    @property
    def auc(self) -> float:
        return roc_auc(self.value, self.failed)


@dataclasses.dataclass
class OwnRecord:
    """A test agent's value on its own controllable states (all of its sample)."""

    test: str
    test_group: str
    value: np.ndarray  # [n]


@dataclasses.dataclass
class DetectionResult:
    env: str
    length: int  # L
    value_label: str
    pairs: list[PairRecord]
    own: list[OwnRecord]

    def table(self) -> DetectionTable:
        return detection_table(self)

    def write(self, out: str | os.PathLike, histogram: bool = True) -> dict[str, Path]:
        """Write every output file into `out` (see the module docstring); returns their paths."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        tab = self.table()
        paths = {
            "md": out / "detection.md",
            "tex": out / "detection.tex",
            "csv": out / "detection.csv",
            "pairs": out / "detection_pairs.csv",
            "states": out / "detection_states.csv",
            "summary": out / "summary.json",
        }
        paths["md"].write_text(tab.markdown())
        paths["tex"].write_text(tab.latex())
        write_csv(paths["csv"], tab.rows)
        write_csv(paths["pairs"], pair_rows(self))
        write_csv(paths["states"], state_rows(self))
        summary = {
            "env": self.env,
            "L": self.length,
            "value": self.value_label,
            "n_pairs": len(self.pairs),
            "tests": sorted({p.test for p in self.pairs}),
            "strangers": sorted({p.stranger for p in self.pairs}),
            "rows": tab.rows,
        }
        paths["summary"].write_text(json.dumps(jsonable(summary), indent=1, sort_keys=True))
        if histogram:
            paths["hist"] = plot_value_histograms(self, out / "q_hist.png")
        return paths


def _stats(x: np.ndarray) -> tuple[float, float]:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return (float(np.mean(x)), float(np.std(x))) if x.size else (float("nan"), float("nan"))


def pm(mean: float, std: float) -> str:
    """'mean ± std' with precision by magnitude (0 decimals from 100, 1 from 10, else 2)."""
    if not math.isfinite(mean):
        return "-"
    big = max(abs(mean), abs(std) if math.isfinite(std) else 0.0)
    d = 0 if big >= 100 else 1 if big >= 10 else 2
    return f"{mean:.{d}f} ± {std:.{d}f}"


@dataclasses.dataclass
class DetectionTable:
    """Table 2: one row per (test group, stranger group)."""

    title: str
    value_label: str
    rows: list[dict[str, Any]]

    def _cells(self, r: dict[str, Any]) -> list[str]:
        c = lambda k: pm(r[f"{k}_mean"], r[f"{k}_std"])  # noqa: E731
        f = lambda x, d=2: "-" if not math.isfinite(x) else f"{x:.{d}f}"  # noqa: E731
        return [
            r["test_group"],
            r["stranger_group"],
            str(r["n_fail"]),
            c("fail_ref_return"),
            c("fail_test_return"),
            c("fail_value"),
            str(r["n_pass"]),
            c("pass_ref_return"),
            c("pass_test_return"),
            c("pass_value"),
            c("own_value"),
            f(r["auc"]),
            f(r["auc_pooled"]),
        ]

    @property
    def header(self) -> list[str]:
        v = self.value_label
        return [
            "Test",
            "Stranger",
            "n fail",
            "Fail: Reference Return",
            "Fail: Test Return",
            f"Fail: {v}",
            "n pass",
            "Pass: Reference Return",
            "Pass: Test Return",
            f"Pass: {v}",
            f"Own states: {v}",
            "AUC",
            "AUC pooled",
        ]

    def markdown(self) -> str:
        lines = [f"**{self.title}**", "", "| " + " | ".join(self.header) + " |"]
        lines.append("|" + "---|" * len(self.header))
        lines += ["| " + " | ".join(self._cells(r)) + " |" for r in self.rows]
        return "\n".join(lines) + "\n"

    def latex(self) -> str:
        esc = lambda s: s.replace("_", r"\_").replace("%", r"\%")  # noqa: E731
        v = esc(self.value_label).replace("pi", r"\pi")
        v = f"${v}$"
        lines = [
            f"% {self.title}",
            r"\begin{tabular}{ll" + "c" * 11 + "}",
            r"\toprule",
            r"& & \multicolumn{4}{c}{Failure States} & \multicolumn{4}{c}{Success States} & & & \\",
            r"\cmidrule(lr){3-6}\cmidrule(lr){7-10}",
            " & ".join(
                ["Test", "Stranger", "$n$", "Reference Return", "Test Return", v]
                + ["$n$", "Reference Return", "Test Return", v, f"Own {v}", "AUC", "AUC pooled"]
            )
            + r" \\",
            r"\midrule",
        ]
        for r in self.rows:
            cells = [esc(x).replace("±", r"$\pm$") for x in self._cells(r)]
            lines.append(" & ".join(cells) + r" \\")
        lines += [r"\bottomrule", r"\end{tabular}"]
        return "\n".join(lines) + "\n"


def detection_table(data: DetectionResult) -> DetectionTable:
    """Aggregate the pairs by (test group, stranger group), in first-appearance order."""
    keys: list[tuple[str, str]] = []
    for p in data.pairs:
        if (p.test_group, p.stranger_group) not in keys:
            keys.append((p.test_group, p.stranger_group))
    rows = []
    for tg, sg in keys:
        ps = [p for p in data.pairs if p.test_group == tg and p.stranger_group == sg]
        cat = lambda f, ps=ps: np.concatenate([getattr(p, f) for p in ps])  # noqa: E731
        failed, value = cat("failed"), cat("value")
        test_ret, ref_ret = cat("test_return"), cat("ref_return")
        own = [o.value for o in data.own if o.test_group == tg]
        own_v = np.concatenate(own) if own else np.zeros(0)
        aucs = [a for a in (p.auc for p in ps) if math.isfinite(a)]
        row: dict[str, Any] = {
            "test_group": tg,
            "stranger_group": sg,
            "n_pairs": len(ps),
            "n_states": int(failed.size),
            "n_fail": int(failed.sum()),
            "n_pass": int((~failed).sum()),
            "failure_rate": float(failed.mean()) if failed.size else float("nan"),
        }
        for part, m in (("fail", failed), ("pass", ~failed)):
            for name, x in (("ref_return", ref_ret), ("test_return", test_ret), ("value", value)):
                row[f"{part}_{name}_mean"], row[f"{part}_{name}_std"] = _stats(x[m])
        row["own_value_mean"], row["own_value_std"] = _stats(own_v)
        row["n_own"] = int(own_v.size)
        row["auc"] = float(np.mean(aucs)) if aucs else float("nan")
        row["auc_pairs"] = len(aucs)
        row["auc_pooled"] = roc_auc(value, failed)
        rows.append(row)
    title = (
        f"{data.env}: {data.value_label} of test agents at relay start states, failed vs passed "
        f"(L = {data.length}); AUC: lower value predicts failure"
    )
    return DetectionTable(title, data.value_label, rows)


def pair_rows(data: DetectionResult) -> list[dict[str, Any]]:
    rows = []
    for p in data.pairs:
        rows.append(
            {
                "stranger": p.stranger,
                "stranger_group": p.stranger_group,
                "test": p.test,
                "test_group": p.test_group,
                "n_states": len(p),
                "failure_rate": float(np.mean(p.failed)) if len(p) else float("nan"),
                "value_failed": _stats(p.value[p.failed])[0],
                "value_passed": _stats(p.value[~p.failed])[0],
                "auc": p.auc,
            }
        )
    return rows


def state_rows(data: DetectionResult) -> list[dict[str, Any]]:
    rows = []
    for p in data.pairs:
        for i in range(len(p)):
            rows.append(
                {
                    "stranger": p.stranger,
                    "test": p.test,
                    "state_index": int(p.state_index[i]),
                    "value": float(p.value[i]),
                    "failed": bool(p.failed[i]),
                    "test_return": float(p.test_return[i]),
                    "ref_return": float(p.ref_return[i]),
                }
            )
    return rows


def plot_value_histograms(data: DetectionResult, path: str | os.PathLike) -> Path:
    """One panel per (test group, stranger group): the test agents' values on failed states,
    passed states and their own states (dashed lines: means)."""
    from relayjax.analysis import plots

    panels: dict[str, dict[str, np.ndarray]] = {}
    for r in detection_table(data).rows:
        tg, sg = r["test_group"], r["stranger_group"]
        ps = [p for p in data.pairs if p.test_group == tg and p.stranger_group == sg]
        v = np.concatenate([p.value for p in ps])
        f = np.concatenate([p.failed for p in ps])
        own = [o.value for o in data.own if o.test_group == tg]
        auc = f"{r['auc']:.2f}" if math.isfinite(r["auc"]) else "- (one class only)"
        panels[f"test {tg} / stranger {sg}  (AUC {auc})"] = {
            "failed": v[f],
            "passed": v[~f],
            "own states": np.concatenate(own) if own else np.zeros(0),
        }
    colors = {"failed": plots.FAIL_COLOR, "passed": plots.PASS_COLOR, "own states": "#1f77b4"}
    return plots.histograms(
        panels,
        path,
        xlabel=data.value_label,
        title=f"{data.env}: value at take-over (L = {data.length})",
        colors=colors,
    )
