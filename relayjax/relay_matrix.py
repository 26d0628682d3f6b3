"""The relay failure-rate matrix of saved agents of one env (the paper's Table 1), as a CLI and
a Python API:

    python -m relayjax.relay_matrix runs/hopper/sac runs/hopper/td3 --out results/hopper

The matrix lives in `relayjax.relay.matrix` (its docstring: what a cell is, the output files,
the caches and resuming), its pieces in `relayjax.relay.matrix_*`; this module is the command's
entry point and keeps the matrix's API under the one name callers import.
"""

import sys

from relayjax.relay.matrix import PairJob, StackLayout, pending_jobs, relay_matrix, stack_layout
from relayjax.relay.matrix_agents import (
    DEFAULT_GROUP_BY,
    Agent,
    group_sort_key,
    load_agents,
    parse_group_by,
)
from relayjax.relay.matrix_cache import (
    PAIRS_FORMAT,
    load_pair,
    pair_path,
    save_pair,
    set_aside,
    shipped_states_path,
    states_file_name,
    states_path,
)
from relayjax.relay.matrix_cli import (
    PROTOCOL_FLAGS,
    add_protocol_arguments,
    build_parser,
    load_protocol,
    main,
    protocol_base,
    protocol_from_args,
)
from relayjax.relay.matrix_outputs import MatrixResult, aggregate, pair_metrics, plot_heatmap
from relayjax.relay.matrix_states import ensure_states

__all__ = [
    "DEFAULT_GROUP_BY",
    "PAIRS_FORMAT",
    "PROTOCOL_FLAGS",
    "Agent",
    "MatrixResult",
    "PairJob",
    "StackLayout",
    "add_protocol_arguments",
    "aggregate",
    "build_parser",
    "ensure_states",
    "group_sort_key",
    "load_agents",
    "load_pair",
    "load_protocol",
    "main",
    "pair_metrics",
    "pair_path",
    "pending_jobs",
    "parse_group_by",
    "plot_heatmap",
    "protocol_base",
    "protocol_from_args",
    "relay_matrix",
    "save_pair",
    "set_aside",
    "shipped_states_path",
    "stack_layout",
    "states_file_name",
    "states_path",
]

if __name__ == "__main__":
    sys.exit(main())
