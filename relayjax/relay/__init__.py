"""Relay evaluation (paper sec. 2): a stranger agent's controllable states, its own reference
replay of them, and test agents that take over from them.

The package's modules, one concept each:

  protocol        `Protocol` (the paper's numbers, steps 1-5 and what failure is), the cache
                  digests, `file_sha256`, CACHE_VERSION
  results         `RelayResult`, the outcomes of L-step runs from given states
  shapes          what fits an env: its snapshots' shapes, a policy's sizes
  states          `StateSet` and its state file (`save_states` / `load_states`, the format)
  kernels         the jitted relay program, its layouts on several devices, compiles ahead
  evaluate        the host loop over chunks of states (`iter_relay_chunks`), `relay_evaluate`
  generate        controllable states: the strangers' episodes from d0 (the d0 and generation
                  programs), `sample_states`, `reference_replay`, `controllable_states`
  matrix          the failure-rate matrix (Table 1), with matrix_agents, matrix_cache,
                  matrix_states, matrix_outputs and matrix_cli (`python -m relayjax.relay_matrix`)

The names below are the package's API (`from relayjax import relay; relay.load_states(...)`); the
jitted programs are reached in their modules (`relay.kernels.relay_kernel`,
`relay.generate.generate_kernel`), where the host loops look them up at call time.
"""

from relayjax.relay.evaluate import group_by_arch, iter_relay_chunks, relay_evaluate
from relayjax.relay.generate import (
    controllable_states,
    episode_keys,
    reference_replay,
    sample_states,
    stamp_provenance,
    stranger_key,
)
from relayjax.relay.kernels import precompile_relay
from relayjax.relay.protocol import CACHE_VERSION, Protocol, file_sha256
from relayjax.relay.results import RelayResult
from relayjax.relay.shapes import check_states, env_obs_size, snapshot_shapes
from relayjax.relay.states import SNAP_PREFIX, STATES_FORMAT, StateSet, load_states, save_states

__all__ = [
    "CACHE_VERSION",
    "SNAP_PREFIX",
    "STATES_FORMAT",
    "Protocol",
    "RelayResult",
    "StateSet",
    "check_states",
    "controllable_states",
    "env_obs_size",
    "episode_keys",
    "file_sha256",
    "group_by_arch",
    "iter_relay_chunks",
    "load_states",
    "precompile_relay",
    "reference_replay",
    "relay_evaluate",
    "sample_states",
    "save_states",
    "snapshot_shapes",
    "stamp_provenance",
    "stranger_key",
]
