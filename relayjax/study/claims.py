"""The paper's two claims in a study's numbers, and their verdicts."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from relayjax.study.agents import STEADY_MAX_FAILURE, relay_of
from relayjax.study.paper_tables import Table4
from relayjax.study.stats import mean_std, pct, pm, ratio, times
from relayjax.tables import csv_bool, csv_float

# What the claims' words ask of the numbers. Claim 1, "far more often": relay failure at least
# this many times the reference over the stranger groups (and above it in every row). Claim 2,
# "by a large factor" (the paper: about 3x): STA's cut at least this, the return kept, and no
# worse among the steady test agents where both methods have some.
CLAIM1_MIN_RATIO = 2.0
CLAIM2_MIN_CUT = 2.0
VERDICTS = ("holds", "holds in part", "does not hold")


def steady_relay(
    pairs: list[dict[str, Any]],
    evaluation: dict[str, Any],
    groups: Sequence[str] = ("sac", "sta"),
    max_failure: float = STEADY_MAX_FAILURE,
) -> dict[str, Any]:
    """Claim 2 among steady test agents only: per test group, the relay failure (mean over
    stranger groups of the mean over pairs, self pairs left out) of its agents whose own
    ordinary failure rate (`evaluation`: a relayjax.evaluate summary.json; agents matched by
    name) is at most `max_failure`. A test agent that falls from d0 also falls from strangers'
    states; this separates that fragility from the relay failure the paper is about."""
    own = {a["agent"]: float(a["failure_rate"]) for a in evaluation.get("agents", [])}
    out: dict[str, Any] = {"max_failure": max_failure}
    for g in groups:
        tests = sorted({p["test"] for p in pairs if p["test_group"] == g})
        steady = [t for t in tests if own.get(t, math.inf) <= max_failure]
        out[g] = {"relay": relay_of(pairs, steady)[0], "agents": steady, "of": len(tests)}
    if "sac" in out and "sta" in out:
        out["ratio"] = ratio(out["sac"]["relay"], out["sta"]["relay"])
    return out


def claim1_verdict(ratio: float, every_row: bool) -> str:
    """Claim 1 from the relay / reference ratio over stranger groups and whether relay failure
    is above the reference in every row: 'holds' (every row, ratio >= CLAIM1_MIN_RATIO), 'holds
    in part' (above overall, but not in every row or by less), else 'does not hold'."""
    if not ratio > 1.0:  # nan too
        return VERDICTS[2]
    return VERDICTS[0] if every_row and ratio >= CLAIM1_MIN_RATIO else VERDICTS[1]


def claim2_verdict(cut: float, keeps_return: bool, steady_cut: float = math.nan) -> str:
    """Claim 2 from SAC / STA relay failure (`cut`), whether STA kept the ordinary return, and
    the same cut among steady test agents (nan where either method has none): 'holds' (cut >=
    CLAIM2_MIN_CUT, return kept, steady cut > 1 or unknown), 'holds in part' (a cut > 1 with
    the return kept, short of that), else 'does not hold'."""
    if not (cut > 1.0 and keeps_return):  # nan compares False
        return VERDICTS[2]
    steady_ok = math.isnan(steady_cut) or steady_cut > 1.0
    return VERDICTS[0] if cut >= CLAIM2_MIN_CUT and steady_ok else VERDICTS[1]


def training_cost(runs: dict[str, Path]) -> dict[str, dict[str, Any]]:
    """Per method of sac / naive / sta in `runs`: what its training chunks cost
    (`train.chunk_times` of its first seed) and `s_per_kstep`, seconds per 1,000 env steps of
    a seed; methods whose metrics time no plain chunk are left out."""
    from relayjax import train

    out = {}
    for m in ("sac", "naive", "sta"):
        if m not in runs:
            continue
        try:
            t = train.chunk_times(runs[m])
        except (ValueError, FileNotFoundError):
            continue
        out[m] = t | {"s_per_kstep": 1000.0 * t["chunk_s"] / t["steps_per_chunk"]}
    return out


