"""Self-Trajectory Augmentation (paper sec. 3.2, appendix A): a device-resident pool of the agent's
own earlier states, and restarts from the ones its value function is least sure of.

`STASource` is a reset source (see `relayjax.rollout`): a static, hashable config whose dynamic
part, `STAState`, is a plain pytree of arrays, so it is jitted, vmapped over seeds and checkpointed
with the rest of the training state (pool, history, thresholds, counters, all of it). Nothing here
knows the learner: it sees snapshots and rewards, and calls the `value_fn` it is handed
(Q(s, pi(s)) for SAC / TD3, V(s) for PPO). Nor does the config know the number of envs B: every
array of the state has a size fixed by the config, and B is read from the shapes at trace time.

What happens each collector step (B envs, all at once through masks, no host transfer)
------------------------------------------------------------------------------------------
plan (before the env step), for every env, whether or not it will end:
  1. eligible pool rows: score * gamma >= omega_max (omega_max = largest omega seen so far);
  2. draw N_c candidates uniformly among them (with replacement: the eligible set is normally far
     larger than N_c, and sampling with replacement is one cumsum + searchsorted over the pool);
  3. evaluate value_fn on the B * N_c candidate observations and keep the lowest value divided
     by the candidate's score rate ('q_rate', the default: the authors' rule 3), or the lowest
     value ('q', the paper's text);
  4. use the pool with probability p0, once at least `min_pool` rows are eligible; the segment
     then lasts L_r steps and its cut is a truncation (bootstrapped by the learner, see resets).
observe (after the env step): every k-th state of every env enters the history; once lambda
rewards after it are known it gets its score, and, if drawn (probability keep_prob, default
1 / lambda), it is admitted to the pool when score > omega. A segment started from the pool
re-scores its row. At the end of each epoch omega is recomputed from that epoch's scores.

Design choices
--------------
Score. 'sum' (the paper's default): score(s_t) = r_t + ... + r_{t+lambda-1}. A state is scored as
  soon as those lambda rewards are known; if its segment ends earlier, by termination *or* by
  truncation, it is dropped unscored. Dropping truncated windows too follows the paper's remark
  that lambda = 50 < L_r = 100 "since we want to include the states in the trajectories that start
  from states in S_STA": with a cut at L_r, exactly the states whose lambda-window fits in the
  segment are scored, and a partial sum would not be comparable with full ones. (A state whose
  window fills exactly at the segment's last step is scored.)
  'avg' (appendix, "average reward"): score(s_t) = sum_{i>=t} r_i / (T - t) over the rest of its
  segment, T its end by termination or truncation; so every state is scored when its segment ends
  (or after `horizon` steps, default the episode length, which never binds for an ordinary
  episode). The 'q_rate' choice divides the value by the score rate: score / lambda for 'sum'
  (reward per step), the score itself for 'avg'. Candidates with a non-positive rate rank last.
Re-admission. The first state of a segment started from the pool is an exact copy of a pool row;
  it is not scored again (it would only add duplicates).
History (memory). States waiting for their score live in a buffer of `history` rows (default
  65536), whatever B: every k-th collector step each env's current state enters it (a global
  schedule, so one block of B rows is written and, in 'sum' mode, exactly one block is completed
  per step: a dynamic slice, no search). A state waits `horizon` steps at most (lambda for 'sum'),
  so B * ceil(horizon / k) rows are needed; k starts at `stride` (default 1) and is raised at
  trace time until that fits. Humanoid (1636 B a snapshot), 'sum': 65536 rows = 107 MB per seed,
  every state a candidate (k = 1) up to B = 1310 envs, every 4th state at B = 4096. 'avg' waits
  up to 1000 steps, so it subsamples more (k = 2 at B = 128).
Epoch. `epoch_env_steps` env steps (Spinning Up's 4000), i.e. ceil(4000 / B) collector steps.
  omega = the (1 - eta) quantile (linear, as numpy) of the scores of the states scored during the
  latest completed epoch (at most `epoch_buffer` of them; more are admitted, but the quantile uses
  the first ones), so that a fraction eta of them lies above it; omega_max = the largest omega so
  far. During the first epoch there is no omega yet and nothing is admitted. An epoch that scored
  no state leaves omega unchanged.
Sampling and replacement. A scored state is drawn for admission with probability keep_prob
  (default 1 / lambda: the authors store int(len / lambda) random states of each episode or pool
  segment), and the first `skip_first` = 10 states of every segment are never candidates (their
  draws start at index 10). So the pool fills slowly and spans the whole run: about 1.5% of a
  run's states pass both draws, 30k rows for Walker2d's 2M steps, well inside the default
  capacity. Once it is full, 'reservoir' (default) writes over dead rows first (score * gamma <
  omega_max: omega_max never falls, so these can never be candidates again; the authors replace
  such a row when they find one) and otherwise keeps the n-th admitted state with probability
  C / n at a uniform row, so that old states stay represented. 'fifo' (the earlier default)
  overwrites the oldest row: with every state admitted the pool was a window over the latest
  few percent of training. `metrics` report the admission step of the oldest and the median row.
Re-scoring ('sum' only). Once a segment started from pool row i has lasted lambda - 1 steps, the
  row's score becomes max(its score, the segment's first lambda - 1 rewards), as the authors do
  after each pool segment; a row replaced in the meantime is left alone (its admission step no
  longer matches).
Statistics (`metrics`) are those of the latest completed epoch: the fraction of segment starts
  that came from the pool (starts are seen at their first step), states scored / admitted, and the
  mean value of the chosen candidates vs all candidates, over the plans made for every env while
  the pool was ready (candidates do not depend on whether the env then ends, so this is the same
  distribution as over the pool starts alone). `plan` returns only a ResetPlan and cannot record
  anything: the collector calls `plan_and_update`, the optional extension of the reset-source
  protocol documented in `relayjax.rollout`.

Where the paper's text and the authors' code differ
---------------------------------------------------
Defaults follow the code that produced the paper's tables: lan-lc/spinningup,
spinup/algos/pytorch/gsac/gsac2.py, run as `launcher_gsac2.py` with the names its evaluation
notebook (eval_gsac.ipynb) reads, e.g. `Walker2d-v3_gsac3_tttr75_sn5_sr3_owr16` (eta 0.75,
N_c 5, choice rule 3, gamma 1.6).
- Choice (paper sec. 3.2: "the lowest Q(s, pi(s))"; gsac2.py `CheckPoint.get_sample_score`,
  rule 3, the largest -Q / (100 * score / lambda)): 'q_rate', the lowest Q / (score / lambda),
  the same order for positive scores; 'q' is the text's rule.
- Pool contents (the paper leaves it open; gsac2.py `update_check_points`): int(len / lambda)
  random states per segment, from its 10th state on, kept for the whole run; see above.
- Re-scoring (not in the paper; gsac2.py `update_check_points` on `old_id`): see above.
- Start of pool restarts: the code waits for 0.5 * 4000 = 2000 stored states
  (`start_sample_ratio`, `traj_buf_size`); `min_pool` = 2000 counts eligible rows.
- Kept from our earlier reading, not the code (stated so that a reader can weigh them):
  omega is the (1 - eta) quantile of the latest epoch's state scores, where the code compares a
  state's mean reward over lambda steps with the 25% quantile of the mean reward of the latest
  40 episodes or segments (and starts omega_max at 2.0 reward per step); candidates are N_c
  draws among eligible rows, where the code makes 3 * N_c draws from the whole pool and keeps
  the eligible ones, up to N_c; p0 = 0.9, the code's 1000 / (1000 + L_r) = 0.909. The code reads
  Q at the observation one step before the stored state (its `trajs` pair a state with the
  observation the step was taken from); we read it at the state's own observation.

Modules: the history and its scoring (steps 1 to 3 of observe, re-scoring) are in
`relayjax.sta_history`, the pool's rows and eviction in `relayjax.sta_pool`; this module holds
the source, its state, admission, epochs and the restarts, and re-exports `History`, `Geometry`
and `Pool`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from relayjax import sta_pool
from relayjax.envs import Env, Snapshot
from relayjax.resets import EnvState, ResetPlan, Transition
from relayjax.sta_history import Geometry, History, after, empty_history, rescore, take_step
from relayjax.sta_pool import EVICTIONS, Pool

ValueFn = Callable[[jax.Array], jax.Array]
Layout = tuple[tuple[str, tuple[int, ...], str], ...]

SCORES = ("sum", "avg")
CHOICES = ("q_rate", "q")
SNAPSHOT_FIELDS = tuple(f.name for f in dataclasses.fields(Snapshot))


@struct.dataclass
class Stats:
    """Counts and sums over one epoch (float32, so that long runs cannot overflow)."""

    starts: jax.Array  # segment starts observed
    pool_starts: jax.Array  # of which from the pool
    plans: jax.Array  # env plans made while the pool was ready
    value_chosen: jax.Array  # sum over those plans of the chosen candidate's value
    value_candidates: jax.Array  # sum over those plans of the mean value of the N_c candidates
    scored: jax.Array  # states that received a score
    sampled: jax.Array  # of which drawn for admission (`sample_prob`)
    admitted: jax.Array  # of which admitted to the pool
    rescored: jax.Array  # pool rows whose score a pool segment raised
    dropped: jax.Array  # scored states beyond what one step can admit ('avg' bursts)


def _zero_stats() -> Stats:
    # one array per field: a caller that donates the state cannot donate one buffer twice
    return Stats(*(jnp.zeros((), jnp.float32) for _ in dataclasses.fields(Stats)))


@struct.dataclass
class STAState:
    pool: Pool
    hist: History
    step: jax.Array  # [] int32: collector steps observed
    epoch: jax.Array  # [] int32: index of the current epoch
    omega: jax.Array  # [] float32: admission threshold (+inf until the first epoch ends)
    omega_max: jax.Array  # [] float32: largest omega so far (-inf until the first epoch ends)
    epoch_scores: jax.Array  # [Q] float32: scores of the states scored in the current epoch
    epoch_count: jax.Array  # [] int32: how many of epoch_scores are filled
    cur: Stats  # current epoch
    last: Stats  # latest completed epoch (what metrics() reports)
    plan_token: jax.Array  # [] float32: made from what the latest plan read (see observe)
    key: jax.Array  # PRNG key of the admission draws and of reservoir replacement


def snapshot_layout(env: Env) -> Layout:
    """(field, per-state shape, dtype) of the env's snapshots: a hashable description."""
    spec = env.snapshot_spec()
    return tuple(
        (n, tuple(getattr(spec, n).shape), str(getattr(spec, n).dtype)) for n in SNAPSHOT_FIELDS
    )


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclasses.dataclass(frozen=True)
class STASource:
    """The STA reset source (see the module docstring for the rules). All fields are static.

    Build it with `STASource.for_env(env, ...)`, which reads the snapshot layout from the env.
    """

    method: ClassVar[str | None] = "sta"

    layout: Layout  # snapshot_layout(env)
    capacity: int = 100_000  # C: pool rows
    lam: int = 50  # lambda: rewards summed by the 'sum' score
    eta: float = 0.75  # eta_STA: fraction of an epoch's states that pass omega
    p0: float = 0.9  # probability that an ended env restarts from the pool
    num_candidates: int = 5  # N_c
    gamma: float = 1.0  # candidates need score * gamma >= omega_max
    segment_steps: int = 100  # L_r: length of a segment started from the pool
    min_pool: int = 2000  # least number of eligible rows before any pool start
    choice: str = "q_rate"  # 'q_rate' lowest value / score rate (the code), 'q' lowest value
    score: str = "sum"  # 'sum' next-lambda reward sum, 'avg' average reward to segment end
    epoch_env_steps: int = 4000  # env steps (all envs together) per epoch
    history: int = 65536  # P: rows of states waiting for their score
    stride: int = 1  # least k (raised at trace time so that the history fits)
    horizon: int = 50  # steps a state waits at most: lambda ('sum'), avg_horizon ('avg')
    sample_prob: float | None = None  # chance that a scored state may be admitted; None: 1/lambda
    skip_first: int = 10  # the first states of every segment are never candidates
    evict: str = "reservoir"  # a full pool: 'reservoir' (dead rows first) or 'fifo'
    rescore: bool = True  # raise a row's score by what its pool segment earned ('sum' only)

    @classmethod
    def for_env(cls, env: Env, *, avg_horizon: int | None = None, **kwargs: Any) -> STASource:
        """STA for `env`; kwargs are fields. avg_horizon ('avg' only): default episode length."""
        score = kwargs.get("score", "sum")
        if score == "avg":
            horizon = int(avg_horizon or env.episode_length)
            kwargs.setdefault("rescore", False)  # re-scoring is defined for the 'sum' score
        else:
            _check(avg_horizon is None, "avg_horizon applies only to score 'avg'")
            horizon = int(kwargs.get("lam", 50))
        return cls(layout=snapshot_layout(env), horizon=horizon, **kwargs)

    def __post_init__(self) -> None:
        _check(self.score in SCORES, f"score {self.score!r}; choose one of {', '.join(SCORES)}")
        _check(
            self.choice in CHOICES, f"choice {self.choice!r}; choose one of {', '.join(CHOICES)}"
        )
        _check(self.capacity >= 1, f"capacity must be >= 1, got {self.capacity}")
        _check(self.lam >= 1, f"lambda must be >= 1, got {self.lam}")
        _check(0.0 < self.eta <= 1.0, f"eta_STA must be in (0, 1], got {self.eta}")
        _check(0.0 <= self.p0 <= 1.0, f"p0 must be in [0, 1], got {self.p0}")
        _check(self.num_candidates >= 1, f"N_c must be >= 1, got {self.num_candidates}")
        _check(self.gamma > 0.0, f"gamma must be > 0 (the paper uses >= 1), got {self.gamma}")
        _check(self.segment_steps >= 1, f"L_r must be >= 1, got {self.segment_steps}")
        _check(
            1 <= self.min_pool <= self.capacity,
            f"min_pool must be in [1, capacity = {self.capacity}], got {self.min_pool}",
        )
        _check(
            self.epoch_env_steps >= 1, f"epoch env steps must be >= 1, got {self.epoch_env_steps}"
        )
        _check(self.history >= 1, f"history rows must be >= 1, got {self.history}")
        _check(self.stride >= 1, f"stride must be >= 1, got {self.stride}")
        _check(self.horizon >= 1, f"horizon must be >= 1, got {self.horizon}")
        if self.score == "sum":
            _check(self.horizon == self.lam, f"score 'sum' needs horizon == lambda ({self.lam})")
        _check(
            self.evict in EVICTIONS,
            f"evict {self.evict!r}; choose one of {', '.join(EVICTIONS)}",
        )
        _check(
            self.sample_prob is None or 0.0 < self.sample_prob <= 1.0,
            f"sample_prob must be in (0, 1], got {self.sample_prob}",
        )
        _check(self.skip_first >= 0, f"skip_first must be >= 0, got {self.skip_first}")
        _check(
            not (self.rescore and self.score != "sum"),
            "rescore needs score 'sum' (the authors re-score the lambda-step sum)",
        )
        names = tuple(n for n, _, _ in self.layout)
        _check(names == SNAPSHOT_FIELDS, f"layout fields {names}, expected {SNAPSHOT_FIELDS}")

    # ---------------------------------------------------------------- sizes

    def geometry(self, num_envs: int) -> Geometry:
        """Stride, history blocks and epoch length for B = num_envs (static)."""
        blocks = self.history // num_envs
        if blocks < 1:
            raise ValueError(
                f"STA history of {self.history} rows cannot hold one state of each of "
                f"{num_envs} envs; raise it to >= {num_envs}"
            )
        stride = max(self.stride, math.ceil(self.horizon / blocks))
        return Geometry(
            num_envs=num_envs,
            stride=stride,
            slots=math.ceil(self.horizon / stride),
            epoch_steps=max(1, math.ceil(self.epoch_env_steps / num_envs)),
        )

    @property
    def epoch_buffer(self) -> int:
        """Q: scores of one epoch kept for its quantile."""
        return max(8192, 2 * self.epoch_env_steps)

    @property
    def snapshot_bytes(self) -> int:
        return int(sum(math.prod(s) * np.dtype(d).itemsize for _, s, d in self.layout))

    def memory_bytes(self) -> dict[str, int]:
        """Device memory of one seed's source state, by part."""
        row = self.snapshot_bytes
        return {
            "pool": self.capacity * (row + 12),
            "history": self.history * (row + 9),
            "epoch_scores": 4 * self.epoch_buffer,
        }

    def describe(self, num_envs: int | None = None) -> str:
        m = self.memory_bytes()
        mib = lambda b: f"{b / 2**20:.1f} MiB"  # noqa: E731
        text = (
            f"STA: pool {self.capacity} x {self.snapshot_bytes} B = {mib(m['pool'])} and history "
            f"{self.history} rows = {mib(m['history'])} per seed; score {self.score} (horizon "
            f"{self.horizon}), eta {self.eta}, gamma {self.gamma}, N_c {self.num_candidates}, "
            f"choice {self.choice}, p0 {self.p0}, L_r {self.segment_steps}, min {self.min_pool}, "
            f"epoch {self.epoch_env_steps} env steps; admits 1 in {1 / self.keep_prob:.3g} scored "
            f"states, skipping each segment's first {self.skip_first}; eviction {self.evict}; "
            f"re-scoring {'on' if self.rescore else 'off'}"
        )
        if num_envs is not None:
            g = self.geometry(num_envs)
            text += f"; with {num_envs} envs: stride {g.stride}, epoch {g.epoch_steps} steps"
        return text

    # ---------------------------------------------------------------- the protocol

    def _zeros(self, lead: tuple[int, ...]) -> Snapshot:
        return Snapshot(**{n: jnp.zeros(lead + s, d) for n, s, d in self.layout})

    def init(self, key: jax.Array) -> STAState:
        """An empty pool and history; `key` drives admission sampling and replacement."""
        c, p = self.capacity, self.history
        zf = lambda *shape: jnp.zeros(shape, jnp.float32)  # noqa: E731
        zi = lambda *shape: jnp.zeros(shape, jnp.int32)  # noqa: E731
        return STAState(
            pool=sta_pool.empty(self._zeros((c,))),
            hist=empty_history(self._zeros((p,))),
            step=zi(),
            epoch=zi(),
            omega=jnp.asarray(jnp.inf, jnp.float32),
            omega_max=jnp.asarray(-jnp.inf, jnp.float32),
            epoch_scores=zf(self.epoch_buffer),
            epoch_count=zi(),
            cur=_zero_stats(),
            last=_zero_stats(),
            plan_token=zf(),
            key=key,
        )

    @property
    def keep_prob(self) -> float:
        """Chance that a scored state is drawn for admission: `sample_prob`, or 1 / lambda."""
        return float(self.sample_prob) if self.sample_prob is not None else 1.0 / self.lam

    def eligible(self, state: STAState) -> jax.Array:
        """[C] bool: pool rows that may be candidates (in use and score * gamma >= omega_max)."""
        pool = state.pool
        in_use = jnp.arange(self.capacity) < pool.size
        return in_use & (pool.score * self.gamma >= state.omega_max)

    def plan(
        self, source_state: STAState, env_state: EnvState, key: jax.Array, value_fn: ValueFn
    ) -> ResetPlan:
        return self.plan_and_update(source_state, env_state, key, value_fn)[0]

    def plan_and_update(
        self, source_state: STAState, env_state: EnvState, key: jax.Array, value_fn: ValueFn
    ) -> tuple[ResetPlan, STAState]:
        """Rows for every env [B] (only the ended ones use them), and the state with the values of
        the choice added to the epoch's statistics. value_fn(obs [B * N_c, O]) -> [B * N_c]."""
        b, nc, c = int(env_state.t.shape[0]), self.num_candidates, self.capacity
        state = source_state
        pool = state.pool
        elig = self.eligible(state)
        cum = jnp.cumsum(elig.astype(jnp.int32))  # [C]
        n_elig = cum[-1]
        ready = n_elig >= self.min_pool
        k_cand, k_use = jax.random.split(key)
        # the u-th eligible row (0-based) is the first index where the running count reaches u+1
        u = jax.random.randint(k_cand, (b, nc), 0, jnp.maximum(n_elig, 1))
        idx = jnp.clip(jnp.searchsorted(cum, u + 1, side="left"), 0, c - 1).astype(jnp.int32)

        obs = pool.snap.obs[idx]  # [B, N_c, O]
        values = value_fn(obs.reshape((b * nc,) + obs.shape[2:])).reshape(b, nc)
        values = jnp.where(jnp.isnan(values), jnp.inf, values).astype(jnp.float32)
        rank = choice_rank(self.choice, values, pool.score[idx], self.lam, self.score)
        best = jnp.argmin(rank, axis=1)
        rows = jnp.arange(b)
        chosen = idx[rows, best]

        use = ready & (jax.random.uniform(k_use, (b,)) < self.p0)
        plan = ResetPlan(
            use_pool=use,
            snapshot=pool.snap.take(chosen),
            limit=jnp.full((b,), self.segment_steps, jnp.int32),
        )
        finite = jnp.isfinite(values)
        n_fin = jnp.maximum(jnp.sum(finite, 1), 1)
        mean_cand = jnp.sum(jnp.where(finite, values, 0.0), 1) / n_fin
        v_best = values[rows, best]
        ok = ready & jnp.isfinite(v_best)
        cur = state.cur
        cur = cur.replace(
            plans=cur.plans + jnp.sum(ok.astype(jnp.float32)),
            value_chosen=cur.value_chosen + jnp.sum(jnp.where(ok, v_best, 0.0)),
            value_candidates=cur.value_candidates + jnp.sum(jnp.where(ok, mean_cand, 0.0)),
        )
        # observe() writes admitted states into the pool in place. XLA orders a read before an
        # in-place write only through a data dependency, and nothing else links these reads (the
        # gathers above) to that write, so XLA would copy the whole pool every step (164 MB for
        # Humanoid; an optimization_barrier does not help, XLA removes it before). The token is
        # computed from everything read here; observe() makes its writes depend on it.
        token = jnp.sum(jnp.where(jnp.isfinite(v_best), v_best, 0.0))
        for leaf in jax.tree.leaves(plan.snapshot):
            token = token + jnp.sum(leaf.astype(jnp.float32))
        hist = state.hist
        if self.rescores:  # where each env's next segment comes from, if it ends now
            stamps = pool.step[chosen]
            token = token + jnp.sum(stamps.astype(jnp.float32))
            put = lambda buf, x: jax.lax.dynamic_update_slice_in_dim(buf, x, 0, 0)  # noqa: E731
            hist = hist.replace(
                next_origin=put(hist.next_origin, jnp.where(use, chosen + 1, 0).astype(jnp.int32)),
                next_stamp=put(hist.next_stamp, stamps),
            )
        return plan, state.replace(cur=cur, plan_token=token, hist=hist)

    def observe(self, source_state: STAState, prev: Snapshot, trans: Transition) -> STAState:
        """Take in one vectorised step: prev = snapshots [B] of the states the actions were taken
        in, trans = the step's transitions [B]. Scores, admits, and closes epochs."""
        state = source_state
        b = int(trans.reward.shape[0])
        g = self.geometry(b)
        c = state.step
        # 1.-3. the states enter the history, and those whose window is complete are scored
        hist, got = take_step(
            state.hist, prev, trans, c, g, self.score, self.horizon, self.skip_first
        )

        # 4. admission to the pool, after this step's plan has read it: a scored state is drawn
        # with probability keep_prob (the authors keep about one state per lambda steps)
        key, k_draw, k_evict = jax.random.split(state.key, 3)
        drawn = got.mask & (jax.random.uniform(k_draw, got.mask.shape) < self.keep_prob)
        admit = after(drawn & (got.score > state.omega), state.plan_token)
        hist, pool, rescored, read = self._rescore(
            hist, state.pool, trans, after(jnp.ones((), bool), state.plan_token)
        )
        admit = after(admit, read)  # the pool's writes after the re-scoring's reads too
        pool = sta_pool.insert(
            pool,
            got.snap,
            got.score,
            admit,
            state.epoch,
            c * b,
            sta_pool.Eviction(self.evict, self.gamma, state.omega_max),
            k_evict,
        )

        # 5. scores of this epoch, for the next omega
        scores, count = _append(state.epoch_scores, state.epoch_count, got.score, got.mask)

        # 6. logging: segment starts are seen at their first step (ep_length == 1)
        start = trans.ep_length == 1
        f = lambda x: jnp.sum(x.astype(jnp.float32))  # noqa: E731
        cur = state.cur
        cur = cur.replace(
            starts=cur.starts + f(start),
            pool_starts=cur.pool_starts + f(start & trans.from_pool),
            scored=cur.scored + f(got.mask),
            sampled=cur.sampled + f(drawn),
            admitted=cur.admitted + f(admit),
            rescored=cur.rescored + rescored,
            dropped=cur.dropped + got.dropped,
        )
        state = state.replace(
            pool=pool,
            hist=hist,
            epoch_scores=scores,
            epoch_count=count,
            cur=cur,
            step=c + 1,
            key=key,
        )
        return self._maybe_close_epoch(state, g.epoch_steps)

    @property
    def rescores(self) -> bool:
        """Re-scoring runs: `rescore` with a window of at least one reward (lambda >= 2)."""
        return self.rescore and self.lam >= 2

    def _rescore(
        self, hist: History, pool: Pool, trans: Transition, gate: jax.Array
    ) -> tuple[History, Pool, jax.Array, jax.Array]:
        """`sta_history.rescore` where it runs (`rescores`); without it nothing reads the
        per-env slots, and nothing is done (no rows raised, a zero token)."""
        zero = jnp.zeros((), jnp.float32)
        if not self.rescores:
            return hist, pool, zero, zero
        return rescore(hist, pool, trans, gate, self.lam)

    def _maybe_close_epoch(self, state: STAState, epoch_steps: int) -> STAState:
        end = (state.step % epoch_steps) == 0
        # the sort runs only at epoch ends (under a vmap over seeds, cond becomes a select)
        q = jax.lax.cond(
            end,
            lambda: masked_quantile(state.epoch_scores, state.epoch_count, 1.0 - self.eta),
            lambda: jnp.asarray(jnp.nan, jnp.float32),
        )
        update = end & (state.epoch_count > 0)
        omega = jnp.where(update, q, state.omega)
        omega_max = jnp.where(update, jnp.maximum(state.omega_max, q), state.omega_max)
        zero = _zero_stats()
        return state.replace(
            omega=omega,
            omega_max=omega_max,
            epoch=state.epoch + end.astype(jnp.int32),
            epoch_count=jnp.where(end, 0, state.epoch_count),
            last=jax.tree.map(lambda cur, last: jnp.where(end, cur, last), state.cur, state.last),
            cur=jax.tree.map(lambda cur, z: jnp.where(end, z, cur), state.cur, zero),
        )

    def metrics(self, source_state: STAState) -> dict[str, jax.Array]:
        """Scalars for logging; rates and means are over the latest completed epoch (NaN where
        nothing was counted yet, or before the first omega)."""
        st = source_state
        last = st.last
        ratio = lambda a, b: jnp.where(b > 0, a / jnp.maximum(b, 1.0), jnp.nan)  # noqa: E731
        finite_or_nan = lambda x: jnp.where(jnp.isfinite(x), x, jnp.nan)  # noqa: E731
        in_use = jnp.arange(self.capacity) < st.pool.size
        size = st.pool.size.astype(jnp.float32)
        return {
            "sta_pool_size": size,
            "sta_eligible": jnp.sum(self.eligible(st).astype(jnp.float32)),
            "sta_pool_score": ratio(jnp.sum(jnp.where(in_use, st.pool.score, 0.0)), size),
            "sta_omega": finite_or_nan(st.omega),
            "sta_omega_max": finite_or_nan(st.omega_max),
            "sta_epoch": st.epoch.astype(jnp.float32),
            "sta_pool_start_frac": ratio(last.pool_starts, last.starts),
            "sta_value_chosen": ratio(last.value_chosen, last.plans),
            "sta_value_candidates": ratio(last.value_candidates, last.plans),
            "sta_admit_frac": ratio(last.admitted, last.scored),
            "sta_scored": last.scored,
            "sta_sampled": last.sampled,
            "sta_rescored": last.rescored,
            "sta_dropped": last.dropped,
            "sta_pool_seen": st.pool.seen,
            **sta_pool.age_metrics(st.pool),
        }

    # ---------------------------------------------------------------- host-side helpers

    def pool_contents(self, source_state: STAState) -> dict[str, np.ndarray]:
        """The rows in use, as numpy (one seed): snapshot fields, score, epoch, step."""
        n = int(source_state.pool.size)
        pool = source_state.pool
        out = {k: v[:n] for k, v in pool.snap.to_numpy().items()}
        out.update(
            score=np.asarray(pool.score)[:n],
            epoch=np.asarray(pool.epoch)[:n],
            step=np.asarray(pool.step)[:n],
        )
        return out


