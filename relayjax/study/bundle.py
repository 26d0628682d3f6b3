"""Bundles: the study directory packed into tar.gz parts for a later call elsewhere.

Whatever carries a bundle between calls may limit it (a file size, a number of files, a total):
`BundleLimits`, given by the caller, none by default. A file larger than a part (a training
checkpoint) goes in pieces, a part each, joined again on unpacking."""

from __future__ import annotations

import dataclasses
import glob
import gzip
import hashlib
import io
import json
import os
import re
import tarfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from relayjax.train import BUFFERS_DIR, is_finished

BUNDLE_INDEX = ".relayjax-bundle.json"  # the last member of every part
# what a member's tar header and padding, the index and the parts' ends may add beyond the
# sizes measured before a member goes in (a 44 MiB bundle came out 10 kB over without it)
BUNDLE_CLOSE_SLACK = 64 << 10
# a file larger than a part travels in pieces, one part each: NAME.relayjax-piece-K-of-N
PIECE = re.compile(r"(.+)\.relayjax-piece-(\d+)-of-(\d+)")


@dataclasses.dataclass(frozen=True)
class BundleLimits:
    """What a bundle must keep within, in compressed bytes (None: no limit). part_bytes: a
    further part starts where the next member would take a part past it, and a member larger
    than it goes in pieces of a part each (gzip may hold back up to ~128 KiB and cannot shrink
    what is already compressed, so keep it some MiB under a hard limit). max_parts,
    total_bytes: the parts at most and their bytes in all; only the compile cache's entries
    are left out to keep within them, and a bundle past them with the study's own files is
    written with a warning."""

    part_bytes: int | None = None
    max_parts: int | None = None
    total_bytes: int | None = None

    def __post_init__(self) -> None:
        for name, value in dataclasses.asdict(self).items():
            if value is not None and value < 1:
                raise ValueError(f"bundle limit {name} must be >= 1 or None, got {value}")

    def part_over(self, nbytes: int) -> bool:
        return self.part_bytes is not None and nbytes > self.part_bytes

    def parts_over(self, parts: int) -> bool:
        return self.max_parts is not None and parts > self.max_parts

    def total_over(self, nbytes: int) -> bool:
        return self.total_bytes is not None and nbytes > self.total_bytes

    def text(self) -> str:
        """The limits on the whole bundle, in words."""
        words = [f"{self.max_parts} parts" if self.max_parts is not None else ""]
        words.append(f"{self.total_bytes / 2**20:.0f} MiB" if self.total_bytes is not None else "")
        return " and ".join(w for w in words if w) or "no limit"


def _latest_checkpoint(ckpt_dir: Path) -> Path | None:
    steps = [p for p in ckpt_dir.iterdir() if p.is_dir() and p.name.isdigit()]
    return max(steps, key=lambda p: int(p.name)) if steps else None


def bundle_members(out: Path, exclude: Sequence[Path] = ()) -> list[Path]:
    """Files of `out` that a later call needs: everything but TensorBoard logs, temporary files,
    the replay buffers kept beside checkpoints (train's BUFFERS_DIR: for this machine only),
    the checkpoints of finished runs and all but the latest checkpoint of unfinished ones."""
    skip = {p.resolve() for p in exclude}
    files: list[Path] = []
    for root, dirs, names in os.walk(out):
        r = Path(root)
        if r.name == "checkpoints" and (r.parent / "run.json").is_file():
            latest = None if is_finished(r.parent) else _latest_checkpoint(r)
            dirs[:] = [latest.name] if latest is not None else []
            continue
        dirs[:] = sorted(d for d in dirs if d not in ("tb", BUFFERS_DIR))
        for n in sorted(names):
            p = r / n
            if n.endswith(".tmp") or p.resolve() in skip or not p.is_file():
                continue
            files.append(p)
    return files


def bundle_part(path: Path, k: int) -> Path:
    """Part k of the bundle `path`: the path itself for k = 0, `NAME.K.tar.gz` after it."""
    if k == 0:
        return path
    name = path.name
    if name.endswith(".tar.gz"):
        return path.with_name(f"{name[: -len('.tar.gz')]}.{k}.tar.gz")
    return path.with_name(f"{name}.{k}")


