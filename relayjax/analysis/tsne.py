"""t-SNE of the states of several agents (paper Figure 1 and the appendix's STA-pool figure).

- Figure 1a: states of several agents embedded together, coloured by agent: even agents of one
  algorithm visit nearly disjoint regions (`plot_by_agent`).
- Figures 1b / 1c: the same map, each state coloured by whether one test agent, taking over
  there, passed or failed its L steps (`relay_outcome`, `plot_outcome`).
- Appendix: an STA agent's pool S_STA (restored from its training checkpoint, `load_sta_pool`)
  embedded with the agents' states (`plot_by_agent` of a map with the pool as an extra group).

The states are relay state sets (`relayjax.relay.StateSet`: the states relay evaluation starts
from, so that a test agent's pass / fail on them is a relay result): read from state files (e.g.
a relay_matrix run's `states/*.npz`) or generated from policies. The features are the
observations the agents see (or qpos ++ qvel), standardised per dimension, reduced by PCA to
`pca_dim` dimensions, then embedded by t-SNE: openTSNE when installed (FFT-accelerated, scales to
the paper's 6 x 5000 states), else scikit-learn's TSNE. Every random choice takes a seed.

    python -m relayjax.analysis.tsne --states results/hopper/states/*.npz \
        --test runs/hopper/sac/policies/sac_s0.policy runs/hopper/sta/policies/sac_s0.policy \
        --sta-run runs/hopper/sta --out results/hopper/tsne
    python -m relayjax.analysis.tsne --policies runs/hopper/*/policies/*.policy --out DIR

Output: tsne_agents.png, tsne_relay_<test>.png for each --test, tsne_sta_pool.png with --sta-run,
tsne_points.csv (coordinates, agent, row, and each test agent's outcome).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from relayjax import checkpoint, compile_cache, relay, zoo
from relayjax.checkpoint import Policy
from relayjax.envs import Env, make_env
from relayjax.relay import Protocol, StateSet

FEATURES = ("obs", "qpos_qvel")
BACKENDS = ("auto", "opentsne", "sklearn")


def features(snaps: Any, kind: str = "obs") -> np.ndarray:
    """[N, D] float32 features of a batched Snapshot (or a dict of its arrays, e.g. an STA pool's
    contents): 'obs' = the recorded observation, 'qpos_qvel' = qpos ++ qvel."""
    get = (lambda k: snaps[k]) if isinstance(snaps, Mapping) else (lambda k: getattr(snaps, k))
    if kind == "obs":
        return np.asarray(get("obs"), np.float32)
    if kind == "qpos_qvel":
        return np.concatenate([np.asarray(get("qpos")), np.asarray(get("qvel"))], -1).astype(
            np.float32
        )
    raise ValueError(f"unknown feature kind {kind!r}; choose one of {', '.join(FEATURES)}")


def have_opentsne() -> bool:
    try:
        import openTSNE  # noqa: F401
    except ImportError:
        return False
    return True


def embed(
    x: np.ndarray,
    *,
    seed: int = 0,
    pca_dim: int = 50,
    perplexity: float = 30.0,
    backend: str = "auto",
    n_jobs: int = 1,
    iterations: int | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """x [N, D] -> (2-D embedding [N, 2] float32, info). Standardise each feature (constant ones
    stay 0), PCA to min(pca_dim, D, N) dimensions, then t-SNE with PCA initialisation.

    perplexity is lowered to (N - 1) / 3 for small N (t-SNE needs 3 * perplexity < N). n_jobs = 1
    by default because openTSNE's multithreaded gradients are not bit-reproducible. iterations:
    optimisation steps after early exaggeration (default: the backend's, 500 / 750).
    """
    from sklearn.decomposition import PCA
    from sklearn.preprocessing import StandardScaler

    if backend not in BACKENDS:
        raise ValueError(f"unknown t-SNE backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[0] < 4:
        raise ValueError(f"t-SNE needs x of shape [N >= 4, D]; got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"x has {int(np.sum(~np.isfinite(x)))} non-finite entries")
    n, d = x.shape
    z = StandardScaler().fit_transform(x)
    k = min(pca_dim, d, n)
    if k < d:
        z = PCA(n_components=k, svd_solver="full", random_state=seed).fit_transform(z)
    perp = float(min(perplexity, max(1.0, (n - 1) / 3.0)))
    use = backend
    if backend == "auto":
        use = "opentsne" if have_opentsne() else "sklearn"
    if use == "opentsne":
        if not have_opentsne():
            raise ValueError("backend 'opentsne' asked for but openTSNE is not installed")
        import openTSNE

        extra = {} if iterations is None else {"n_iter": int(iterations)}
        emb = openTSNE.TSNE(
            perplexity=perp,
            initialization="pca",
            random_state=seed,
            n_jobs=n_jobs,
            verbose=False,
            **extra,
        ).fit(z)
        xy = np.asarray(emb)
    else:
        from sklearn.manifold import TSNE

        # sklearn counts the 250 early-exaggeration steps in max_iter (and needs >= 250)
        extra = {} if iterations is None else {"max_iter": max(250, 250 + int(iterations))}
        from threadpoolctl import threadpool_limits

        # sklearn's Barnes-Hut gradient runs OpenMP threads besides n_jobs; on a busy machine they
        # spin-wait on each other (10 s instead of 0.3 s for 120 points), so cap them as well
        with threadpool_limits(limits=n_jobs):
            xy = TSNE(
                n_components=2,
                perplexity=perp,
                init="pca",
                random_state=seed,
                n_jobs=n_jobs,
                **extra,
            ).fit_transform(z)
    info = {"backend": use, "perplexity": perp, "pca_dim": int(min(k, d)), "n": n, "seed": seed}
    return xy.astype(np.float32), info


@dataclasses.dataclass
class StateMap:
    """States of several groups (agents, an STA pool) embedded together.

    xy [N, 2]; group [N] int, an index into names; row [N] int, the point's row in its group's
    source (state set or pool); sources[g] is the StateSet of group g, or None for an extra
    group (a pool), whose states no relay run can start from here.
    """

    xy: np.ndarray
    group: np.ndarray
    row: np.ndarray
    names: list[str]
    sources: list[StateSet | None]
    info: dict[str, Any]

    def agent_mask(self) -> np.ndarray:
        """[N] bool: points that come from state sets (not from extra groups)."""
        return np.asarray([self.sources[g] is not None for g in self.group])


def state_map(
    state_sets: Sequence[StateSet],
    names: Sequence[str] | None = None,
    *,
    extra: Mapping[str, Any] | None = None,
    max_per_group: int = 5000,
    feature: str = "obs",
    seed: int = 0,
    pca_dim: int = 50,
    perplexity: float = 30.0,
    backend: str = "auto",
) -> StateMap:
    """Embed at most `max_per_group` states of each state set (a seeded uniform subsample), plus
    the `extra` groups ({name: Snapshot or dict of snapshot arrays}, e.g. an STA pool).
    Names default to the state sets' meta 'agent'."""
    if not state_sets:
        raise ValueError("no state sets to embed")
    names = list(names) if names is not None else [str(s.meta.get("agent")) for s in state_sets]
    if len(names) != len(state_sets):
        raise ValueError(f"{len(names)} names for {len(state_sets)} state sets")
    rng = np.random.default_rng(seed)
    xs, groups, rows = [], [], []
    sources: list[StateSet | None] = list(state_sets)
    all_names = list(names)
    srcs: list[Any] = [s.snapshots for s in state_sets]
    for name, snaps in (extra or {}).items():
        all_names.append(str(name))
        sources.append(None)
        srcs.append(snaps)
    for g, snaps in enumerate(srcs):
        f = features(snaps, feature)
        idx = np.arange(f.shape[0])
        if len(idx) > max_per_group:
            idx = np.sort(rng.choice(len(idx), max_per_group, replace=False))
        xs.append(f[idx])
        groups.append(np.full(len(idx), g))
        rows.append(idx)
    x = np.concatenate(xs)
    xy, info = embed(x, seed=seed, pca_dim=pca_dim, perplexity=perplexity, backend=backend)
    info["feature"] = feature
    return StateMap(xy, np.concatenate(groups), np.concatenate(rows), all_names, sources, info)


def relay_outcome(
    smap: StateMap,
    tests: Policy | Sequence[Policy],
    length: int = 500,
    *,
    env: Env | None = None,
    checkpoints: Sequence[int] = (),
    max_batch: int = 8192,
    chunk: int | None = None,
) -> np.ndarray:
    """Relay outcome of test agent(s) at every point: [P, N] float (or [N] for one policy), 1.0
    where the agent, taking over at that point's state, terminated within `length` steps, 0.0
    where it passed, NaN for points of extra groups (no state to start from). All test agents run
    in one vmapped relay evaluation. `checkpoints` (steps at which returns are recorded; only the
    outcome is used here) and `chunk` matter for reusing a compiled relay program: pass the
    protocol's to share the one relay_matrix compiled."""
    single = isinstance(tests, Policy)
    tests = [tests] if single else list(tests)
    if not tests:
        raise ValueError("no test agents given")
    env = env or make_env(tests[0].meta["env"])
    out = np.full((len(tests), smap.xy.shape[0]), np.nan)
    sel = [np.flatnonzero(smap.group == g) for g, s in enumerate(smap.sources) if s is not None]
    sel = [i for i in sel if len(i)]
    if sel:
        snaps = jax.tree.map(
            lambda *xs: np.concatenate(xs),
            *[smap.sources[smap.group[i[0]]].snapshots.take(smap.row[i]) for i in sel],
        )
        cps = tuple(sorted({int(c) for c in checkpoints if c <= length} | {int(length)}))
        res = relay.relay_evaluate(
            tests, snaps, length, env=env, checkpoints=cps, max_batch=max_batch, chunk=chunk
        )
        out[:, np.concatenate(sel)] = res.failed().astype(float)
    return out[0] if single else out


# --------------------------------------------------------------------------------------------
# Figures


def plot_by_agent(smap: StateMap, path: str | os.PathLike, title: str | None = None) -> Path:
    """Fig. 1a: points coloured by agent; extra groups (an STA pool) in black, drawn first so that
    the agents' states stay visible over it."""
    from relayjax.analysis import plots

    extra = [g for g, s in enumerate(smap.sources) if s is None]
    agents = [g for g, s in enumerate(smap.sources) if s is not None]
    colors = []
    k = 0
    for g in range(len(smap.names)):
        if g in extra:
            colors.append(plots.POOL_COLOR)
        else:
            colors.append(plots.color(k))
            k += 1
    sizes = [0.5 if g in extra else 1.0 for g in range(len(smap.names))]
    title = (
        title
        or f"t-SNE of states ({smap.info['backend']}, perplexity {smap.info['perplexity']:.0f})"
    )
    return plots.scatter_groups(
        smap.xy,
        smap.group,
        smap.names,
        path,
        title=title,
        colors=colors,
        sizes=sizes,
        order=extra + agents,
        legend_title="states of",
    )


def plot_outcome(
    smap: StateMap, failed: np.ndarray, path: str | os.PathLike, test_name: str, length: int
) -> Path:
    """Fig. 1b / 1c: the map coloured by one test agent's relay outcome (green: passed, red:
    failed); points without an outcome (extra groups) are left out. The title gives the test
    agent's failure rate on each group's states."""
    from relayjax.analysis import plots

    failed = np.asarray(failed, float)
    ok = np.isfinite(failed)
    outcome = np.where(failed[ok] > 0.5, 1, 0)
    rates = []
    for g, name in enumerate(smap.names):
        m = ok & (smap.group == g)
        if m.any():
            rates.append(f"{name} {100 * np.mean(failed[m]):.0f}%")
    title = f"relay of {test_name} (L = {length}); failure on " + ", ".join(rates)
    if len(title) > 90:  # keep long agent lists readable
        title = title[:90].rsplit(",", 1)[0] + ", ..."
    return plots.scatter_groups(
        smap.xy[ok],
        outcome,
        ["passed", "failed"],
        path,
        title=title,
        colors=[plots.PASS_COLOR, plots.FAIL_COLOR],
        legend_title=test_name,
    )


# --------------------------------------------------------------------------------------------
# STA pool from a training checkpoint


def load_sta_pool(run_dir: str | os.PathLike, seed_index: int = 0) -> dict[str, np.ndarray]:
    """The STA pool S_STA of seed `seed_index` of an STA training run, from its latest orbax
    checkpoint: {snapshot field: [n, ...], 'score', 'epoch', 'step'} (numpy, rows in use only).

    Rebuilds the run's population (relayjax.train) to get the state's structure, so it traces
    the run's init once (seconds on a CPU)."""
    from relayjax import train
    from relayjax.sta import STAState

    run_dir = Path(run_dir)
    spec = train.load_spec(run_dir)
    if not spec.source.sta:
        raise ValueError(f"{run_dir} was not trained with --sta: it has no STA pool")
    if not 0 <= seed_index < spec.seeds:
        raise ValueError(f"seed_index = {seed_index}; the run has seeds 0 .. {spec.seeds - 1}")
    ckpt = checkpoint.TrainCheckpointer(run_dir / "checkpoints")
    try:
        if ckpt.latest_step() is None:
            raise FileNotFoundError(f"{run_dir}: no checkpoint to read the STA pool from")
        pop = train.build_population(spec)
        abstract = jax.eval_shape(pop.init, pop.keys)
        rb = train.replay_bytes(abstract)
        with_replay = spec.checkpoint_replay == "always" or (
            spec.checkpoint_replay == "auto" and rb <= train.REPLAY_AUTO_LIMIT
        )
        if not with_replay:
            raise ValueError(
                f"{run_dir}: its checkpoints leave out the STA pool (--checkpoint-replay "
                f"{spec.checkpoint_replay}, buffers of {rb / 2**30:.1f} GiB); train with "
                "--checkpoint-replay always to read it"
            )
        dev = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        template = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=dev),
            train.payload_template(abstract, with_replay, ckpt.read_info(ckpt.latest_step())),
        )
        restored, _ = ckpt.restore(template)
    finally:
        ckpt.close()
    state = train.from_payload(abstract, restored, None)
    one = train.unstack(state, seed_index)
    found = [
        x
        for x in jax.tree.leaves(one, is_leaf=lambda x: isinstance(x, STAState))
        if isinstance(x, STAState)
    ]
    if not found:
        raise ValueError(f"{run_dir}: no STA state found in the checkpointed training state")
    return pop.source.pool_contents(found[0])


