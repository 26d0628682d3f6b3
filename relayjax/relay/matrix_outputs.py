"""A relay matrix's numbers and outputs: per-pair metrics, the tables aggregated over groups
(mean +- std), `MatrixResult` and the files it writes, the failure heatmap."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from relayjax.envs import Env
from relayjax.relay.matrix_agents import Agent, group_sort_key
from relayjax.relay.matrix_cache import load_pair, pair_path
from relayjax.relay.protocol import Protocol
from relayjax.relay.results import RelayResult
from relayjax.relay.states import StateSet
from relayjax.tables import Table, write_csv


def pair_metrics(res: RelayResult | None, protocol: Protocol) -> dict[str, float]:
    """The per-pair numbers of pairs.csv (failure rates as fractions) from per-state results."""
    n = 0 if res is None else int(res.terminated.shape[-1])
    out: dict[str, float] = {"n_states": n}
    nan = float("nan")
    mean = lambda x: float(np.mean(x)) if n else nan  # noqa: E731
    out["failure_rate"] = mean(res.failed()) if n else nan
    out["mean_return"] = mean(res.returns()) if n else nan
    out["mean_return_through"] = mean(res.returns_through()) if n else nan
    for ell in protocol.lengths:
        out[f"failure_L{ell}"] = mean(res.failed(ell)) if n else nan
        out[f"return_L{ell}"] = mean(res.returns(ell)) if n else nan
    for thr in protocol.thresholds:
        out[f"failure_ret_lt{_num(thr)}"] = mean(res.failed_by_return(thr)) if n else nan
    return out


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else str(x)


def aggregate(
    pairs: list[dict[str, Any]],
    strangers: list[dict[str, Any]],
    metric: str,
    title: str,
    scale: float = 1.0,
    test_groups: Sequence[str] | None = None,
) -> Table:
    """Mean +- std of `metric` over pairs by (stranger group, test group); the Reference column
    from the included strangers' self pairs."""
    rows = sorted({s["group"] for s in strangers if s["included"]}, key=group_sort_key)
    groups = test_groups or sorted({p["test_group"] for p in pairs}, key=group_sort_key)
    cols = ["Reference", *groups]
    vals: dict[tuple[int, int], list[float]] = {}
    for p in pairs:
        if p["stranger_group"] not in rows:
            continue
        i = rows.index(p["stranger_group"])
        j = 0 if p["self"] else 1 + groups.index(p["test_group"])
        v = p[metric]
        if v is not None and math.isfinite(v):
            vals.setdefault((i, j), []).append(float(v))
    shape = (len(rows), len(cols))
    mean, std, n = np.full(shape, np.nan), np.full(shape, np.nan), np.zeros(shape, int)
    for (i, j), v in vals.items():
        mean[i, j], std[i, j], n[i, j] = np.mean(v), np.std(v), len(v)
    return Table(title, metric, rows, cols, mean, std, n, scale)


@dataclasses.dataclass
class MatrixResult:
    """Everything relay_matrix computed: per-pair rows, per-stranger rows, aggregated tables."""

    protocol: Protocol
    env: str
    pairs: list[dict[str, Any]]
    strangers: list[dict[str, Any]]
    failure: Table
    returns: Table
    variants: list[Table]
    timings: dict[str, float]
    agents: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # Agent.provenance

    def pair(self, stranger: str, test: str) -> dict[str, Any]:
        for p in self.pairs:
            if p["stranger"] == stranger and p["test"] == test:
                return p
        raise KeyError(f"no pair ({stranger!r}, {test!r})")

    def write(self, out: str | os.PathLike, heatmap: bool = True) -> None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_csv(out / "pairs.csv", self.pairs)
        write_csv(out / "strangers.csv", self.strangers)
        for name, t in (("failure", self.failure), ("return", self.returns)):
            (out / f"matrix_{name}.md").write_text(t.markdown())
            (out / f"matrix_{name}.tex").write_text(t.latex())
            write_csv(out / f"matrix_{name}.csv", t.csv_rows())
        (out / "matrix_variants.md").write_text("\n".join(t.markdown() for t in self.variants))
        long = []
        for t in self.variants:
            for r in t.csv_rows():
                for c in t.cols:
                    long.append(
                        {
                            "metric": t.metric,
                            "stranger": r["stranger"],
                            "test": c,
                            "mean": r[c],
                            "std": r[f"{c}_std"],
                            "n": r[f"{c}_n"],
                        }
                    )
        write_csv(out / "matrix_variants.csv", long)
        summary = {
            "env": self.env,
            "protocol": self.protocol.to_dict(),
            "flagged": [s["stranger"] for s in self.strangers if s["flagged"]],
            "excluded": [s["stranger"] for s in self.strangers if not s["included"]],
            "n_pairs": sum(not p["self"] for p in self.pairs),
            "agents": self.agents,
            "timings_s": self.timings,
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True))
        if heatmap:
            plot_heatmap(self.failure, out / "heatmap_failure.png")