def bundle_paths(args: Sequence[str]) -> list[Path]:
    """--from-bundle's arguments as paths, a glob among them expanded here: a quoted glob
    (`'bundle/walker2d*.tar.gz'`) reaches us unexpanded, and read as one missing file it would
    start the study afresh beside its bundle. A glob that matches nothing stays as it is, as in
    a shell (the first call of a loop, before any bundle exists)."""
    paths: list[Path] = []
    for a in args:
        hits = sorted(glob.glob(a)) if any(c in a for c in "*?[") else []
        paths += [Path(h) for h in hits] or [Path(a)]
    return paths


def bundle_head(paths: Sequence[Path]) -> Path:
    """Part 0 of the bundle whose parts `paths` name (a shell glob's expansion, such as
    `bundle/hopper*.tar.gz`, in any order); a lone path is returned as it is."""
    if len(paths) == 1:
        return paths[0]
    names = sorted({p.name for p in paths})
    heads = [p for p in paths if not re.fullmatch(r".+\.\d+\.tar\.gz", p.name)]
    if len({h.resolve() for h in heads}) != 1:
        raise ValueError(
            f"--from-bundle got {names}: give one bundle's part 0 (NAME.tar.gz), alone or with "
            "its parts NAME.1.tar.gz, ..."
        )
    head = heads[0]
    stem = head.name.removesuffix(".tar.gz")
    for p in paths:
        part = re.fullmatch(re.escape(stem) + r"\.\d+\.tar\.gz", p.name)
        beside = p.resolve().parent == head.resolve().parent
        if p.resolve() != head.resolve() and not (part and beside):
            raise ValueError(f"--from-bundle got {p}, which is not a part of the bundle {head}")
    return head


