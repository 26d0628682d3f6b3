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

The gradient method (`--method grad`): projected Adam on the same delta [k, A], `candidates`
deltas per seed from the same first draw, descending a smooth surrogate differentiated through
the physics (`jax.grad` through the k perturbed reference steps and then H = `horizon` steps of
each agent's deterministic policy from the candidate state):

    loss = softmin(test margins) + ref_weight * relu(ref_margin - softmin(reference margins))

where a margin is the signed distance of a state to one bound of the env's own termination box
(`relayjax.health`: Hopper's torso height 0.7 and angle 0.2, ...), and the soft minimum (tau =
`temperature`) runs over the bounds and the H steps (for the reference, the k perturbed steps
too). Each candidate's gradient is clipped to `clip_norm`, non-finite ones zeroed, delta
projected onto the box after each step. Two choices make the derivative exist and stay useful:
MJX's constraint solver loops with a `while_loop`, which has no reverse-mode derivative, unless it
runs one iteration, so the differentiated dynamics (`surrogate_env`) run one solver iteration
(Hopper's true physics: 4) and `surrogate_ls_iterations` line-search steps; and H is short
(gradients through long MJX rollouts explode and are slow), so the surrogate sees failures
within H of the candidate while the true objective looks L ahead. Every `grad_steps` steps
(one iteration) all candidates are played by the same relay evaluation as CEM's and the best
feasible failing one per seed is kept, so the surrogate only proposes: what is returned is
judged by the true physics, and checked again by the reference replay. The state file's meta
records the method and its settings (`search_method`, `search`).

Which method finds more failing states per second, measured on the CPU only (a shared, loaded
2-core machine), for a tiny case: Hopper, the zoo's `sac_s1` as reference and its 8 first
shipped states as seeds, test agent `sac_s1` with its action head scaled by 0.4 (it falls from 1
of the 8 seeds), L = 100, k = 10, epsilon = 0.5, 8 candidates, 3 iterations; grad with 3 steps
per iteration, H = 20, the other defaults. CEM found a failing state for 1 seed in 24.7 s (35 s
with its first compile), grad for 2 seeds in 32.6 s with its program compiled (398 s with the
first compile: differentiating MJX compiles slowly), so grad 0.06 states/s, CEM 0.04 once
compiled; with the zoo's `ppo_s200` as test agent both found the same single state. One tiny
run each, so no ranking: to be measured on the GPU, at suite sizes.

    python -m relayjax.search --test zoo:hopper/sta_s0 --reference zoo:hopper/sac_s1 \\
        --seeds zoo:hopper/sac_s1 --length 500 --out searched/sta_s0.npz
    python -m relayjax.search --method grad --horizon 30 --grad-steps 5 ... (the same)
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from relayjax import checkpoint, compile_cache, health, outputs, relay
from relayjax.checkpoint import Policy
from relayjax.envs import Env, Snapshot, make_env, snapshot
from relayjax.zoo import specs as zoo_specs

METHODS = ("cem", "grad")
# the fields each method reads; the others are recorded nowhere (see SearchConfig.settings)
_COMMON = ("method", "length", "perturb_steps", "epsilon", "candidates", "iterations")
_METHOD_FIELDS = {
    "cem": _COMMON + ("elite_frac", "init_sigma", "seed"),
    "grad": _COMMON
    + ("init_sigma", "seed", "grad_steps", "horizon", "learning_rate", "temperature")
    + ("ref_weight", "ref_margin", "clip_norm", "surrogate_ls_iterations"),
}


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    method: str = "cem"  # 'cem' or 'grad' (see the module docstring)
    length: int = 500  # L: steps the reference must survive and the test agent should not
    perturb_steps: int = 10  # k: perturbed reference steps from a seed to a candidate
    epsilon: float = 0.3  # bound on each action perturbation (actions lie in [-1, 1])
    candidates: int = 32  # per seed: CEM's draws per iteration, grad's parallel deltas
    iterations: int = 4  # rounds, each ending in a true evaluation of every candidate
    elite_frac: float = 0.125
    init_sigma: float = 0.5  # of the perturbation's first distribution, times epsilon
    seed: int = 0
    # grad only
    grad_steps: int = 5  # Adam steps per iteration, before its true evaluation
    horizon: int = 30  # H: differentiable steps of each agent after the k perturbed ones
    learning_rate: float = 0.1  # Adam's, in action units
    temperature: float = 0.01  # tau of the soft minimum (margin units: metres, radians)
    ref_weight: float = 4.0  # weight of the reference's penalty
    ref_margin: float = 0.0  # the reference's soft margin is pushed above this
    clip_norm: float = 1.0  # each candidate's gradient is clipped to this L2 norm
    surrogate_ls_iterations: int = 4  # line-search steps of the differentiated solver

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"search method {self.method!r}; choose one of {', '.join(METHODS)}")
        checks = {
            "length": self.length >= 1,
            "perturb_steps": self.perturb_steps >= 1,
            "epsilon": 0.0 < self.epsilon <= 2.0,
            "candidates": self.candidates >= 2,
            "iterations": self.iterations >= 1,
            "elite_frac": 0.0 < self.elite_frac <= 1.0,
            "init_sigma": self.init_sigma > 0.0,
            "grad_steps": self.grad_steps >= 1,
            "horizon": self.horizon >= 1,
            "learning_rate": self.learning_rate > 0.0,
            "temperature": self.temperature > 0.0,
            "ref_weight": self.ref_weight >= 0.0,
            "clip_norm": self.clip_norm > 0.0,
            "surrogate_ls_iterations": self.surrogate_ls_iterations >= 1,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            k = bad[0]
            raise ValueError(f"search {k} = {getattr(self, k)!r} is out of range")

    @property
    def elites(self) -> int:
        return max(1, int(round(self.elite_frac * self.candidates)))

    def settings(self) -> dict[str, Any]:
        """The fields its method reads (what a state file's meta records)."""
        return {k: getattr(self, k) for k in _METHOD_FIELDS[self.method]}


@dataclasses.dataclass
class SearchResult:
    """What a search found: `states` (one per seed where the test agent fails and the
    reference survives, [n]) with the seed each came from, and the numbers to judge it by."""

    states: Snapshot  # numpy leaves, [n]
    seed_index: np.ndarray  # [n] int: row of the seed the state was found from
    test_failure_step: np.ndarray  # [n] int: the test agent's step of failure from it
    seeds_test_failed: np.ndarray  # [N] bool: the test agent fell from the seed itself
    seeds_reference_failure_rate: float
    evaluated: int  # candidate states played
    env_steps: int  # all physics steps of the search
    seconds: float

    @property
    def found(self) -> int:
        return int(self.seed_index.shape[0])

    @property
    def seeds_test_failure_rate(self) -> float:
        """The test agent's failure rate from the seeds themselves."""
        return float(np.mean(self.seeds_test_failed))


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


class _Best:
    """Per seed, the best feasible candidate on which the test agent failed (the first found,
    replaced by one where it fails earlier)."""

    def __init__(self, n: int) -> None:
        self.score = np.full(n, -np.inf)
        self.snap: list[dict[str, np.ndarray] | None] = [None] * n
        self.step = np.zeros(n, np.int64)

    def update(self, score: np.ndarray, fails: np.ndarray, snaps: Snapshot, length: np.ndarray):
        """score, fails [n, C]; snaps, length [n * C] (seed-major)."""
        c = score.shape[1]
        arrays = snaps.to_numpy()
        for i, j in enumerate(np.argmax(score, axis=1)):
            if fails[i, j] and score[i, j] > self.score[i]:
                self.score[i] = score[i, j]
                self.snap[i] = {k: v[i * c + j] for k, v in arrays.items()}
                self.step[i] = int(length[i * c + j])

    @property
    def found(self) -> int:
        return int(np.isfinite(self.score).sum())


class _CEM:
    """Cross-entropy method over delta [n, C, k, A]: draws from N(mu, sigma) clipped to the box;
    mu, sigma move to the feasible elites."""

    def __init__(self, cfg: SearchConfig, n: int, a_size: int) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.mu = np.zeros((n, cfg.perturb_steps, a_size), np.float32)
        self.sigma = np.full_like(self.mu, cfg.init_sigma * cfg.epsilon)
        self.surrogate_steps = 0  # env steps besides the true evaluations

    def propose(self) -> np.ndarray:
        cfg, mu = self.cfg, self.mu
        noise = self.rng.standard_normal((mu.shape[0], cfg.candidates) + mu.shape[1:])
        d = mu[:, None] + self.sigma[:, None] * noise.astype(np.float32)
        return np.clip(d, -cfg.epsilon, cfg.epsilon)

    def tell(self, deltas: np.ndarray, score: np.ndarray) -> None:
        top = np.argsort(-score, axis=1)[:, : self.cfg.elites]
        for i in range(score.shape[0]):
            elite = [j for j in top[i] if np.isfinite(score[i, j])]
            if elite:
                self.mu[i] = deltas[i, elite].mean(0)
                self.sigma[i] = np.maximum(deltas[i, elite].std(0), 0.05 * self.cfg.epsilon)


def surrogate_env(env: Env, ls_iterations: int) -> Env:
    """`env` with one constraint-solver iteration and `ls_iterations` line-search steps per
    physics substep: the dynamics the gradient method differentiates. MJX's solver loops with a
    `while_loop` (no reverse-mode derivative) unless it runs one iteration. The options tuple
    names the change, so jit never mistakes it for `env` (Env compares by name and options)."""
    brax_env = copy.copy(env.brax_env)
    brax_env.sys = env.brax_env.sys.tree_replace(
        {"opt.iterations": 1, "opt.ls_iterations": ls_iterations}
    )
    options = env.options + (("search_surrogate_solver", (1, ls_iterations)),)
    return dataclasses.replace(env, brax_env=brax_env, options=options)


def _surrogate_loss(env: Env, arch_t: tuple, arch_r: tuple, cfg: SearchConfig):
    """(params_t, norm_t, params_r, norm_r, seeds [N], deltas [N, C, k, A]) -> (loss summed,
    (test soft margin [N * C], reference soft margin [N * C])): differentiable in deltas."""
    act_t, act_r = checkpoint.act_of_arch(arch_t), checkpoint.act_of_arch(arch_r)
    tau, name = cfg.temperature, env.name

    def step_margin(core, action):
        nxt, _ = jax.vmap(env.step)(core, action)
        return nxt, health.margins(name, nxt.pipeline_state)  # [M, K]

    def rollout(act, params, norm, core):
        body = jax.checkpoint(lambda c, _: step_margin(c, act(params, norm, c.obs)))
        return jax.lax.scan(body, core, None, length=cfg.horizon)[1]  # [H, M, K]

    def loss(p_t, n_t, p_r, n_r, seeds: Snapshot, deltas: jax.Array):
        n, c = deltas.shape[:2]
        core = jax.vmap(env.restore)(jax.tree.map(lambda x: jnp.repeat(x, c, axis=0), seeds))
        flat = jnp.swapaxes(deltas.reshape((n * c,) + deltas.shape[2:]), 0, 1)  # [k, M, A]
        perturb = jax.checkpoint(
            lambda co, d: step_margin(co, jnp.clip(act_r(p_r, n_r, co.obs) + d, -1.0, 1.0))
        )
        core, m_k = jax.lax.scan(perturb, core, flat)
        m_t = health.soft_min(rollout(act_t, p_t, n_t, core), tau, axis=(0, 2))
        # the reference must stay healthy through the perturbed steps and its own H steps
        m_r = health.soft_min(
            jnp.concatenate([m_k, rollout(act_r, p_r, n_r, core)]), tau, axis=(0, 2)
        )
        per = m_t + cfg.ref_weight * jax.nn.relu(cfg.ref_margin - m_r)
        return jnp.sum(jnp.where(jnp.isfinite(per), per, 0.0)), (m_t, m_r)

    return loss


def _descend_impl(env, arch_t, arch_r, cfg: SearchConfig, args, seeds, deltas, opt_state):
    """`grad_steps` projected Adam steps on deltas [N, C, k, A] (see `_Gradient`); returns
    (deltas, opt_state, (test soft margins, reference soft margins) of the last step's start)."""
    senv = surrogate_env(env, cfg.surrogate_ls_iterations)
    grad = jax.grad(_surrogate_loss(senv, arch_t, arch_r, cfg), argnums=5, has_aux=True)
    opt = optax.adam(cfg.learning_rate)

    def body(_, carry):
        d, st, _ = carry
        g, aux = grad(*args, seeds, d)
        norm = jnp.sqrt(jnp.sum(jnp.square(g), axis=(2, 3), keepdims=True))
        g = g * jnp.minimum(1.0, cfg.clip_norm / jnp.maximum(norm, 1e-12))
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, st = opt.update(g, st)
        return jnp.clip(d + upd, -cfg.epsilon, cfg.epsilon), st, aux

    m = deltas.shape[0] * deltas.shape[1]
    zero = (jnp.zeros((m,)), jnp.zeros((m,)))
    return jax.lax.fori_loop(0, cfg.grad_steps, body, (deltas, opt_state, zero))


# static: env, the two architectures and the config, so that searches with other params or
# seeds (of the same sizes) reuse the compiled program
_descend = jax.jit(_descend_impl, static_argnums=(0, 1, 2, 3))


class _Gradient:
    """Projected Adam on delta [n, C, k, A], descending the surrogate of `_surrogate_loss`
    through the surrogate dynamics; each candidate's gradient clipped to `clip_norm`, non-finite
    gradients zeroed, delta projected onto the box after every step."""

    def __init__(self, env: Env, test: Policy, ref: Policy, seeds: Snapshot, cfg: SearchConfig):
        if env.name not in health.ENVS:
            raise ValueError(
                f"search --method grad has no health margin for env {env.name!r}; "
                f"known: {', '.join(health.ENVS)}"
            )
        self.static = (env, test.arch(), ref.arch(), cfg)
        self.args = (test.params, test.normalizer, ref.params, ref.normalizer)
        self.seeds = jax.tree.map(jnp.asarray, seeds)
        rng = np.random.default_rng(cfg.seed)
        shape = (len(seeds), cfg.candidates, cfg.perturb_steps, env.action_size)
        draw = rng.standard_normal(shape).astype(np.float32) * (cfg.init_sigma * cfg.epsilon)
        self.deltas = jnp.asarray(np.clip(draw, -cfg.epsilon, cfg.epsilon))
        self.opt_state = optax.adam(cfg.learning_rate).init(self.deltas)
        self.margins: tuple[np.ndarray, np.ndarray] | None = None  # of the latest step
        per_step = cfg.perturb_steps + 2 * cfg.horizon
        self.surrogate_steps = 0
        self._steps_per_round = int(np.prod(shape[:2])) * cfg.grad_steps * per_step

    def propose(self) -> np.ndarray:
        self.deltas, self.opt_state, aux = _descend(
            *self.static, self.args, self.seeds, self.deltas, self.opt_state
        )
        self.margins = jax.tree.map(np.asarray, aux)
        self.surrogate_steps += self._steps_per_round
        return np.asarray(self.deltas)

    def tell(self, deltas: np.ndarray, score: np.ndarray) -> None:
        del deltas, score  # the descent goes on from where it is; the keeper holds the best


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
    steps and `reference` survives them, by `config.method` (see the module docstring)."""
    if config.method == "grad" and env.physics != "jax":
        raise ValueError(
            f"method grad differentiates through MJX's JAX physics, and this env steps "
            f"{env.physics!r}: use physics jax (--physics jax or RELAYJAX_PHYSICS=jax), or "
            "method cem"
        )
    t0 = time.perf_counter()
    cfg, L = config, config.length
    n, a_size = len(seeds), env.action_size
    program = _perturbed_program(env, reference, cfg.perturb_steps)
    play = lambda snaps: relay.relay_evaluate(  # noqa: E731
        [test, reference], snaps, L, env=env, checkpoints=(L,), max_batch=max_batch
    )
    base = play(seeds)
    if cfg.method == "grad":
        method: Any = _Gradient(env, test, reference, seeds, cfg)
    else:
        method = _CEM(cfg, n, a_size)
    best = _Best(n)
    for it in range(cfg.iterations):
        deltas = method.propose()
        snaps, ok = program(reference.params, reference.normalizer, seeds, jnp.asarray(deltas))
        snaps = jax.tree.map(np.asarray, snaps)
        res = play(snaps)
        score = _score(res[0], res[1], np.asarray(ok), L).reshape(n, cfg.candidates)
        fails = res[0].terminated.reshape(n, -1) & np.isfinite(score)
        method.tell(deltas, score)
        best.update(score, fails, snaps, res[0].length)
        if log is not None:
            log(
                f"iteration {it + 1}/{cfg.iterations}: feasible "
                f"{np.isfinite(score).mean():.0%}, test fails on {fails.sum() / fails.size:.0%}; "
                f"seeds with a failing state so far: {best.found}/{n}"
            )
    found = [i for i in range(n) if best.snap[i] is not None]
    if found:
        stacked = {k: np.stack([best.snap[i][k] for i in found]) for k in best.snap[found[0]]}
    else:
        stacked = {k: v[:0] for k, v in jax.tree.map(np.asarray, seeds).to_numpy().items()}
    evaluated = n * cfg.candidates * cfg.iterations
    return SearchResult(
        states=Snapshot(**stacked),
        seed_index=np.asarray(found, np.int64),
        test_failure_step=best.step[found],
        seeds_test_failed=np.asarray(base[0].terminated, bool),
        seeds_reference_failure_rate=float(base[1].terminated.mean()),
        evaluated=evaluated,
        env_steps=int(2 * n * L + evaluated * (cfg.perturb_steps + 2 * L) + method.surrogate_steps),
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
            "search_method": config.method,
            "search": config.settings(),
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


def seed_states(specs: Sequence[str], max_seeds: int | None) -> Snapshot:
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
    p.add_argument(
        "--method",
        choices=METHODS,
        default=d.method,
        help="cem: cross-entropy method over the perturbations (default); grad: projected Adam "
        "on a soft health margin differentiated through H steps of the physics, candidates "
        "judged by the true relay evaluation every --grad-steps steps",
    )
    p.add_argument("--length", type=int, default=d.length, help=f"L ({d.length})")
    p.add_argument("--perturb-steps", type=int, default=d.perturb_steps, help="k")
    p.add_argument("--epsilon", type=float, default=d.epsilon, help="action perturbation bound")
    p.add_argument(
        "--candidates", type=int, default=d.candidates, help="per seed (cem: per iteration)"
    )
    p.add_argument(
        "--iterations", type=int, default=d.iterations, help="rounds, each a true evaluation"
    )
    p.add_argument("--elite-frac", type=float, default=d.elite_frac, help="cem")
    p.add_argument("--init-sigma", type=float, default=d.init_sigma, help="times epsilon")
    p.add_argument("--seed", type=int, default=d.seed)
    g = p.add_argument_group(
        "--method grad", "loss = softmin(test margins) + W * relu(M - softmin(reference margins))"
    )
    g.add_argument("--grad-steps", type=int, default=d.grad_steps, help="Adam steps per round")
    g.add_argument("--horizon", type=int, default=d.horizon, help="H: differentiable steps")
    g.add_argument("--learning-rate", type=float, default=d.learning_rate)
    g.add_argument("--temperature", type=float, default=d.temperature, help="soft-min tau")
    g.add_argument("--ref-weight", type=float, default=d.ref_weight, help="W")
    g.add_argument(
        "--ref-margin", type=float, default=d.ref_margin, help="M: the reference's margin target"
    )
    g.add_argument("--clip-norm", type=float, default=d.clip_norm, help="per candidate")
    g.add_argument(
        "--surrogate-ls-iterations",
        type=int,
        default=d.surrogate_ls_iterations,
        help="line-search steps of the differentiated solver",
    )
    p.add_argument("--max-batch", type=int, default=8192)
    compile_cache.add_argument(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    compile_cache.enable(args.compile_cache)
    try:
        out = Path(args.out)
        outputs.check_writable(out.parent)
        names = [f.name for f in dataclasses.fields(SearchConfig)]
        config = SearchConfig(**{k: getattr(args, k) for k in names})
        test, ref = checkpoint.load_policy(args.test), checkpoint.load_policy(args.reference)
        if test.meta["env"] != ref.meta["env"]:
            raise ValueError(
                f"--test is a {test.meta['env']} agent, --reference a {ref.meta['env']} one"
            )
        env = make_env(str(ref.meta["env"]))
        seeds = seed_states(args.seeds, args.max_seeds)
        log = lambda m: print(f"[search] {m}", file=sys.stderr)  # noqa: E731
        res = search(env, test, ref, seeds, config, max_batch=args.max_batch, log=log)
        states = to_state_set(env, res, ref, test, config)
        relay.save_states(out, states)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"error: {' '.join(str(e).split())}") from None
    except OSError as e:
        raise SystemExit(f"error: {outputs.os_error_line(e)}") from None
    print(
        f"{config.method}: {res.found} of {len(seeds)} seeds gave a state where {test.name} "
        f"fails within {config.length} steps and {ref.name} survives (the test agent fails from "
        f"{res.seeds_test_failure_rate:.0%} of the seeds themselves); {res.evaluated} candidates, "
        f"{res.env_steps:,} env steps, {res.seconds:.0f} s; wrote {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
