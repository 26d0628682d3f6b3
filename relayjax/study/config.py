"""What a study is asked to do: presets, algorithm families, the relay protocol, and
`StudyConfig`, the one frozen object that a study run is built from."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from relayjax.relay import Protocol
from relayjax.study.bundle import BundleLimits

PRESETS = ("default", "cpu", "tiny")
# a family's own preset may also be the paper's (its SAC, one env and one update a step for 3M
# steps, is too slow for the study as a whole; its PPO, 16 envs, is what learns Hopper)
FAMILY_PRESETS = (*PRESETS, "paper")
OFF_POLICY = ("sac", "td3")
ON_POLICY = ("ppo", "sappo", "atla")
ALGOS = OFF_POLICY + ON_POLICY
OFF_POLICY_METHODS = (*OFF_POLICY, "sta", "naive")
FAMILY_NAMES = {"off": "off-policy (SAC, TD3, STA, naive)", "on": "on-policy (PPO, SA-PPO, ATLA)"}
# first seed of each method: seeds differ across methods, so no STA agent is a SAC agent's twin
SEED_BASE = {"sac": 0, "td3": 100, "ppo": 200, "sappo": 300, "atla": 400, "sta": 500, "naive": 600}
LABELS = {"sac": "SAC", "naive": "Naive", "sta": "STA"}
LABELS |= {"td3": "TD3", "ppo": "PPO", "sappo": "SA-PPO", "atla": "ATLA-PPO"}


@dataclasses.dataclass(frozen=True)
class Method:
    name: str  # the policies' `method`: sac, td3, ppo, sappo, atla, sta, naive
    algo: str
    family: str  # off / on (which step budget)
    test_only: bool = False


def study_algos(algos: Sequence[str]) -> list[str]:
    """`algos` without repeats, with SAC first where it is missing: STA and the naive method
    are measured against SAC."""
    out = list(dict.fromkeys(algos))
    return out if "sac" in out else ["sac", *out]


def methods_of(algos: Sequence[str]) -> list[Method]:
    """The populations (strangers and test agents) and STA (test-only); naive comes later."""
    out = [Method(a, a, family_of(a)) for a in algos]
    return out + [Method("sta", "sac", "off", True)]


def family_presets(
    preset: str | Mapping[str, str], off: str | None = None, on: str | None = None
) -> dict[str, str]:
    """The training preset of each family ('off', 'on'): `off` / `on` where given, else
    `preset` (a mapping is taken as it is, then `off` / `on` replace its entries)."""
    out = dict(preset) if isinstance(preset, Mapping) else dict.fromkeys(FAMILY_NAMES, preset)
    out.update({f: p for f, p in (("off", off), ("on", on)) if p is not None})
    for family in FAMILY_NAMES:
        if out.get(family) not in FAMILY_PRESETS:
            raise ValueError(
                f"unknown {family}-policy preset {out.get(family)!r}; "
                f"choose one of {', '.join(FAMILY_PRESETS)}"
            )
    return {f: out[f] for f in FAMILY_NAMES}


def default_config(env: str, preset: str, algo: str) -> Any:
    """`algo`'s default config (sta and naive: SAC's)."""
    from relayjax.agents import get_agent

    return get_agent("sac" if algo in ("sta", "naive") else algo).default_config(env, preset)


def config_fields(env: str, preset: str, algo: str) -> set[str]:
    """The config field names of `algo` (sta and naive: SAC's)."""
    return {f.name for f in dataclasses.fields(default_config(env, preset, algo))}


def algo_overrides(
    env: str, preset: str, algo: str, overrides: Mapping[str, Any]
) -> dict[str, Any]:
    """The part of a family's overrides that `algo`'s config has: SA-PPO's `sa_kappa` goes to
    SA-PPO only, a field every algorithm of the family has goes to all of them."""
    names = config_fields(env, preset, algo)
    return {k: v for k, v in overrides.items() if k in names}


def _family_members(family: str, algos: Sequence[str], given: bool) -> list[str]:
    members = [a for a in algos if family_of(a) == family]
    if given and not members:
        raise ValueError(f"--set-{family}-policy given, but no {family}-policy algorithm")
    return members


def _unknown_fields(
    env: str, preset: str, family: str, members: Sequence[str], keys: Iterable[str]
) -> ValueError | None:
    known = set().union(*(config_fields(env, preset, a) for a in members))
    unknown = sorted(set(keys) - known)
    if not unknown:
        return None
    return ValueError(
        f"--set-{family}-policy: unknown config field(s) {unknown} for {', '.join(members)}; "
        f"allowed: {', '.join(sorted(known))}"
    )


def family_overrides(
    env: str,
    preset: str | Mapping[str, str],
    algos: Sequence[str],
    overrides: Mapping[str, Mapping[str, Any]] | None,
) -> dict[str, dict[str, Any]]:
    """Config overrides per family ('off': SAC, TD3, STA, naive; 'on': PPO, SA-PPO, ATLA),
    checked now, so that a typo fails before hours of training rather than at the first run
    that has the field. Each field must belong to at least one algorithm of the family in
    `algos`; each algorithm takes the fields its config has (`algo_overrides`) and is checked
    with them. `preset`: one for both families, or one per family (`family_presets`)."""
    from relayjax import train

    presets = family_presets(preset)
    overrides = dict(overrides or {})
    bad = sorted(set(overrides) - set(FAMILY_NAMES))
    if bad:
        raise ValueError(f"unknown override family {bad}; choose from {', '.join(FAMILY_NAMES)}")
    out: dict[str, dict[str, Any]] = {}
    for family in FAMILY_NAMES:
        o = dict(overrides.get(family) or {})
        members = _family_members(family, algos, bool(o))
        p = presets[family]
        if err := _unknown_fields(env, p, family, members, o):
            raise err
        for algo in members:
            try:
                train.make_spec(env, algo, 1, None, p, algo_overrides(env, p, algo, o))
            except ValueError as e:
                raise ValueError(f"--set-{family}-policy for {algo}: {e}") from None
        out[family] = o
    return out


def parse_family_overrides(
    env: str,
    preset: str | Mapping[str, str],
    algos: Sequence[str],
    items: Mapping[str, Sequence[str]],
) -> dict[str, dict[str, Any]]:
    """`--set-off-policy` / `--set-on-policy` KEY=VALUE strings to typed overrides, each value
    typed by the config (in the family's preset) of the family's first algorithm in `algos`
    that has the field."""
    from relayjax import train

    presets = family_presets(preset)
    out: dict[str, dict[str, Any]] = {}
    for family, texts in items.items():
        if not texts:
            continue
        fpre = presets[family]
        members = _family_members(family, algos, True)
        parsed: dict[str, Any] = {}
        for text in texts:
            key = text.partition("=")[0].strip()
            if err := _unknown_fields(env, fpre, family, members, [key] if key else []):
                raise err
            owner = next((a for a in members if key in config_fields(env, fpre, a)), members[0])
            try:
                cfg = default_config(env, fpre, owner)
                parsed.update(train.parse_overrides(cfg, [text]))
            except ValueError as e:
                raise ValueError(f"--set-{family}-policy for {owner}: {e}") from None
        out[family] = parsed
    return out


def family_of(method: str) -> str:
    """'off' or 'on': which step budget and overrides an algorithm or method (sta, naive) takes."""
    return "off" if method in OFF_POLICY_METHODS else "on"


def default_steps(env: str, preset: str) -> tuple[int, int]:
    """(off-policy, on-policy) env steps per agent: the preset's SAC and PPO run lengths."""
    from relayjax.agents import get_agent

    off = int(get_agent("sac").default_config(env, preset).total_steps)
    on = int(get_agent("ppo").default_config(env, preset).total_steps)
    return off, on


# A relay protocol for agents of a few hundred training steps (the tiny preset): they fall over
# within 60 to 90 steps on Hopper, so with L = 100 no stranger would have a single controllable
# state. Every state and every stranger is kept (see `relayjax.study`'s docstring).
TINY_PROTOCOL = Protocol(
    episodes=8,
    horizon=100,
    eta=0.5,
    states_per_episode=2,
    length=20,
    lengths=(5, 10, 20),
    thresholds=(10.0, 20.0, 30.0),
    keep_all_states=True,
)


def study_protocol(preset: str, force: str | None = None) -> tuple[Protocol, bool]:
    """The relay protocol and keep_bad_strangers: TINY_PROTOCOL for the tiny preset (every
    stranger kept), the paper's otherwise; `force` = 'tiny' / 'paper' picks one."""
    kind = force or ("tiny" if preset == "tiny" else "paper")
    if kind == "paper":
        return Protocol(), False
    return TINY_PROTOCOL, True


# A family's config overrides, (field, value) in the order given: a mapping frozen to be hashable.
Overrides = tuple[tuple[str, Any], ...]


def freeze_overrides(overrides: Mapping[str, Any] | Iterable[tuple[str, Any]]) -> Overrides:
    """`overrides` as an `Overrides` tuple, list values as tuples (as configs hold them)."""
    items = overrides.items() if isinstance(overrides, Mapping) else overrides
    return tuple((str(k), tuple(v) if isinstance(v, list) else v) for k, v in items)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """What one study is asked to do, built once (by the CLI, or by a caller) and checked when
    built. None means "the preset's default"; `resolved()` fills every one in.

    env, out: the environment and the study directory. preset: default / cpu / tiny, which
    also picks the relay protocol and the ordinary stage's episodes; preset_off_policy /
    preset_on_policy: a family's training preset instead (also 'paper'). seeds: agents per
    algorithm. algos: the populations (SAC is added, with a note, where missing).
    steps_off_policy / steps_on_policy: env steps per agent of each family.
    overrides_off / overrides_on: config fields set in every run of the family whose config
    has them (a mapping is taken too). protocol: 'tiny' / 'paper' (None: tiny with the tiny
    preset). naive_agents: N_a (None: every SAC stranger). budget_s: stop cleanly before
    this many seconds of wall time. bundle: the tar.gz to pack the study into at the end;
    bundle_limits: what its parts must keep within (none by default).
    max_batch, agents_per_call: relay evaluation's envs per device call and test agents per
    call. tsne: draw Figure 1. ordinary_episodes: the ordinary stage's episodes per agent (0
    skips it). train_only: 'off' / 'on', train that family's runs only. jobs: training runs
    side by side. eval_on_host: training evaluations on the host CPU. progress: progress
    bars. command: what study.md names as the command that ran."""

    env: str
    out: Path
    preset: str = "default"
    seeds: int = 5
    algos: tuple[str, ...] = ALGOS
    steps_off_policy: int | None = None
    steps_on_policy: int | None = None
    preset_off_policy: str | None = None
    preset_on_policy: str | None = None
    overrides_off: Overrides = ()
    overrides_on: Overrides = ()
    protocol: str | None = None
    naive_agents: int | None = None
    budget_s: float | None = None
    bundle: Path | None = None
    bundle_limits: BundleLimits = BundleLimits()
    max_batch: int = 8192
    agents_per_call: int | None = None
    tsne: bool = True
    ordinary_episodes: int | None = None
    train_only: str | None = None
    jobs: int = 1
    eval_on_host: bool = False
    progress: bool = True
    command: str | None = None

    def __post_init__(self) -> None:
        # the types a caller may hand in loosely, as the frozen ones
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        set_("out", Path(self.out))
        set_("bundle", Path(self.bundle) if self.bundle else None)
        set_("algos", tuple(self.algos))
        set_("overrides_off", freeze_overrides(self.overrides_off))
        set_("overrides_on", freeze_overrides(self.overrides_on))
        self._check()

    def _check(self) -> None:
        from relayjax.envs import ENV_NAMES

        if self.env not in ENV_NAMES:
            raise ValueError(f"unknown env {self.env!r}; choose one of {', '.join(ENV_NAMES)}")
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; choose one of {', '.join(PRESETS)}")
        family_presets(self.preset, self.preset_off_policy, self.preset_on_policy)
        bad = [a for a in self.algos if a not in ALGOS]
        if bad or not self.algos:
            raise ValueError(
                f"unknown algorithm(s) {bad or list(self.algos)}; choose from {', '.join(ALGOS)}"
            )
        at_least = {
            "--seeds": (self.seeds, 1),
            "--steps-off-policy": (self.steps_off_policy, 1),
            "--steps-on-policy": (self.steps_on_policy, 1),
            "--budget-s": (self.budget_s, 0),
            "--naive-agents": (self.naive_agents, 1),
            "--ordinary-episodes": (self.ordinary_episodes, 0),
            "--jobs": (self.jobs, 1),
        }
        for flag, (value, least) in at_least.items():
            if value is not None and value < least:
                raise ValueError(f"{flag} must be >= {least}, got {value}")
        if self.protocol not in (None, "tiny", "paper"):
            raise ValueError(f"unknown protocol {self.protocol!r}; choose tiny or paper")
        if self.train_only not in (None, *FAMILY_NAMES):
            raise ValueError(f"unknown --train-only family {self.train_only!r}; choose off or on")

    def resolved(self) -> StudyConfig:
        """This config with every default filled in: SAC among the algorithms, the family
        presets' run lengths, the protocol, the ordinary stage's episodes, the relay calls' test
        agents; the overrides checked against every algorithm of their family
        (`family_overrides`), so that a typo fails before any training."""
        algos = tuple(study_algos(self.algos))
        presets = self.presets
        checked = family_overrides(self.env, presets, algos, self.overrides)
        tiny = self.preset == "tiny"
        episodes = self.ordinary_episodes
        return dataclasses.replace(
            self,
            algos=algos,
            steps_off_policy=self.steps_off_policy or default_steps(self.env, presets["off"])[0],
            steps_on_policy=self.steps_on_policy or default_steps(self.env, presets["on"])[1],
            overrides_off=freeze_overrides(checked["off"]),
            overrides_on=freeze_overrides(checked["on"]),
            protocol=self.protocol or ("tiny" if tiny else "paper"),
            # Table 4's ordinary rows: E episodes per agent (0: the runs' own last evaluation)
            ordinary_episodes=(4 if tiny else 100) if episodes is None else episodes,
            # tiny: one test agent per relay call, so that adding the naive agent to the matrix
            # reuses the compiled relay program (shapes stay [1, chunk]) instead of compiling
            agents_per_call=self.agents_per_call or (1 if tiny else None),
            command=self.command or "relayjax.study.Study(...).run()",
        )

    def run_dir(self, method: str) -> Path:
        """The training run directory of `method` (sac, ..., sta, naive)."""
        return self.out / "runs" / method

    @property
    def matrix_dir(self) -> Path:
        """relay_matrix's output directory: state files, cached pairs, Table 1."""
        return self.out / "matrix"

    @property
    def presets(self) -> dict[str, str]:
        """The training preset per family ('off', 'on'); `preset` alone decides the rest (the
        protocol, the ordinary stage's episodes)."""
        return family_presets(self.preset, self.preset_off_policy, self.preset_on_policy)

    @property
    def steps(self) -> dict[str, int | None]:
        """Env steps per agent per family (None before `resolved()`: the preset's)."""
        return {"off": self.steps_off_policy, "on": self.steps_on_policy}

    @property
    def overrides(self) -> dict[str, dict[str, Any]]:
        return {"off": dict(self.overrides_off), "on": dict(self.overrides_on)}

    @property
    def relay_protocol(self) -> tuple[Protocol, bool]:
        """The relay protocol and keep_bad_strangers (`study_protocol`)."""
        return study_protocol(self.preset, self.protocol)

    @property
    def ordinary_steps(self) -> int | None:
        """Steps per ordinary episode: tiny agents play as many as their training's evaluations
        did; None: the env's own episode length."""
        return 200 if self.preset == "tiny" else None

    @property
    def checkpoint_minutes(self) -> float:
        """Minutes between a training run's periodic checkpoints. A budget stop checkpoints
        where it stops (`Clock.train_callback`), so these only bound what a kill loses: a
        quarter of a call."""
        return 5.0 if self.budget_s is None else min(5.0, max(0.5, self.budget_s / 240.0))

    @property
    def checkpoint_replay(self) -> str:
        """train's checkpoint_replay. With a bundle the replay buffers stay out of the
        checkpoints (they could not travel) and beside them on this machine ('local'): the next
        call on a machine still warm goes on with them."""
        return "local" if self.bundle else "auto"