def _bundle_id(members: Sequence[Path]) -> str:
    h = hashlib.sha256()
    for f in members:
        st = f.stat()
        h.update(f"{f}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


class _PartWriter:
    """One part of a bundle: a tar inside a gzip stream whose compressed size is known as
    members go in (gzip and zlib hold back up to ~128 KiB), so the next member can go
    elsewhere."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.raw = open(tmp, "wb")  # noqa: SIM115 (closed in close())
        self.gz = gzip.GzipFile(fileobj=self.raw, mode="wb", compresslevel=6, mtime=0)
        self.tar = tarfile.open(fileobj=self.gz, mode="w")  # noqa: SIM115
        self.n = 0

    def size(self, exact: bool = False) -> int:
        """Compressed bytes written; `exact` flushes what gzip and zlib hold back first (up to
        ~128 KiB: without it the size runs behind) at a small cost in compression."""
        if exact:
            self.gz.flush()
        return self.raw.tell()

    def add(self, f: Path, arcname: str) -> None:
        self.tar.add(f, arcname=arcname, recursive=False)
        self.n += 1

    def add_bytes(self, data: bytes, arcname: str, mtime: float) -> None:
        info = tarfile.TarInfo(arcname)
        info.size, info.mtime = len(data), int(mtime)
        self.tar.addfile(info, io.BytesIO(data))
        self.n += 1

    def close(self, index: dict[str, Any]) -> None:
        data = json.dumps(index, sort_keys=True).encode()
        info = tarfile.TarInfo(BUNDLE_INDEX)
        info.size, info.mtime = len(data), int(time.time())
        self.tar.addfile(info, io.BytesIO(data))
        self.tar.close()
        self.gz.close()
        self.raw.close()


def _cache_last(members: list[Path], cache: Path | None) -> tuple[list[Path], list[Path]]:
    """`members` split into (the study's files, the compile cache's entries newest first)."""
    if cache is None:
        return members, []
    root = cache.resolve()
    entries: list[Path] = []
    rest: list[Path] = []
    for f in members:
        (entries if root in f.resolve().parents else rest).append(f)
    return rest, sorted(entries, key=lambda f: f.stat().st_mtime_ns, reverse=True)


def write_bundle(
    out: Path,
    path: Path,
    log: Callable[[str], None],
    part_bytes: int | None = None,
    total_bytes: int | None = None,
    max_parts: int | None = None,
    cache: Path | None = None,
) -> list[Path]:
    """Pack `bundle_members(out)` into the tar.gz `path`, going on in `bundle_part(path, k)`
    for k = 1, 2, ... whenever a part would pass `part_bytes` compressed (`BundleLimits`; None:
    one part); a file larger than a part goes in pieces, one part each. Each part ends with a
    `BUNDLE_INDEX` member, {id, part, last}, the same id in every part, so `unpack_bundle`
    takes exactly this bundle's parts. Parts are written to temporary names and renamed at the
    end, and the parts of an older, longer bundle at the same place are deleted. Returns the
    parts' paths.

    The entries of a JAX compile cache `cache` (`--compile-cache`) inside `out` go last,
    newest first, and only while the bundle stays within `total_bytes` and `max_parts`: a
    program missing from the cache only compiles again, while every other file is the study
    itself. The newest are the ones a next call most likely reads (the stage this call stopped
    in); the cache does not compress, so on a different card it is only weight."""
    limits = BundleLimits(part_bytes, max_parts, total_bytes)
    path.parent.mkdir(parents=True, exist_ok=True)
    old = _existing_parts(path)
    skip = [p.with_name(p.name + s) for p in [path, *old] for s in ("", ".tmp")]
    study_files, cached = _cache_last(bundle_members(out, exclude=skip), cache)
    parts, left_out = _pack(out, path, study_files, cached, limits)
    written = [bundle_part(path, k) for k in range(len(parts))]
    for w, dst in zip(parts, written, strict=True):
        os.replace(w.tmp, dst)
    for p in old[len(written) - 1 :]:
        p.unlink(missing_ok=True)
    _log_bundle(log, path, written, left_out, len(cached), limits)
    return written


def _pack(
    out: Path, path: Path, study_files: list[Path], cached: list[Path], limits: BundleLimits
) -> tuple[list[_PartWriter], list[Path]]:
    """Write the study's files, then the compile cache's entries while they keep within
    `limits`, into closed parts at temporary names; returns them and the entries left out."""
    bundle_id = _bundle_id(study_files + cached)
    parts = [_PartWriter(path.with_name(path.name + ".tmp"))]
    closed = 0  # compressed bytes of the parts closed so far
    left_out: list[Path] = []
    optional = set(cached)

    def no_room(size: int, new_part: bool) -> bool:
        # the exact size flushes gzip (a little compression lost): only where a total is set
        if limits.total_bytes is not None:
            total = closed + parts[-1].size(exact=True) + size + BUNDLE_CLOSE_SLACK
            if limits.total_over(total):
                return True
        return new_part and limits.parts_over(len(parts) + 1)

    def next_part() -> None:
        nonlocal closed
        parts[-1].close({"id": bundle_id, "part": len(parts) - 1, "last": False})
        closed += parts[-1].tmp.stat().st_size  # what it came to, the held-back bytes too
        nxt = bundle_part(path, len(parts))
        parts.append(_PartWriter(nxt.with_name(nxt.name + ".tmp")))

    for f in study_files + cached:
        size = f.stat().st_size
        new_part = parts[-1].n > 0 and limits.part_over(parts[-1].size() + size)
        if f in optional and no_room(size, new_part):
            left_out.append(f)
            continue
        arcname = str(f.relative_to(out))
        if limits.part_bytes is not None and size > _piece_bytes(limits.part_bytes):
            _add_in_pieces(f, arcname, limits.part_bytes, parts, next_part)
            continue
        if new_part:
            next_part()
        parts[-1].add(f, arcname)
    parts[-1].close({"id": bundle_id, "part": len(parts) - 1, "last": True})
    return parts, left_out


def _piece_bytes(part_bytes: int) -> int:
    """The bytes of a piece: a part less room for its tar headers, index and gzip's framing."""
    return max(1, part_bytes - min(BUNDLE_CLOSE_SLACK, part_bytes // 16))


def _add_in_pieces(
    f: Path, arcname: str, part_bytes: int, parts: list[_PartWriter], next_part: Callable
) -> None:
    """File `f`, larger than a part, as pieces of one part each (`PIECE` names them), so that
    no part passes `part_bytes` by more than gzip's framing: `_read_part` joins them."""
    piece = _piece_bytes(part_bytes)
    n = -(-f.stat().st_size // piece)
    mtime = f.stat().st_mtime
    with open(f, "rb") as src:
        for k in range(n):
            if parts[-1].n > 0:
                next_part()
            parts[-1].add_bytes(src.read(piece), f"{arcname}.relayjax-piece-{k}-of-{n}", mtime)


def _log_bundle(
    log: Callable[[str], None],
    path: Path,
    written: list[Path],
    left_out: list[Path],
    cached: int,
    limits: BundleLimits,
) -> None:
    sizes = [p.stat().st_size for p in written]
    names = ", ".join(p.name for p in written[1:])
    more = f" in {len(written)} parts (also {names})" if len(written) > 1 else ""
    log(f"bundle {path}: {sum(sizes) / 2**20:.1f} MiB{more}")
    if left_out:
        mib = sum(f.stat().st_size for f in left_out) / 2**20
        log(
            f"bundle: left out the {len(left_out)} oldest of the compile cache's "
            f"{cached} entries ({mib:.1f} MiB) to stay within {limits.text()}; "
            "their programs compile again where they are needed"
        )
    if limits.parts_over(len(written)) or limits.total_over(sum(sizes)):
        log(
            f"warning: the bundle is {sum(sizes) / 2**20:.1f} MiB in {len(written)} parts, "
            f"past its limits ({limits.text()}); fewer --seeds, or a budget that lets runs "
            f"finish within one call (their checkpoints are then left out), make it smaller"
        )


def _existing_parts(path: Path) -> list[Path]:
    """Parts 1, 2, ... found beside `path` (whichever bundle they belong to)."""
    found, k = [], 1
    while bundle_part(path, k).is_file():
        found.append(bundle_part(path, k))
        k += 1
    return found


def _read_part(path: Path, out: Path, root: Path) -> tuple[dict[str, Any] | None, int]:
    """Unpack one part into `out` (keeping files already there); returns its index (None for
    a bundle written before bundles had parts) and the files written."""
    index, n = None, 0
    with tarfile.open(path, "r:gz") as tar:
        for m in tar.getmembers():
            if m.name == BUNDLE_INDEX:
                src = tar.extractfile(m)
                assert src is not None
                index = json.loads(src.read())
                continue
            piece = PIECE.fullmatch(m.name)
            target = (out / (piece[1] if piece else m.name)).resolve()
            if root not in target.parents or not m.isfile():
                raise ValueError(f"{path}: member {m.name!r} is not a file inside the bundle root")
            if target.exists():
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            src = tar.extractfile(m)
            assert src is not None
            k, last = (int(piece[2]), int(piece[3]) - 1) if piece else (0, 0)
            tmp = target.with_name(target.name + ".tmp")
            if k > 0 and not tmp.is_file():
                raise ValueError(f"{path}: {m.name} comes without the pieces before it")
            with open(tmp, "ab" if k > 0 else "wb") as dst:
                dst.write(src.read())
            if k == last:  # the file is whole
                os.utime(tmp, (m.mtime, m.mtime))
                os.replace(tmp, target)
                n += 1
    return index, n


def unpack_bundle(path: Path, out: Path, log: Callable[[str], None]) -> int:
    """Unpack the bundle `path` and its further parts into `out`, keeping files already
    there; returns the files written. A missing or foreign part is an error naming it (copy
    every part a call returned)."""
    if not path.is_file():
        log(f"note: no bundle at {path} yet; starting from what {out} holds")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    root = out.resolve()
    index, n = _read_part(path, out, root)
    first_id = index["id"] if index is not None else None
    k = 0
    while index is not None and not index.get("last", True):
        k += 1
        part = bundle_part(path, k)
        if not part.is_file():
            raise FileNotFoundError(
                f"{path} is part 0 of a bundle of more parts, but {part} is missing; "
                "copy every part the call returned"
            )
        index, m = _read_part(part, out, root)
        if index is None or index.get("id") != first_id or index.get("part") != k:
            raise ValueError(
                f"{part} is not part {k} of the bundle {path} (another call's?); "
                "copy every part of one call"
            )
        n += m
    parts = f" ({k + 1} parts)" if k else ""
    log(f"unpacked {n} file(s) from {path}{parts} into {out}")
    return n
