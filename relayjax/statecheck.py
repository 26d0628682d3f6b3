"""Checks of state files where they are read: the npz opens, its fields are there, their
shapes agree, snapshot values are finite. Shared by both state-file formats (relayjax's own,
`relay.load_states`, and the neutral one, `relayjax.statefile`), so that every reader gives the
same one-line ValueError naming the file and the field.

Pure functions over numpy arrays; `where` is the file (or other source) named in errors.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np


def read_npz(path: str | os.PathLike, what: str = "state file") -> dict[str, np.ndarray]:
    """Every array of an .npz, read now (a damaged member fails here, not at first use).
    FileNotFoundError where there is no file; ValueError naming it where it is not an npz."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any decoding failure: a damaged or foreign file
        why = " ".join(str(e).split()) or type(e).__name__
        raise ValueError(f"{path}: not a {what}, damaged or not an .npz ({why})") from None


def read_meta(arrays: dict[str, np.ndarray], where: str, wanted: str) -> dict[str, Any]:
    """Pops and parses the 0-d JSON string `meta`; `wanted` says what it must hold."""
    if "meta" not in arrays:
        raise ValueError(f"{where}: missing field 'meta' ({wanted})")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: field 'meta' is not JSON ({e})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{where}: field 'meta' is {type(meta).__name__}; need a JSON object")
    return meta


def require(arrays: Mapping[str, Any], fields: Iterable[str], where: str) -> None:
    """Every field present, else an error naming the first missing one."""
    fields = tuple(fields)
    missing = [k for k in fields if k not in arrays]
    if missing:
        raise ValueError(f"{where}: missing field {missing[0]!r} (required: {', '.join(fields)})")


def same_rows(
    arrays: Mapping[str, np.ndarray], fields: Iterable[str], where: str, axis: int = 0
) -> int:
    """The common length of `fields` along `axis` (fields absent are skipped); an error naming
    the first field whose length differs from the first one's. Returns -1 where none present."""
    n, first = -1, None
    for name in fields:
        if name not in arrays:
            continue
        a = np.asarray(arrays[name])
        if a.ndim <= axis:
            raise ValueError(f"{where}: field {name!r} has shape {a.shape}; need an axis {axis}")
        if first is None:
            n, first = int(a.shape[axis]), name
        elif a.shape[axis] != n:
            raise ValueError(
                f"{where}: field {name!r} has {a.shape[axis]} rows, field {first!r} has {n}; "
                "every per-state field needs one row per state"
            )
    return n


def check_field(
    a: np.ndarray,
    name: str,
    where: str,
    shape: tuple[int, ...] | None = None,
    env_name: str | None = None,
) -> None:
    """A field of numbers, finite, and (with `shape`, the full [n, ...] shape) of that shape."""
    if shape is not None and a.shape != shape:
        of = f"env {env_name} needs" if env_name else "need"
        raise ValueError(f"{where}: field {name!r} has shape {a.shape}; {of} {shape}")
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_):
        raise ValueError(f"{where}: field {name!r} has dtype {a.dtype}; need numbers")
    if a.size == 0:
        return
    n = a.shape[0] if a.ndim else 1
    bad = ~np.isfinite(a.reshape(n, -1).astype(np.float64)).all(1)
    if bad.any():
        raise ValueError(
            f"{where}: field {name!r} has non-finite values in {int(bad.sum())} state(s), "
            f"the first state {int(np.argmax(bad))}"
        )