def plot_heatmap(table: Table, path: str | os.PathLike) -> None:
    """The failure matrix as an annotated heatmap (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r, c = table.mean.shape
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * c, 1.0 + 0.6 * r))
    im = ax.imshow(table.scale * table.mean, cmap="Reds", vmin=0, vmax=100, aspect="auto")
    ax.set_xticks(range(c), table.cols)
    ax.set_yticks(range(r), table.rows)
    ax.set_xlabel("test agent")
    ax.set_ylabel("stranger")
    ax.axvline(0.5, color="k", lw=1)
    for i in range(r):
        for j in range(c):
            ax.text(
                j, i, table.cell(i, j).replace(" ± ", "\n± "), ha="center", va="center", fontsize=8
            )
    fig.colorbar(im, ax=ax, label="failure rate (%)")
    ax.set_title(table.title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def collect(
    env: Env,
    agents: list[Agent],
    strangers: list[Agent],
    included: list[Agent],
    sets: dict[str, StateSet],
    protocol: Protocol,
    out: Path,
) -> MatrixResult:
    pairs: list[dict[str, Any]] = []
    stranger_rows: list[dict[str, Any]] = []
    for s in strangers:
        st = sets[s.sha256]
        inc = s in included
        ref = pair_metrics(st.reference, protocol)
        selfp = pair_path(out, s, s, env, protocol)
        recheck = pair_metrics(load_pair(selfp)[1], protocol) if selfp.is_file() else None
        stranger_rows.append(
            {
                "stranger": s.label,
                "group": s.group,
                "included": inc,
                "flagged": st.flagged,
                "flag_reason": st.meta.get("flag_reason", ""),
                "n_states": len(st),
                "n_test_states": int(len(st.test_indices(protocol))) if len(st) else 0,
                "reference_failure_rate": ref["failure_rate"],
                "reference_return": ref["mean_return"],
                # the stranger again on its passed states, inside the matrix batch: > 0 only where
                # replays are not bit-exact (GPU batch shapes); a measure of that noise
                "self_recheck_failure_rate": recheck["failure_rate"] if recheck else float("nan"),
                "mean_episode_return": st.meta.get("mean_episode_return"),
                "mean_kept_return": st.meta.get("mean_kept_return"),
                "file": str(s.path),
            }
        )
        if not inc:
            continue
        pairs.append(_pair_row(s, s, True, ref))
        for t in agents:
            if t is s:
                continue
            path = pair_path(out, s, t, env, protocol)
            res = load_pair(path)[1] if path.is_file() else None
            pairs.append(_pair_row(s, t, False, pair_metrics(res, protocol)))
    groups = sorted({a.group for a in agents}, key=group_sort_key)
    tab = lambda metric, title, scale=1.0: aggregate(  # noqa: E731
        pairs, stranger_rows, metric, title, scale, groups
    )
    lf = f"L = {protocol.length}"
    failure = tab("failure_rate", f"{env.name}: relay failure rate (%), {lf}", 100.0)
    returns = tab("mean_return", f"{env.name}: mean {protocol.length}-step return")
    variants = [
        tab(f"failure_L{ell}", f"{env.name}: failure rate (%) within L = {ell}", 100.0)
        for ell in protocol.lengths
    ]
    variants += [
        tab(
            f"failure_ret_lt{_num(thr)}",
            f"{env.name}: failure = {protocol.length}-step return < {_num(thr)} (%)",
            100.0,
        )
        for thr in protocol.thresholds
    ]
    provenance = [a.provenance() for a in agents]
    return MatrixResult(
        protocol, env.name, pairs, stranger_rows, failure, returns, variants, {}, provenance
    )


def _pair_row(s: Agent, t: Agent, is_self: bool, metrics: dict[str, float]) -> dict[str, Any]:
    return {
        "stranger": s.label,
        "stranger_group": s.group,
        "test": t.label,
        "test_group": t.group,
        "self": is_self,
        **metrics,
        "stranger_file": str(s.path),
        "test_file": str(t.path),
    }
