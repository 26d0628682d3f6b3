"""Sharding the seed and state axes over every device with `jax.sharding` (no process pool).

Two axes are independent work and are split over devices:

- training: the leading **seed** axis of a population (`relayjax.train`, `--seeds N`). The
  population state is placed with `NamedSharding(Mesh(devices, ("seed",)), P("seed"))`, and the
  jitted init / chunk programs follow that placement, so each device trains N / D of the agents
  (D = number of devices). The rule: N must be a multiple of D; otherwise the run stays on one
  device and says so once (`seed_sharding`).
- relay evaluation: the **state** (row) axis of each relay chunk (`relayjax.relay`). A chunk of
  [P agents, B states] is padded to B' = a multiple of D rows (the padded rows are dropped, as
  for the last chunk) and run as one jitted program in which each device steps [P, B' / D] envs
  (`jax.shard_map` over the state axis; the physics of one env never talks to another's, so
  the program has no communication at all). Any number of states works.

With one device nothing changes: `state_mesh` returns None and callers take the plain path.

On a CPU, jax shows one device, and an MJX program runs on one core. `use_cpu_cores` (the
relay_matrix and quickstart CLIs' `--cpu-devices`) makes it one device per core, so that the
state axis splits over the cores as it would over GPUs.

Several hosts
-------------
Run the same command on every host, after

    import jax
    jax.distributed.initialize()   # coordinator address, process count and id from the
                                   # cluster's environment (SLURM, TPU pods, ...) or as arguments

`jax.devices()` then lists the devices of *all* hosts, and the meshes built here span them: the
seed axis is split over all D devices of all hosts (N must be a multiple of the total D), and so
is each relay chunk's state axis. Host-side code runs on every host alike: every host computes the
same inputs from the same seeds and files, so no data is sent by hand, and relay results are
read back through `to_host`, which gathers the other hosts' shards (`process_allgather`) when an
array is not fully addressable. Not done yet: the training loop's read-backs (metrics, the
evaluation, exported policies) still assume every shard is local, so multi-host *training*
needs that gather too; and nothing of this has been run on a real cluster yet.
"""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec, SingleDeviceSharding

from relayjax import xla_cpu

SEED_AXIS = "seed"
STATE_AXIS = "state"


def use_cpu_cores(count: int | None = None) -> bool:
    """Make jax's CPU platform `count` devices (default: one per core of this machine).

    XLA runs each device's share of a sharded program on its own thread, where one CPU device
    runs an MJX program on one core. With a device per core, the programs that split over
    devices (relay chunks' states, the generation's episodes, a population's seeds) use every
    core: relay evaluation ran 2.1x faster on a 2-core CPU (2026-12-17). Only the CPU platform
    changes; on a GPU `jax.devices()` is still the GPUs. Must run before jax starts its backends
    (before any jax operation); after that it changes nothing. Returns whether it was applied.
    """
    count = xla_cpu.cores() if count is None else int(count)
    if count < 1:
        raise ValueError(f"CPU device count {count}; allowed: an int >= 1")
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:  # backends already started: the device count is fixed
        return False
    xla_cpu.widen_pool(count)  # else `count` devices' Choleskys can deadlock jaxlib 0.10's pool
    return True


def cpu_devices_argument(parser: Any) -> None:
    """Add `--cpu-devices N` (`use_cpu_cores`) to a CLI's parser or argument group."""
    parser.add_argument(
        "--cpu-devices",
        type=int,
        default=None,
        metavar="N",
        help="on a CPU, split it into N jax devices so that relay evaluation runs on N cores "
        "(default: one per core; 1: a single device); no effect on a GPU",
    )


def mesh(axis_name: str, devices: Sequence[Any] | None = None) -> Mesh:
    """A 1-D mesh named `axis_name` over `devices` (default: `jax.devices()`, every host's)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("mesh: no devices given")
    return Mesh(np.asarray(devs), (axis_name,))


def leading_axis_sharding(m: Mesh, ndim_before: int = 0) -> NamedSharding:
    """Arrays split over the mesh's one axis along their dimension `ndim_before` (default: the
    leading one); every other dimension whole on each device."""
    (axis,) = m.axis_names
    return NamedSharding(m, PartitionSpec(*([None] * ndim_before), axis))


def divides(size: int, num_devices: int) -> bool:
    """Whether an axis of `size` splits evenly over `num_devices`."""
    return num_devices >= 1 and size % num_devices == 0


def padded_size(size: int, num_devices: int) -> int:
    """The smallest multiple of `num_devices` that is >= size (size itself on one device)."""
    return max(num_devices, math.ceil(size / num_devices) * num_devices) if size else 0


def check_divides(size: int, num_devices: int, what: str) -> None:
    """Raise a one-line ValueError naming both sizes unless `size` splits over the devices."""
    if not divides(size, num_devices):
        raise ValueError(
            f"{what} = {size} does not split over {num_devices} devices; use a multiple of "
            f"{num_devices}"
        )


def shard_leading(tree: Any, sharding: Any) -> Any:
    """`jax.device_put` every leaf of `tree` with `sharding` (its leading axis split); raises a
    ValueError naming the sizes when a leaf's leading axis does not split over the devices."""
    if isinstance(sharding, NamedSharding):
        n = sharding.mesh.size
        for leaf in jax.tree.leaves(tree):
            shape = np.shape(leaf)
            check_divides(shape[0] if shape else 1, n, "leading axis")
    return jax.device_put(tree, sharding)


@functools.cache
def _note_once(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def seed_sharding(seeds: int, devices: Sequence[Any] | None = None, quiet: bool = False) -> Any:
    """Where a population of `seeds` agents lives: the seed axis split over all devices when
    there are several and they divide `seeds`, else the first device (an explicit
    SingleDeviceSharding, so the state is always committed to it). The fallback on several
    devices prints a note once (per seeds / device count), unless `quiet`."""
    devs = list(jax.devices() if devices is None else devices)
    if len(devs) > 1:
        if divides(seeds, len(devs)):
            return leading_axis_sharding(mesh(SEED_AXIS, devs))
        if not quiet:
            _note_once(
                f"note: --seeds {seeds} does not split over the {len(devs)} devices, so training "
                f"runs on one device; use a multiple of {len(devs)} seeds to use them all"
            )
    return SingleDeviceSharding(devs[0])


def is_sharded(sharding: Any) -> bool:
    """Whether `sharding` (from `seed_sharding`) spreads over more than one device."""
    return len(sharding.device_set) > 1


def state_mesh(devices: Sequence[Any] | None = None) -> Mesh | None:
    """The mesh over which relay chunks split their state axis, or None on one device (the
    plain, unsharded path: no extra copies)."""
    devs = list(jax.devices() if devices is None else devices)
    return mesh(STATE_AXIS, devs) if len(devs) > 1 else None


def num_devices(m: Mesh | None) -> int:
    """Devices of a mesh from `state_mesh` (1 for None: the unsharded path)."""
    return 1 if m is None else int(m.size)


def to_host(x: Any) -> np.ndarray:
    """A (possibly sharded) array as one numpy array on this host; shards held by other hosts
    (multi-host) are gathered first."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)
