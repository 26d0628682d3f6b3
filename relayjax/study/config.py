"""Presets, algorithm families and the relay protocol of the study."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from relayjax.analysis import ablations
from relayjax.relay import Protocol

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


# ablations.TINY_PROTOCOL, shortened for agents of a few hundred training steps: they fall
# over within 60 to 90 steps on Hopper, so with L = 100 no stranger would have a single
# controllable state. Every state and every stranger is kept (see the module docstring).
TINY_PROTOCOL = dataclasses.replace(
    ablations.TINY_PROTOCOL,
    horizon=100,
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
