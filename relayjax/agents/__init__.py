"""Agent registry: `get_agent(name)` lazily imports relayjax/agents/<name>.py, returns its AGENT."""

from __future__ import annotations

import importlib

from relayjax.agents.base import Agent

ALGOS = ("sac", "td3", "ppo", "sappo", "atla")


def get_agent(name: str) -> Agent:
    if name not in ALGOS:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGOS)}")
    try:
        module = importlib.import_module(f"relayjax.agents.{name}")
    except ModuleNotFoundError as e:
        if e.name == f"relayjax.agents.{name}":
            raise NotImplementedError(f"algorithm {name!r} is not available yet") from None
        raise
    return module.AGENT