def choice_rank(
    choice: str, values: jax.Array, scores: jax.Array, lam: int, score: str = "sum"
) -> jax.Array:
    """Rank of candidates (lower = chosen) from their values and pool scores, same shapes.

    'q': the value itself (the paper's text). 'q_rate': value / rate, rate = score / lambda
    for the 'sum' score (reward per step), the score itself for 'avg'; a candidate whose rate
    is not positive ranks last. For positive rates this orders candidates as the authors' rule
    3 does, which takes the largest -Q / (100 * score / lambda)."""
    if choice == "q":
        return values
    rate = scores / (lam if score == "sum" else 1.0)
    return jnp.where(rate > 0, values / jnp.where(rate > 0, rate, 1.0), jnp.inf)


def _append(
    buf: jax.Array, count: jax.Array, values: jax.Array, mask: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Append values[mask] to buf[count:] (what does not fit is dropped); returns buf, count."""
    rank = jnp.cumsum(mask.astype(jnp.int32)) - 1
    pos = jnp.where(mask, count + rank, buf.shape[0])
    buf = buf.at[pos].set(values.astype(buf.dtype), mode="drop")
    return buf, jnp.minimum(count + jnp.sum(mask.astype(jnp.int32)), buf.shape[0])


def masked_quantile(values: jax.Array, count: jax.Array, q: float) -> jax.Array:
    """The q-quantile of values[:count] with numpy's 'linear' rule (NaN if count == 0)."""
    n = values.shape[0]
    valid = jnp.arange(n) < count
    srt = jnp.sort(jnp.where(valid, values, jnp.inf))
    pos = q * (jnp.maximum(count, 1) - 1).astype(jnp.float32)
    lo = jnp.floor(pos).astype(jnp.int32)
    hi = jnp.minimum(lo + 1, jnp.maximum(count - 1, 0))
    frac = pos - lo.astype(jnp.float32)
    v = jnp.where(frac == 0, srt[lo], srt[lo] + frac * (srt[hi] - srt[lo]))
    return jnp.where(count > 0, v, jnp.nan)
