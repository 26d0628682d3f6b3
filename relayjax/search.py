"""Search for controllable states where a test agent fails (beyond the paper).

The paper samples a stranger's states at random. Here we look for them: states near a set of
seed states (a stranger's controllable states) from which a *reference* agent (the stranger,
or any agent) survives L steps but a given *test* agent falls. A suite of such states is a far
sharper measurement of one agent than thousands of random ones, and a reset source built from
it (`train --init-states FILE`, the naive method's pool) trains on exactly those states.

How states are moved
--------------------
A candidate is not a seed with qpos / qvel edited by hand (that needs a forward pass to make
the link transforms, contacts and observation agree with the edit, and can leave quaternions
unnormalised or bodies inside each other). It is the state the simulator reaches when the
reference agent plays `perturb_steps` = k steps from a seed with a bounded perturbation added to
its actions: a_t = clip(pi_ref(s_t) + delta_t, -1, 1), |delta_t| <= epsilon. So every candidate
is a true simulator state (its snapshot exact, quaternions normalised, contacts resolved by the
physics) within k steps of its seed, and its distance from the seed is bounded by what k
bounded steps can do. A candidate whose perturbation steps terminated is dropped.

The search: cross-entropy method (CEM) over delta [k, A], per seed, all seeds and candidates
at once. Each iteration draws `candidates` deltas per seed from N(mu, sigma) clipped to
[-epsilon, epsilon], makes their states, plays the test agent and the reference L steps from
each (`relay.relay_evaluate`, the relay kernels), and scores a candidate the reference survived
by the test agent's failure (earlier failure scores higher), else by its low L-step return;
mu, sigma move to the top `elite_frac` of the feasible candidates. A seed's best feasible state
on which the test agent fails is kept (the first found, replaced by one where it fails earlier).
The constraint is checked again on every returned state by a separate reference replay, whose
result the state file records (`passed`), as relay_matrix's reference replay does.

Not built yet: gradients through `mjx.step` with a smooth surrogate of the termination.

    python -m relayjax.search --test zoo:hopper/sta_s0 --reference zoo:hopper/sac_s1 \\
        --seeds zoo:hopper/sac_s1 --length 500 --out searched/sta_s0.npz
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from relayjax import checkpoint, compile_cache, outputs, relay
from relayjax.checkpoint import Policy
from relayjax.envs import Env, Snapshot, make_env, snapshot
from relayjax.zoo import specs as zoo_specs


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    length: int = 500  # L: steps the reference must survive and the test agent should not
    perturb_steps: int = 10  # k: perturbed reference steps from a seed to a candidate
    epsilon: float = 0.3  # bound on each action perturbation (actions lie in [-1, 1])
    candidates: int = 32  # per seed and iteration
    iterations: int = 4
    elite_frac: float = 0.125
    init_sigma: float = 0.5  # of the perturbation's first distribution, times epsilon
    seed: int = 0

    def __post_init__(self) -> None:
        checks = {
            "length": self.length >= 1,
            "perturb_steps": self.perturb_steps >= 1,
            "epsilon": 0.0 < self.epsilon <= 2.0,
            "candidates": self.candidates >= 2,
            "iterations": self.iterations >= 1,
            "elite_frac": 0.0 < self.elite_frac <= 1.0,
            "init_sigma": self.init_sigma > 0.0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            k = bad[0]
            raise ValueError(f"search {k} = {getattr(self, k)!r} is out of range")

    @property
    def elites(self) -> int:
        return max(1, int(round(self.elite_frac * self.candidates)))


@dataclasses.dataclass
class SearchResult:
    """What a search found: `states` (one per seed where the test agent fails and the
    reference survives, [n]) with the seed each came from, and the numbers to judge it by."""

    states: Snapshot  # numpy leaves, [n]
    seed_index: np.ndarray  # [n] int: row of the seed the state was found from
    test_failure_step: np.ndarray  # [n] int: the test agent's step of failure from it
    seeds_test_failure_rate: float  # the test agent's failure rate from the seeds themselves
    seeds_reference_failure_rate: float
    evaluated: int  # candidate states played
    env_steps: int  # all physics steps of the search
    seconds: float

    @property
    def found(self) -> int:
        return int(self.seed_index.shape[0])


def _perturbed_program(env: Env, ref: Policy, k: int):
    """jit: (params, normalizer, seeds [N], deltas [N, C, k, A]) -> (snapshots [N * C],
    ok [N * C]): the reference plays k perturbed steps from each seed, C times."""
    act = checkpoint.act_fn(ref.meta)

    def run(params: Any, norm: Any, seeds: Snapshot, deltas: jax.Array):
        n, c = deltas.shape[:2]
        snaps = jax.tree.map(lambda x: jnp.repeat(x, c, axis=0), seeds)
        core = jax.vmap(env.restore)(snaps)
        flat = deltas.reshape((n * c,) + deltas.shape[2:])  # [N * C, k, A]

        def body(carry, d):
            core, alive = carry
            a = jnp.clip(act(params, norm, core.obs) + d, -1.0, 1.0)
            nxt, term = jax.vmap(env.step)(core, a)
            return (nxt, alive & ~term), None

        ok0 = jnp.ones((n * c,), bool)
        (core, ok), _ = jax.lax.scan(body, (core, ok0), jnp.swapaxes(flat, 0, 1))
        return jax.vmap(snapshot)(core, snaps.t + k), ok

    return jax.jit(run)


def _score(test: relay.RelayResult, ref: relay.RelayResult, ok: np.ndarray, L: int) -> np.ndarray:
    """[M]: higher is better for the search; -inf where the reference fell (infeasible)."""
    fail = test.terminated
    s = np.where(fail, 1e6 + (L - test.length), -test.ret.astype(np.float64))
    return np.where(ok & ~ref.terminated, s, -np.inf)


def search(
    env: Env,
    test: Policy,
    reference: Policy,
    seeds: Snapshot,
    config: SearchConfig = SearchConfig(),
    *,
    max_batch: int = 8192,
    log: Any = None,
) -> SearchResult:
    """Search near `seeds` [N] (numpy or jax Snapshot) for states where `test` fails within L
    steps and `reference` survives them (see the module docstring)."""
    t0 = time.perf_counter()
    cfg, L = config, config.length
    n, a_size = len(seeds), env.action_size
    rng = np.random.default_rng(cfg.seed)
    program = _perturbed_program(env, reference, cfg.perturb_steps)
    play = lambda snaps: relay.relay_evaluate(  # noqa: E731
        [test, reference], snaps, L, env=env, checkpoints=(L,), max_batch=max_batch
    )
    base = play(seeds)
    env_steps = 2 * n * L
    mu = np.zeros((n, cfg.perturb_steps, a_size), np.float32)
    sigma = np.full_like(mu, cfg.init_sigma * cfg.epsilon)
    best = np.full(n, -np.inf)
    best_snap: list[dict[str, np.ndarray] | None] = [None] * n
    best_step = np.zeros(n, np.int64)
    for it in range(cfg.iterations):
        noise = rng.standard_normal((n, cfg.candidates) + mu.shape[1:]).astype(np.float32)
        deltas = np.clip(mu[:, None] + sigma[:, None] * noise, -cfg.epsilon, cfg.epsilon)
        snaps, ok = program(reference.params, reference.normalizer, seeds, jnp.asarray(deltas))
        snaps = jax.tree.map(np.asarray, snaps)
        res = play(snaps)
        env_steps += n * cfg.candidates * (cfg.perturb_steps + 2 * L)
        score = _score(res[0], res[1], np.asarray(ok), L).reshape(n, cfg.candidates)
        fails = (res[0].terminated.reshape(n, -1)) & np.isfinite(score)
        top = np.argsort(-score, axis=1)[:, : cfg.elites]
        for i in range(n):
            elite = [j for j in top[i] if np.isfinite(score[i, j])]
            if elite:
                mu[i] = deltas[i, elite].mean(0)
                sigma[i] = np.maximum(deltas[i, elite].std(0), 0.05 * cfg.epsilon)
            j = int(top[i, 0])
            if fails[i, j] and score[i, j] > best[i]:
                best[i] = score[i, j]
                row = i * cfg.candidates + j
                best_snap[i] = {k: v[row] for k, v in snaps.to_numpy().items()}
                best_step[i] = int(res[0].length[row])
        if log is not None:
            log(
                f"iteration {it + 1}/{cfg.iterations}: feasible "
                f"{np.isfinite(score).mean():.0%}, test fails on {fails.sum() / fails.size:.0%}; "
                f"seeds with a failing state so far: {int(np.isfinite(best).sum())}/{n}"
            )
    found = [i for i in range(n) if best_snap[i] is not None]
    if found:
        stacked = {k: np.stack([best_snap[i][k] for i in found]) for k in best_snap[found[0]]}
    else:
        stacked = {k: v[:0] for k, v in jax.tree.map(np.asarray, seeds).to_numpy().items()}
    return SearchResult(
        states=Snapshot(**stacked),
        seed_index=np.asarray(found, np.int64),
        test_failure_step=best_step[found],
        seeds_test_failure_rate=float(base[0].terminated.mean()),
        seeds_reference_failure_rate=float(base[1].terminated.mean()),
        evaluated=n * cfg.candidates * cfg.iterations,
        env_steps=int(env_steps),
        seconds=time.perf_counter() - t0,
    )


def to_state_set(
    env: Env, result: SearchResult, reference: Policy, test: Policy, config: SearchConfig
) -> relay.StateSet:
    """The found states as a relay state file's contents, with the reference's own replay of
    them (so every tool reads them as it reads a stranger's states) and the search's
    provenance in meta."""
    n = result.found
    if n:
        ref = relay.relay_evaluate([reference], result.states, config.length, env=env)[0]
    else:  # nothing found: an empty replay of the right shapes
        z = np.zeros((0,))
        ref = relay.RelayResult(
            z.astype(bool), z.astype(np.int32), z, z[None], z[None], (config.length,)
        )
    states = relay.StateSet(
        snapshots=result.states,
        # each found state its own "episode" (no stranger episodes were played for them), so
        # that the naive method's top-eta selection reads the file as it reads any
        episode=np.arange(n, dtype=np.int32),
        time=np.asarray(result.states.t, np.int32),
        rewards_after=np.zeros((n, config.length), np.float32),
        episode_returns=np.zeros((n,), np.float32),
        episode_lengths=np.full((n,), config.length, np.int32),
        kept=np.ones((n,), bool),
        meta={
            "agent": reference.name,
            "source": "relayjax.search",
            "search": dataclasses.asdict(config),
            "search_test": test.name,
            "search_test_params_sha256": checkpoint.params_sha256(test),
            "seed_index": [int(x) for x in result.seed_index],
            "test_failure_step": [int(x) for x in result.test_failure_step],
            "seeds_test_failure_rate": result.seeds_test_failure_rate,
            "n_states": n,
            "reference_failure_rate": float(ref.terminated.mean()) if n else float("nan"),
            "flagged": False,
        },
        reference=ref,
    )
    relay.stamp_provenance(
        states,
        env,
        reference.meta,
        policy_sha256=checkpoint.params_sha256(reference),
        params_sha256=checkpoint.params_sha256(reference),
    )
    return states


def _seed_states(specs: Sequence[str], max_seeds: int | None) -> Snapshot:
    """The states of state files or zoo specs, each file's passed ones where its stranger's
    reference replay was played, the first `max_seeds` of them."""
    sets = [relay.load_states(f) for f in zoo_specs.expand_state_files(specs)]
    snaps = [
        st.snapshots if st.reference is None else st.snapshots.take(np.flatnonzero(st.passed))
        for st in sets
    ]
    pooled = jax.tree.map(lambda *xs: np.concatenate(xs), *snaps)
    if max_seeds is not None and len(pooled) > max_seeds:
        pooled = pooled.take(np.arange(max_seeds))
    return pooled


def build_parser() -> argparse.ArgumentParser:
    d = SearchConfig()
    p = argparse.ArgumentParser(
        prog="python -m relayjax.search",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--test", required=True, help="the agent to find failing states for")
    p.add_argument("--reference", required=True, help="the agent that must survive them")
    p.add_argument("--seeds", nargs="+", required=True, help="state files or zoo:ENV[/AGENT]")
    p.add_argument("--out", required=True, help="the state file to write (.npz)")
    p.add_argument("--max-seeds", type=int, default=None, help="use the first N seed states")
    p.add_argument("--length", type=int, default=d.length, help=f"L ({d.length})")
    p.add_argument("--perturb-steps", type=int, default=d.perturb_steps, help="k")
    p.add_argument("--epsilon", type=float, default=d.epsilon, help="action perturbation bound")
    p.add_argument("--candidates", type=int, default=d.candidates, help="per seed, iteration")
    p.add_argument("--iterations", type=int, default=d.iterations)
    p.add_argument("--elite-frac", type=float, default=d.elite_frac)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--max-batch", type=int, default=8192)
    compile_cache.add_argument(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    compile_cache.enable(args.compile_cache)
    try:
        out = Path(args.out)
        outputs.check_writable(out.parent)
        config = SearchConfig(
            length=args.length,
            perturb_steps=args.perturb_steps,
            epsilon=args.epsilon,
            candidates=args.candidates,
            iterations=args.iterations,
            elite_frac=args.elite_frac,
            seed=args.seed,
        )
        test, ref = checkpoint.load_policy(args.test), checkpoint.load_policy(args.reference)
        if test.meta["env"] != ref.meta["env"]:
            raise ValueError(
                f"--test is a {test.meta['env']} agent, --reference a {ref.meta['env']} one"
            )
        env = make_env(str(ref.meta["env"]))
        seeds = _seed_states(args.seeds, args.max_seeds)
        log = lambda m: print(f"[search] {m}", file=sys.stderr)  # noqa: E731
        res = search(env, test, ref, seeds, config, max_batch=args.max_batch, log=log)
        states = to_state_set(env, res, ref, test, config)
        relay.save_states(out, states)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {' '.join(str(e).split())}") from None
    except OSError as e:
        raise SystemExit(f"error: {outputs.os_error_line(e)}") from None
    print(
        f"{res.found} of {len(seeds)} seeds gave a state where {test.name} fails within "
        f"{config.length} steps and {ref.name} survives (the test agent fails from "
        f"{res.seeds_test_failure_rate:.0%} of the seeds themselves); {res.evaluated} candidates, "
        f"{res.env_steps:,} env steps, {res.seconds:.0f} s; wrote {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
