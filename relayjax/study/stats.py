"""Means over seeds and pairs, their ratios, and the cells that show them."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def mean_std(xs: Sequence[float]) -> tuple[float, float, int]:
    v = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    if not v:
        return math.nan, math.nan, 0
    return float(np.mean(v)), float(np.std(v)), len(v)


def pm(m: float, s: float, scale: float = 1.0, digits: int = 1) -> str:
    if not math.isfinite(m):
        return "-"
    return f"{scale * m:.{digits}f} ± {scale * s:.{digits}f}"


def ratio(a: float, b: float) -> float:
    """a / b; inf for a > 0 = b, nan for 0 / 0 or missing numbers."""
    if not (math.isfinite(a) and math.isfinite(b)):
        return math.nan
    return a / b if b > 0 else (math.inf if a > 0 else math.nan)


def pct(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:.1f}%"


def times(x: float) -> str:
    return "∞" if x == math.inf else "-" if math.isnan(x) else f"{x:.2f}x"
