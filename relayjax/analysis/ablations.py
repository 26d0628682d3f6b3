"""Runners for the paper's ablation tables: each trains the variants, relay-evaluates them against
the same strangers, and writes one table (rows: stranger algorithm; columns: SAC and the
variants; cells: failure rate, mean +- std over (stranger, test agent) pairs, as Table 1).

Training ablations (`run_ablation(name, ...)`; `ABLATIONS` lists them with the paper's values):
  n_c      STA, number of candidates N_c (1, 2, 5)                              paper Table 5
  gamma    STA, candidate criterion gamma (1.0, 1.1, 1.3, 1.6)                  appendix C
  l_r      naive method, steps played from a pool state L_r (50, 100, 200, 500) appendix B
  replay   SAC with a replay buffer as large as the run ("unlimited") and STA    appendix D
  score    STA with the average-reward score instead of the lambda-step sum      appendix E
  n_a      naive method, number of pretrained agents N_a (1, 2, 4, 8, 16)        paper Table 3
Failure-definition ablations (no training; `failure_definition_tables(matrix_dir)` reads one
relay_matrix run's per-L' and per-threshold results):
  L        failure within L' = 500 / 200 / 100 / 50 steps                      appendix G
  thr      failure = L-step return (played on through terminations) < 500 / 1000 / 1500; the
           first column is the simulator's own failure definition               appendix F

    python -m relayjax.analysis.ablations n_c --env hopper --out results/ablations/n_c
    python -m relayjax.analysis.ablations gamma --values 1.0 1.6 --strangers runs/hopper/sac ...
    python -m relayjax.analysis.ablations failure --matrix results/hopper --test-group sac

Layout of `out`: strangers/<algo>/ (trained strangers, unless --strangers), pretrained/ and
pretrained_states/ (naive method's N_a agents and their state files), variants/<slug>/ (one
training run per column), matrix/ (the relay_matrix run: all its files and caches),
table_<name>.{md,tex,csv} and bars_<name>.png. Every step is skipped when its output exists
(a finished run directory, a state file, cached relay pairs), so a killed runner resumes.

Defaults are tiny (preset 'tiny', a few hundred env steps, a short relay protocol) so that the
whole pipeline runs on a CPU; pass `--preset default --steps 1e6` and the paper's protocol on a GPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from relayjax import compile_cache
from relayjax.analysis.pair_tables import (
    AblationTable,
    failure_definition_tables,
    number_label,
    table_from_pairs,
)
from relayjax.relay import Protocol
from relayjax.sources import SMALL_STA_ARGS

if TYPE_CHECKING:
    from relayjax.train import RunSpec

# A relay protocol small enough for CPU runs of the tiny preset (the paper's is Protocol()).
TINY_PROTOCOL = Protocol(
    episodes=8,
    horizon=200,
    eta=0.5,
    states_per_episode=2,
    length=100,
    lengths=(25, 50, 100),
    thresholds=(50.0, 100.0, 150.0),
)


@dataclasses.dataclass(frozen=True)
class Variant:
    """One column: a training run of `algo` with config overrides and reset-source flags."""

    label: str
    algo: str = "sac"
    overrides: tuple[tuple[str, Any], ...] = ()
    source_args: tuple[tuple[str, Any], ...] = ()
    needs_pretrained: bool = False  # the naive method: --init-states from pretrained agents
    num_pretrained: int = 0  # how many of them (N_a)

    @property
    def slug(self) -> str:
        return "".join(c if c.isalnum() or c in "-_." else "_" for c in self.label)


def _sta(**kw: Any) -> tuple[tuple[str, Any], ...]:
    return tuple(sorted({"sta": True, **kw}.items()))


def _naive(**kw: Any) -> tuple[tuple[str, Any], ...]:
    return tuple(sorted(kw.items()))


@dataclasses.dataclass(frozen=True)
class Ablation:
    name: str
    title: str
    values: tuple[Any, ...]  # the paper's
    make: Callable[[Any, int], Variant]  # (value, run steps) -> variant
    extra: tuple[Callable[[int], Variant], ...] = ()  # more columns besides SAC and the values


def _replay_variant(value: Any, steps: int) -> Variant:
    if value == "unlimited":
        # as large as everything the run will collect: nothing is ever overwritten
        return Variant("SAC_replay=inf", "sac", (("buffer_size", int(steps)),))
    return Variant(f"SAC_replay={value}", "sac", (("buffer_size", int(value)),))


ABLATIONS: dict[str, Ablation] = {
    "n_c": Ablation(
        "n_c",
        "STA with different numbers of candidates N_c",
        (1, 2, 5),
        lambda v, s: Variant(f"STA_N_c={v}", "sac", (), _sta(sta_candidates=int(v))),
    ),
    "gamma": Ablation(
        "gamma",
        "STA with different candidate criteria gamma",
        (1.0, 1.1, 1.3, 1.6),
        lambda v, s: Variant(f"STA_gamma={number_label(v)}", "sac", (), _sta(sta_gamma=float(v))),
    ),
    "l_r": Ablation(
        "l_r",
        "the naive method with different playing lengths L_r",
        (50, 100, 200, 500),
        lambda v, s: Variant(
            f"Naive_L_r={v}", "sac", (), _naive(pool_steps=int(v)), True, num_pretrained=-1
        ),
    ),
    "replay": Ablation(
        "replay",
        "SAC with an unlimited replay buffer",
        ("unlimited",),
        _replay_variant,
        extra=(lambda s: Variant("STA", "sac", (), _sta()),),
    ),
    "score": Ablation(
        "score",
        "STA with the average reward as scoring function",
        ("avg",),
        lambda v, s: Variant(f"STA_score={v}", "sac", (), _sta(sta_score=str(v))),
        extra=(lambda s: Variant("STA", "sac", (), _sta()),),
    ),
    "n_a": Ablation(
        "n_a",
        "the naive method with different numbers of pretrained agents N_a",
        (1, 2, 4, 8, 16),
        lambda v, s: Variant(f"Naive_N_a={v}", "sac", (), (), True, num_pretrained=int(v)),
    ),
}


def variants_of(name: str, values: Sequence[Any] | None, steps: int) -> list[Variant]:
    """The columns of ablation `name` besides the SAC baseline (values default to the paper's)."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; choose one of {', '.join(ABLATIONS)}")
    ab = ABLATIONS[name]
    vals = tuple(values) if values else ab.values
    out = [ab.make(v, steps) for v in vals] + [f(steps) for f in ab.extra]
    labels = [v.label for v in out]
    if len(set(labels)) != len(labels):
        raise ValueError(f"ablation {name}: repeated values {list(vals)}")
    return out


# --------------------------------------------------------------------------------------------
# Tables


# --------------------------------------------------------------------------------------------
# Training runner


@dataclasses.dataclass
class AblationResult:
    table: AblationTable
    matrix_dir: Path
    variant_dirs: dict[str, Path]
    stranger_dirs: list[Path]
    paths: dict[str, Path]


@dataclasses.dataclass(frozen=True)
class _Runs:
    """What every training run of one ablation shares: how its `RunSpec`s are made (`spec`)
    and trained (`train`)."""

    env: str
    steps: int
    preset: str
    overrides: Mapping[str, Any]  # config fields of every run, under a variant's own
    progress: bool
    train_fn: Callable[..., Any] | None
    log: Callable[[str], None]

    def spec(
        self,
        algo: str,
        seeds: int,
        overrides: Mapping[str, Any] | None = None,
        source: Mapping[str, Any] | None = None,
        seed: int = 0,
    ) -> RunSpec:
        from relayjax import train

        over = {**self.overrides, **dict(overrides or {})}
        return train.make_spec(
            self.env, algo, seeds, self.steps, self.preset, over, source, seed=seed
        )

    def train(self, run_dir: Path, spec: RunSpec) -> Path:
        rt = dict(progress=self.progress, tensorboard=False)
        from relayjax import train

        return train.train_once(run_dir, spec, self.train_fn, **rt)


def _train_strangers(
    runs: _Runs, name: str, out: Path, algos: Sequence[str], seeds: int
) -> list[Path]:
    dirs = []
    for k, algo in enumerate(algos):
        d = out / "strangers" / algo
        runs.log(f"[{name}] stranger {algo}: {d}")
        # stranger seeds far from the test agents' so that no test agent is a stranger's twin
        dirs.append(runs.train(d, runs.spec(algo, seeds, seed=1000 + 100 * k)))
    return dirs


def _pretrained_states(
    runs: _Runs, name: str, out: Path, n_a: int, protocol: Protocol
) -> list[Path]:
    """The state files of `n_a` pretrained SAC agents (the naive method's), trained here."""
    from relayjax import checkpoint, relay

    d = out / "pretrained"
    runs.log(f"[{name}] {n_a} pretrained SAC agents for the naive method: {d}")
    runs.train(d, runs.spec("sac", n_a, seed=2000))
    state_files = []
    for f in sorted((d / "policies").glob("*.policy"))[:n_a]:
        target = out / "pretrained_states" / f"{f.stem}.{protocol.states_digest(runs.env)}.npz"
        if not target.is_file():
            pol = checkpoint.load_policy(f)
            prov = [{"policy_file": str(f), "policy_sha256": relay.file_sha256(f)}]
            st = relay.controllable_states([pol], protocol, provenance=prov)[0]
            relay.save_states(target, st)
        state_files.append(target)
    return state_files


def _variant_source(
    v: Variant, sta_extra: Mapping[str, Any], state_files: Sequence[Path], num_pretrained: int
) -> dict[str, Any]:
    """The reset-source settings of variant `v`: its own over `sta_extra` for an STA column,
    the first N_a pretrained agents' `state_files` for a naive one."""
    src = dict(v.source_args)
    if src.get("sta"):
        src = {**dict(sta_extra), **src}
    if v.needs_pretrained:
        k = v.num_pretrained if v.num_pretrained > 0 else num_pretrained
        src["init_states"] = [str(f) for f in state_files[:k]]
    return src


def run_ablation(
    name: str,
    out: str | os.PathLike,
    *,
    env: str = "hopper",
    values: Sequence[Any] | None = None,
    strangers: Sequence[str | os.PathLike] | None = None,
    stranger_algos: Sequence[str] = ("sac", "td3"),
    seeds: int = 2,
    steps: int | None = None,
    preset: str = "tiny",
    overrides: Mapping[str, Any] | None = None,
    protocol: Protocol | None = None,
    num_pretrained: int = 2,
    sta_args: Mapping[str, Any] | None = None,
    baseline: bool = True,
    progress: bool = False,
    max_batch: int = 8192,
    agents_per_call: int | None = None,
    train_fn: Callable[..., Any] | None = None,
    log: Callable[[str], None] | None = None,
) -> AblationResult:
    """Train the variants of ablation `name`, relay-evaluate them and write its table.

    strangers: run directories / policy files of the strangers; default: `stranger_algos`
      trained here (`seeds` each). seeds: test agents per column. steps: env steps per agent
      (default: the preset's). overrides: config fields for every run (e.g. smaller networks).
    num_pretrained: the naive method's N_a for ablations that do not vary it (l_r).
    sta_args: STA flags (dest names) for every STA column, under the variant's own; default
      `SMALL_STA_ARGS` for the tiny / cpu presets, none otherwise.
    train_fn: `relayjax.train.train_spec` (default) or a stand-in with its signature (tests).
    """
    from relayjax import relay_matrix

    log = log or (lambda msg: print(msg, file=sys.stderr))
    protocol = protocol or TINY_PROTOCOL
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if seeds < 1:
        raise ValueError(f"seeds = {seeds}; allowed: >= 1")
    spec_steps = int(steps) if steps is not None else None
    if spec_steps is None:
        from relayjax.agents import get_agent

        spec_steps = int(get_agent("sac").default_config(env, preset).total_steps)
    variants = variants_of(name, values, spec_steps)
    runs = _Runs(env, spec_steps, preset, dict(overrides or {}), progress, train_fn, log)
    small = preset in ("tiny", "cpu")
    sta_extra = dict(sta_args) if sta_args is not None else (SMALL_STA_ARGS if small else {})

    if strangers:
        stranger_dirs = [Path(s) for s in strangers]
    else:
        stranger_dirs = _train_strangers(runs, name, out, stranger_algos, seeds)
    need = [v for v in variants if v.needs_pretrained]
    state_files: list[Path] = []
    if need:
        n_a = max(v.num_pretrained if v.num_pretrained > 0 else num_pretrained for v in need)
        state_files = _pretrained_states(runs, name, out, n_a, protocol)

    sources = [_variant_source(v, sta_extra, state_files, num_pretrained) for v in variants]
    cols = _train_columns(runs, name, out, variants, sources, seeds, baseline)

    # relay evaluation: the strangers' states, every column's agents as test-only agents
    mdir = out / "matrix"
    result = relay_matrix.relay_matrix(
        [str(p) for p in stranger_dirs],
        mdir,
        protocol,
        test_only=[str(p) for _, p in cols],
        progress=progress,
        max_batch=max_batch,
        agents_per_call=agents_per_call,
        log=log,
    )
    table = _column_table(name, env, protocol, result, cols)
    paths = table.write(out)
    return AblationResult(table, mdir, dict(cols), stranger_dirs, paths)


def _train_columns(
    runs: _Runs,
    name: str,
    out: Path,
    variants: Sequence[Variant],
    sources: Sequence[Mapping[str, Any]],
    seeds: int,
    baseline: bool,
) -> list[tuple[str, Path]]:
    """(label, run directory) of each column, trained where not done yet: SAC first (with
    `baseline`), then each variant with its reset source."""
    cols: list[tuple[str, Path]] = []
    if baseline:
        d = out / "variants" / "SAC"
        runs.log(f"[{name}] baseline SAC: {d}")
        cols.append(("SAC", runs.train(d, runs.spec("sac", seeds))))
    for v, src in zip(variants, sources, strict=True):
        d = out / "variants" / v.slug
        runs.log(f"[{name}] {v.label}: {d}")
        cols.append((v.label, runs.train(d, runs.spec(v.algo, seeds, dict(v.overrides), src))))
    return cols


def _column_table(
    name: str, env: str, protocol: Protocol, result: Any, cols: list[tuple[str, Path]]
) -> AblationTable:
    """The table of a relay_matrix `result`: a pair belongs to the column whose run directory
    holds its test agent."""

    def under(run: Path) -> Callable[[Mapping[str, Any]], bool]:
        root = run.resolve()
        return lambda p: root in Path(p["test_file"]).resolve().parents

    columns = [(label, under(run), "failure_rate") for label, run in cols]
    return table_from_pairs(
        name,
        f"{env}: relay failure rate (%) of {ABLATIONS[name].title} (L = {protocol.length})",
        result.pairs,
        columns,
        row_order=[r for r in result.failure.rows],
    )


# --------------------------------------------------------------------------------------------
# CLI


def _value(text: str) -> Any:
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def _cli_protocol(args: argparse.Namespace) -> Protocol:
    # shorter L' at 1/4 and 1/2 of L, return thresholds at 1/2, 1 and 3/2 of L (rewards ~1/step)
    ell = int(args.length)
    lengths = tuple(sorted({max(1, ell // 4), max(1, ell // 2), ell}))
    return Protocol(
        episodes=args.episodes,
        horizon=args.horizon,
        eta=TINY_PROTOCOL.eta,
        states_per_episode=args.states_per_episode,
        length=ell,
        lengths=lengths,
        thresholds=(0.5 * ell, 1.0 * ell, 1.5 * ell),
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m relayjax.analysis.ablations",
        description="Ablation tables of the paper: train variants, relay-evaluate, tabulate. "
        f"Training ablations: {', '.join(ABLATIONS)}; 'failure' writes the L and threshold "
        "tables from an existing relay_matrix run.",
    )
    p.add_argument("ablation", choices=(*ABLATIONS, "failure"))
    p.add_argument("--out", default=None, help="output directory (training ablations)")
    p.add_argument("--env", default="hopper")
    p.add_argument("--values", nargs="+", type=_value, default=None, help="the ablated values")
    p.add_argument("--strangers", nargs="+", default=None, help="stranger runs / policy files")
    p.add_argument("--stranger-algos", nargs="+", default=["sac", "td3"])
    p.add_argument("--seeds", type=int, default=2, help="agents per column (and per stranger algo)")
    p.add_argument("--steps", type=float, default=None, help="env steps per agent")
    p.add_argument("--preset", default="tiny", help="training preset (tiny, cpu, default, paper)")
    p.add_argument("--num-pretrained", type=int, default=2, help="N_a for the l_r ablation")
    g = p.add_argument_group("relay protocol (default: a tiny one; --paper-protocol: the paper's)")
    g.add_argument("--paper-protocol", action="store_true", help="M=200, T=1000, K=5, L=500")
    g.add_argument("--episodes", type=int, default=TINY_PROTOCOL.episodes, help="M")
    g.add_argument("--horizon", type=int, default=TINY_PROTOCOL.horizon, help="T")
    g.add_argument("--length", type=int, default=TINY_PROTOCOL.length, help="L")
    g.add_argument(
        "--states-per-episode", type=int, default=TINY_PROTOCOL.states_per_episode, help="K"
    )
    p.add_argument("--no-baseline", action="store_true", help="no plain SAC column")
    p.add_argument("--matrix", default=None, help="'failure': the relay_matrix output directory")
    p.add_argument("--test-groups", nargs="+", default=["sac"], help="'failure': test groups")
    compile_cache.add_argument(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    compile_cache.enable(args.compile_cache)
    try:
        if args.ablation == "failure":
            if not args.matrix:
                raise ValueError("the 'failure' tables need --matrix DIR (a relay_matrix run)")
            tables = failure_definition_tables(args.matrix, args.test_groups, args.out)
            for t in tables.values():
                print(t.markdown())
            return 0
        if not args.out:
            raise ValueError("--out DIR is required for training ablations")
        res = run_ablation(
            args.ablation,
            args.out,
            env=args.env,
            values=args.values,
            strangers=args.strangers,
            stranger_algos=args.stranger_algos,
            seeds=args.seeds,
            steps=None if args.steps is None else int(args.steps),
            preset=args.preset,
            protocol=Protocol() if args.paper_protocol else _cli_protocol(args),
            num_pretrained=args.num_pretrained,
            baseline=not args.no_baseline,
            progress=True,
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    print(res.table.markdown())
    print("wrote " + ", ".join(str(p) for p in res.paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
