"""Where a command writes: checked before the work starts, and OS errors as one line.

Every CLI calls `check_writable(out)` on its output location before it trains or plays anything,
so a read-only disk or an `--out` under a file is found in a second, not after an hour; and
turns an `OSError` met later (a disk that fills up) into `os_error_line(e)`, which names the path
and the cause, instead of a traceback.
"""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path


class OutputNotWritable(OSError):
    """The output location cannot be written (the message names it and says why)."""


def check_writable(path: str | os.PathLike) -> Path:
    """Raise `OutputNotWritable` unless the directory `path` exists and takes a new file, or can
    be made under its nearest existing ancestor. Creates nothing that stays (a probe file in
    the nearest existing directory, removed at once); returns `path`."""
    path = Path(path)
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        what = "is a file" if probe == path else f"is under {probe}, which is a file"
        raise OutputNotWritable(errno.ENOTDIR, f"{path}: not a directory ({what})")
    try:
        fd, name = tempfile.mkstemp(prefix=".write_probe_", dir=probe)
    except OSError as e:
        where = "" if probe == path else f" (its nearest existing folder {probe})"
        raise OutputNotWritable(
            e.errno, f"{path}: cannot write there{where}: {e.strerror or e}"
        ) from None
    os.close(fd)
    os.unlink(name)
    return path


def os_error_line(e: OSError) -> str:
    """An OSError as one line naming the path: `PATH: No space left on device`."""
    if isinstance(e, OutputNotWritable):
        return str(e.strerror)
    where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
    why = e.strerror or " ".join(str(e).split()) or type(e).__name__
    return f"{where}: {why}" if where else why
