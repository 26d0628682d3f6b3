"""The numbers of relay evaluation (paper sec. 2), and the hashes that key its caches.

The protocol (`Protocol`; defaults are the paper's numbers, every one is a parameter)
------------------------------------------------------------------------------------
1. The stranger plays M = 200 episodes of T = 1000 steps from d0 with its deterministic policy
   (all M at once, one vmapped scan; several strangers of one architecture at once too).
2. The top eta = 0.5 of the episodes by return are kept.
3. From each kept episode K = 5 states s_t with 1 <= t <= T - L (L = 500) are sampled. The
   paper's definition of a controllable state also asks that the stranger played on for L steps
   after it, so a sampled state counts only if the stranger did not terminate in steps
   t .. t+L-1 of that episode. To get K such states without keeping all T snapshots on the
   device, `oversample * K` candidate times are drawn per episode before the rollout (a random
   order, without replacement), only those are snapshotted, and the first K valid candidates in
   draw order are kept: a uniform sample of the valid times. (GPU memory: the candidate buffer is
   [S, M, oversample*K] snapshots, ~7 MB for one Humanoid stranger, plus the [T, S, M] rewards.)
4. Reference replay: the stranger restarts from each of its states and plays L steps. Its
   failure rate is the "reference" column of the paper's Table 1. Replays need not be bit-exact
   on a GPU (another batch shape fuses differently; see relayjax.envs), which is why it is
   measured rather than assumed. A stranger whose reference failure rate is above
   `max_reference_failure` (20%), or that has no controllable state, is flagged: a poor source.
5. Test agents restart from the stranger's states and play L steps. By default they get only the
   states the stranger passed in its reference replay (`keep_all_states=False`), at most
   `max_states` of them.

Failure = the simulator's own termination (unhealthy, or non-finite physics) within L steps after
take-over. Physics keeps running after a termination, so the same L-step run also answers every
shorter L' <= L (`Protocol.lengths`, default 50/100/200/500) and the appendix variant "failure =
L-step return below a threshold" (`Protocol.thresholds`, default 500/1000/1500), where the return
is summed playing on through terminations.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from typing import Any

# bump when the meaning of cached state files or pair results changes
# 2: strangers' PRNG keys come from their params (checkpoint.params_sha256), not the file's hash
CACHE_VERSION = 2


@dataclasses.dataclass(frozen=True)
class Protocol:
    """The numbers of relay evaluation. Defaults: the paper (sec. 2.3 and the appendix tables)."""

    episodes: int = 200  # M: stranger episodes per stranger
    horizon: int = 1000  # T: steps per stranger episode
    eta: float = 0.5  # fraction of episodes kept, by return
    states_per_episode: int = 5  # K
    length: int = 500  # L: steps a test agent must play after take-over
    lengths: tuple[int, ...] = (50, 100, 200, 500)  # shorter L' answered from the same run
    thresholds: tuple[float, ...] = (500.0, 1000.0, 1500.0)  # failure = L-step return < thr
    max_reference_failure: float = 0.2  # strangers above this own failure rate are flagged
    keep_all_states: bool = False  # test agents also get states the stranger failed itself
    max_states: int | None = None  # at most this many states per stranger for test agents
    oversample: int = 4  # candidate times drawn per kept state (see the module docstring)
    require_survival: bool = True  # False: any t <= T-L, even after the stranger terminated
    seed: int = 0

    def __post_init__(self) -> None:
        def bad(name: str, value: Any, allowed: str) -> ValueError:
            return ValueError(f"Protocol.{name} = {value!r}; allowed: {allowed}")

        if self.episodes < 1:
            raise bad("episodes", self.episodes, "an int >= 1")
        if not 0.0 < self.eta <= 1.0:
            raise bad("eta", self.eta, "0 < eta <= 1")
        if not 1 <= self.length < self.horizon:
            raise bad("length", self.length, f"1 <= L < horizon ({self.horizon})")
        if not 1 <= self.states_per_episode <= self.horizon - self.length:
            raise bad(
                "states_per_episode",
                self.states_per_episode,
                f"1 <= K <= horizon - length ({self.horizon - self.length})",
            )
        bad_lengths = [x for x in self.lengths if not 1 <= x <= self.length]
        if bad_lengths:
            raise bad("lengths", self.lengths, f"each in 1 .. length ({self.length})")
        if not all(math.isfinite(t) for t in self.thresholds):
            raise bad("thresholds", self.thresholds, "finite numbers")
        if self.oversample < 1:
            raise bad("oversample", self.oversample, "an int >= 1")
        if self.max_states is not None and self.max_states < 1:
            raise bad("max_states", self.max_states, "None or an int >= 1")
        # normalise sequences to tuples so that the protocol stays hashable
        object.__setattr__(self, "lengths", tuple(int(x) for x in self.lengths))
        object.__setattr__(self, "thresholds", tuple(float(x) for x in self.thresholds))

    @property
    def checkpoints(self) -> tuple[int, ...]:
        """Steps at which returns are recorded: every L' in `lengths`, and L."""
        return tuple(sorted(set(self.lengths) | {self.length}))

    @property
    def episodes_kept(self) -> int:
        return max(1, int(self.eta * self.episodes + 0.5))

    @property
    def candidates(self) -> int:
        """Candidate times snapshotted per episode."""
        return min(self.oversample * self.states_per_episode, self.horizon - self.length)

    def states_digest(self, env_name: str) -> str:
        """Hash of everything a state file depends on (besides the stranger's policy file)."""
        keys = ("episodes", "horizon", "eta", "states_per_episode", "length", "oversample")
        keys += ("require_survival", "seed")
        d = {k: getattr(self, k) for k in keys}
        return _digest({"v": CACHE_VERSION, "env": env_name, "cp": self.checkpoints, **d})

    def pairs_digest(self, env_name: str, physics: str = "jax") -> str:
        """Hash of everything one (stranger, test agent) result depends on, besides the two
        policy files. Thresholds are left out: they are applied to the stored returns. The
        physics the pair is played on enters where it is not "jax" (so that the digests of
        results from before the physics option stand); a state file does not depend on it
        beyond its stored reference replay, which a read on the other physics warns of."""
        d = {"keep_all_states": self.keep_all_states, "max_states": self.max_states}
        if physics != "jax":
            d["physics"] = physics
        return _digest({"states": self.states_digest(env_name), **d})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes (the identity of a policy in every cache key)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