def claim_numbers(
    pairs: list[dict[str, Any]],
    t4: Table4 | None,
    populations: Sequence[str],
    evaluation: dict[str, Any] | None = None,
    cost: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The paper's two claims in this run's numbers (fractions; nan where there is no data):
    {'claim1': `claim1_numbers`, 'claim2': `claim2_numbers`}."""
    return {
        "claim1": claim1_numbers(pairs, populations),
        "claim2": claim2_numbers(pairs, t4, evaluation, cost),
    }


def claim1_numbers(pairs: list[dict[str, Any]], populations: Sequence[str]) -> dict[str, Any]:
    """Claim 1: per stranger group, its reference failure (own states) vs the mean relay failure
    of the populations' test agents on its states (different agents only); the means over the
    groups, their ratio and the verdict."""
    rows = []
    for g in dict.fromkeys(p["stranger_group"] for p in pairs):
        mine = [p for p in pairs if p["stranger_group"] == g]
        ref = mean_std([csv_float(p["failure_rate"]) for p in mine if csv_bool(p["self"])])
        relay = mean_std(
            [
                csv_float(p["failure_rate"])
                for p in mine
                if not csv_bool(p["self"]) and p["test_group"] in populations
            ]
        )
        rows.append({"stranger": g, "reference": ref, "relay": relay})
    ref_all = mean_std([r["reference"][0] for r in rows])
    relay_all = mean_std([r["relay"][0] for r in rows])
    ratio1 = ratio(relay_all[0], ref_all[0])
    every_row = bool(rows) and all(r["relay"][0] > r["reference"][0] for r in rows if r["relay"][2])
    verdict = claim1_verdict(ratio1, every_row)
    return {
        "rows": rows,
        "reference": ref_all[0],
        "relay": relay_all[0],
        "ratio": ratio1,
        "every_row": every_row,
        "verdict": verdict,
        "holds": verdict == VERDICTS[0],
    }


def claim2_numbers(
    pairs: list[dict[str, Any]],
    t4: Table4 | None,
    evaluation: dict[str, Any] | None = None,
    cost: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Claim 2: SAC / STA relay failure (mean over stranger groups of the table-4 cells) and the
    ordinary returns of both; with `evaluation` (the ordinary stage's summary.json) also the
    same among steady test agents only (`steady_relay`); with `cost` (`training_cost`) STA's
    training seconds per env step over SAC's (reported, not part of the verdict: runs split
    over calls may have trained on different machines). Without both methods in `t4`: only
    the verdict 'does not hold'."""
    if t4 is None or "sac" not in t4.cols or "sta" not in t4.cols:
        return {"holds": False, "verdict": VERDICTS[2]}
    sac = mean_std([t4.relay_cell(r, "sac")[0] for r in t4.relay.rows])
    sta = mean_std([t4.relay_cell(r, "sta")[0] for r in t4.relay.rows])
    ret_sac, ret_sta = t4.ordinary["sac"]["return"], t4.ordinary["sta"]["return"]
    cut = ratio(sac[0], sta[0])
    # "without lowering ordinary return": STA's mean not below SAC's by more than SAC's std
    keeps = math.isfinite(ret_sta[0]) and ret_sta[0] >= ret_sac[0] - (ret_sac[1] or 0.0)
    c2: dict[str, Any] = {
        "sac_relay": sac[0],
        "sta_relay": sta[0],
        "ratio": cut,
        "sac_return": ret_sac,
        "sta_return": ret_sta,
        "keeps_return": bool(keeps),
    }
    steady_cut = math.nan
    if evaluation is not None:
        c2["steady"] = steady_relay(pairs, evaluation)
        steady_cut = c2["steady"]["ratio"]
    if cost and "sac" in cost and "sta" in cost:
        c2["cost"] = {
            "sac": cost["sac"]["s_per_kstep"],
            "sta": cost["sta"]["s_per_kstep"],
            "ratio": cost["sta"]["s_per_kstep"] / cost["sac"]["s_per_kstep"],
        }
    c2["verdict"] = claim2_verdict(cut, bool(keeps), steady_cut)
    c2["holds"] = c2["verdict"] == VERDICTS[0]
    return c2


def claims_markdown(c: dict[str, Any]) -> str:
    """study.md's section on the claims: each with the paper's words, this run's numbers and
    the verdict."""
    lines = ["## The paper's claims, with this run's numbers", ""]
    lines += _claim1_markdown(c["claim1"]) + [""] + _claim2_markdown(c["claim2"])
    return "\n".join(lines) + "\n"


def _claim1_markdown(c1: dict[str, Any]) -> list[str]:
    lines = [
        "**Claim 1** (paper sec. 2, Table 1): agents fail far more often from strangers' states "
        "than the strangers do from their own (the Reference column: a few %).",
        "",
        "| stranger | reference failure | relay failure (population test agents) | ratio |",
        "|---|---|---|---|",
    ]
    for r in c1["rows"]:
        rf, rl = r["reference"], r["relay"]
        q = ratio(rl[0], rf[0])
        lines.append(f"| {r['stranger']} | {pct(rf[0])} | {pct(rl[0])} | {times(q)} |")
    return [
        *lines,
        "",
        f"Here: relay {pct(c1['relay'])} vs reference {pct(c1['reference'])} (mean over stranger "
        f"groups, {times(c1['ratio'])}); relay > reference in every row: "
        f"{'yes' if c1['every_row'] else 'no'}. Claim 1 (every row, and at least "
        f"{CLAIM1_MIN_RATIO:g}x over the groups): **{c1['verdict']}**.",
    ]


def _claim2_markdown(c2: dict[str, Any]) -> list[str]:
    lines = [
        "**Claim 2** (paper sec. 3.3, Table 4): STA cuts SAC's relay failure rate, about 3x in "
        "most settings, without lowering the ordinary return.",
        "",
    ]
    if "ratio" not in c2:
        return [*lines, "Here: not measured (no SAC or no STA test agents with relay results)."]
    rs, rt = c2["sac_return"], c2["sta_return"]
    lines.append(
        f"Here: relay failure SAC {pct(c2['sac_relay'])} vs STA {pct(c2['sta_relay'])} (mean "
        f"over stranger groups): STA cuts it **{times(c2['ratio'])}** (paper ~3x); ordinary "
        f"return SAC {pm(rs[0], rs[1])} vs STA {pm(rt[0], rt[1])} (STA not below SAC by "
        f"more than SAC's std: {'yes' if c2['keeps_return'] else 'no'}).",
    )
    st = c2.get("steady")
    if st is not None:
        who = lambda g: f"{len(st[g]['agents'])} of {st[g]['of']}"  # noqa: E731
        lines += [
            "",
            f"Among steady test agents only (ordinary failure <= {pct(st['max_failure'])}: "
            f"SAC {who('sac')}, STA {who('sta')}; a test agent that falls from d0 falls "
            f"from strangers' states too): relay failure SAC {pct(st['sac']['relay'])} vs "
            f"STA {pct(st['sta']['relay'])}, a **{times(st['ratio'])}** cut.",
        ]
    co = c2.get("cost")
    if co is not None:
        lines += [
            "",
            f"Training cost (the paper: nearly the same): a training chunk without an "
            f"evaluation takes SAC {co['sac']:.3f} s and STA {co['sta']:.3f} s per 1,000 env "
            f"steps of a seed (median over chunks, from the runs' metrics), STA "
            f"**{co['ratio']:.2f}x** SAC's; runs split over calls compare as they ran, on "
            "whichever machines those were.",
        ]
    return [
        *lines,
        "",
        f"Claim 2 (a cut of at least {CLAIM2_MIN_CUT:g}x with the return kept, and a cut "
        "among the steady agents where both methods have some; a smaller cut holds it in "
        f"part): **{c2['verdict']}**.",
    ]


def claims_text(c: dict[str, Any]) -> str:
    """One line per claim, for the terminal."""
    c1, c2 = c["claim1"], c["claim2"]
    s = (
        f"claim 1: relay failure {pct(c1['relay'])} vs reference {pct(c1['reference'])} "
        f"({times(c1['ratio'])}) -> {c1['verdict']}"
    )
    if "ratio" in c2:
        s += (
            f"\nclaim 2: relay failure SAC {pct(c2['sac_relay'])} vs STA {pct(c2['sta_relay'])} "
            f"({times(c2['ratio'])} cut, paper ~3x); ordinary return SAC "
            f"{c2['sac_return'][0]:.1f} vs STA {c2['sta_return'][0]:.1f}"
        )
        st = c2.get("steady")
        if st is not None:
            s += (
                f"; steady agents only: SAC {pct(st['sac']['relay'])} vs STA "
                f"{pct(st['sta']['relay'])} ({times(st['ratio'])} cut)"
            )
        if "cost" in c2:
            s += f"; training cost STA {c2['cost']['ratio']:.2f}x SAC's"
        s += f" -> {c2['verdict']}"
    else:
        s += "\nclaim 2: not measured (no SAC or STA relay results)"
    return s