# --------------------------------------------------------------------------------------------
# Everything at once


def tsne_figures(
    state_sets: Sequence[StateSet],
    out: str | os.PathLike,
    *,
    tests: Sequence[Policy] = (),
    test_names: Sequence[str] | None = None,
    sta_pool: Mapping[str, np.ndarray] | None = None,
    sta_name: str = "STA pool",
    length: int | None = None,
    max_per_group: int = 5000,
    feature: str = "obs",
    seed: int = 0,
    pca_dim: int = 50,
    perplexity: float = 30.0,
    backend: str = "auto",
    max_batch: int = 8192,
    chunk: int | None = None,
) -> dict[str, Path]:
    """Write the figures of the module docstring into `out`; returns their paths by name.

    length: L of the relay runs (default: the state sets' protocol length).
    """
    from relayjax.tables import write_csv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    kw = dict(
        max_per_group=max_per_group,
        feature=feature,
        seed=seed,
        pca_dim=pca_dim,
        perplexity=perplexity,
        backend=backend,
    )
    smap = state_map(state_sets, **kw)
    paths = {"agents": plot_by_agent(smap, out / "tsne_agents.png")}
    proto = state_sets[0].meta.get("protocol", {})
    length = int(length or proto.get("length", 500))
    cps = tuple(int(c) for c in proto.get("lengths", ()) if int(c) <= length)
    names = list(test_names) if test_names is not None else [t.name for t in tests]
    rows = [
        {"x": float(p[0]), "y": float(p[1]), "group": smap.names[g], "row": int(r)}
        for p, g, r in zip(smap.xy, smap.group, smap.row, strict=True)
    ]
    if tests:
        env = make_env(tests[0].meta["env"])
        outcomes = relay_outcome(
            smap, tests, length, env=env, checkpoints=cps, max_batch=max_batch, chunk=chunk
        )
        for name, failed in zip(names, outcomes, strict=True):
            safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
            paths[f"relay_{name}"] = plot_outcome(
                smap, failed, out / f"tsne_relay_{safe}.png", name, length
            )
            for r, f in zip(rows, failed, strict=True):
                r[f"failed_{name}"] = "" if not np.isfinite(f) else int(f)
    if sta_pool is not None:
        pmap = state_map(state_sets, extra={sta_name: sta_pool}, **kw)
        paths["sta_pool"] = plot_by_agent(
            pmap, out / "tsne_sta_pool.png", title=f"{sta_name} over the agents' states (t-SNE)"
        )
    paths["points"] = write_csv(out / "tsne_points.csv", rows)
    return paths


