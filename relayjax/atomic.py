"""Writing a file so that a killed job leaves either the old file or the new one, never half."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def savez(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> Path:
    """`np.savez(path, **arrays)` through a temporary file beside `path` and a rename; returns
    `path`. The name is kept as given: np.savez would append ".npz" to a name without it."""
    path = Path(path)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)
    return path