# --------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m relayjax.analysis.tsne",
        description="t-SNE of several agents' states (paper Fig. 1), coloured by agent and by a "
        "test agent's relay outcome; optionally an STA pool over the map.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--states",
        nargs="+",
        metavar="NPZ",
        help="relay state files (.npz), or zoo:ENV[/METHOD] (the zoo's shipped ones)",
    )
    src.add_argument(
        "--policies",
        nargs="+",
        metavar="PATH",
        help="policies (files or directories): their states are generated (see protocol flags)",
    )
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument(
        "--test", nargs="+", default=[], metavar="POLICY", help="test agents for Fig. 1b/1c"
    )
    p.add_argument("--sta-run", default=None, metavar="RUN_DIR", help="STA training run (pool)")
    p.add_argument("--sta-seed", type=int, default=0, help="which seed of --sta-run (index)")
    p.add_argument("--max-per-agent", type=int, default=5000, help="states per agent (subsample)")
    p.add_argument("--feature", choices=FEATURES, default="obs")
    p.add_argument("--perplexity", type=float, default=30.0)
    p.add_argument("--pca-dim", type=int, default=50)
    p.add_argument("--backend", choices=BACKENDS, default="auto")
    p.add_argument("--seed", type=int, default=0, help="subsampling, PCA and t-SNE seed")
    g = p.add_argument_group("state generation with --policies (paper: 200 episodes, 5000 states)")
    g.add_argument("--episodes", type=int, default=200)
    g.add_argument("--horizon", type=int, default=1000)
    g.add_argument("--length", type=int, default=500, help="L (also of the relay runs)")
    g.add_argument("--states-per-episode", type=int, default=25)
    compile_cache.add_argument(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    compile_cache.enable(args.compile_cache)
    try:
        if args.states:
            sets = [relay.load_states(f) for f in zoo.expand_state_files(args.states)]
            length = int(sets[0].meta.get("protocol", {}).get("length", args.length))
        else:
            files = checkpoint.find_policies(args.policies)
            pols = [checkpoint.load_policy(f) for f in files]
            proto = Protocol(
                episodes=args.episodes,
                horizon=args.horizon,
                eta=1.0,  # every episode, as the paper's figure: states of ordinary evaluation
                states_per_episode=args.states_per_episode,
                length=args.length,
                lengths=(args.length,),
            )
            prov = [{"policy_file": str(f), "policy_sha256": relay.file_sha256(f)} for f in files]
            sets = relay.controllable_states(pols, proto, provenance=prov)
            length = args.length
        tests = [checkpoint.load_policy(f) for f in checkpoint.find_policies(args.test)]
        pool = load_sta_pool(args.sta_run, args.sta_seed) if args.sta_run else None
        paths = tsne_figures(
            sets,
            args.out,
            tests=tests,
            sta_pool=pool,
            length=length,
            max_per_group=args.max_per_agent,
            feature=args.feature,
            seed=args.seed,
            pca_dim=args.pca_dim,
            perplexity=args.perplexity,
            backend=args.backend,
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
