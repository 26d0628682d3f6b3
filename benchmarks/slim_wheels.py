"""Make the wheels that travel to a GPU sandbox smaller, in place.

    python benchmarks/slim_wheels.py            # .whl/, as ../shared/tools/gpu-wheels fills it
    python benchmarks/slim_wheels.py --dry-run  # only say what would go

Every device call carries the working tree and its wheels within one size limit (64 MiB),
and the study's bundles need most of it. Of the 37 MiB of wheels that mujoco, mujoco-mjx and
brax need there, 26 MiB are parts that training and relay evaluation never import:
mujoco's `experimental/` studio and viewers (a web client included), its Filament renderer,
mujoco-mjx's `test_data/` meshes, and PyOpenGL (imported only when rendering through OpenGL).
This removes them from the wheels, with their lines in each wheel's RECORD, and leaves every
other member byte for byte as it was, so `pip install --no-deps --target ...` installs the
rest as before. Run it again after new wheels are downloaded; on slimmed wheels it does nothing.

Checked on 2026-12-22 with the CPU (cp311) wheels of mujoco and mujoco-mjx 3.17.0, slimmed
and installed with `pip --target`: relayjax's training, relay, STA, naive and study modules
import from them, three jitted Hopper steps give the same reward as with the full install, and
no removed module is imported. tests/test_slim_wheels.py pins the slimming itself on made-up
wheels. A device call that still imports something removed fails at once with an ImportError
naming it.
"""

from __future__ import annotations

import argparse
import os
import sys
import zipfile
from pathlib import Path

# members (by path prefix inside the wheel) that no import of training or evaluation reaches
DROP_MEMBERS = (
    "mujoco/experimental/",
    "mujoco/_render_filament",
    "mujoco/mjx/test_data/",
)
# whole wheels (by distribution name, as in the file name) that nothing imports there
DROP_WHEELS = ("pyopengl",)


def dropped(name: str) -> bool:
    return name.startswith(DROP_MEMBERS)


def wheel_name(path: Path) -> str:
    """The distribution name of a wheel file, normalised (`PyOpenGL-...` -> 'pyopengl')."""
    return path.name.split("-", 1)[0].lower().replace("_", "-").replace(".", "-")


def slim_wheel(src: Path, dst: Path) -> tuple[int, int]:
    """Copy the wheel `src` to `dst` without the DROP_MEMBERS members or their RECORD lines.
    Returns (members dropped, members kept)."""
    n_drop = n_keep = 0
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            if dropped(info.filename):
                n_drop += 1
                continue
            data = zin.read(info)
            if info.filename.endswith(".dist-info/RECORD"):
                lines = data.decode().splitlines(keepends=True)
                data = "".join(ln for ln in lines if not dropped(ln.split(",", 1)[0])).encode()
            zout.writestr(info, data, compress_type=info.compress_type)
            n_keep += 1
    return n_drop, n_keep


def slim_dir(folder: Path, dry_run: bool = False, log=print) -> int:
    """Slim every wheel in `folder` in place; returns the bytes saved (or that would be)."""
    wheels = sorted(folder.glob("*.whl"))
    if not wheels:
        raise FileNotFoundError(f"no wheels in {folder}; run ../shared/tools/gpu-wheels first")
    saved = 0
    for w in wheels:
        before = w.stat().st_size
        if wheel_name(w) in DROP_WHEELS:
            log(f"{w.name}: removed ({before / 2**20:.1f} MiB)")
            saved += before
            if not dry_run:
                w.unlink()
            continue
        with zipfile.ZipFile(w) as z:
            drop = [i for i in z.infolist() if dropped(i.filename)]
        if not drop:
            continue
        if dry_run:
            gone = sum(i.compress_size for i in drop)
            log(f"{w.name}: {len(drop)} members would go ({gone / 2**20:.1f} MiB)")
            saved += gone
            continue
        tmp = w.with_name(w.name + ".tmp")
        n_drop, _ = slim_wheel(w, tmp)
        os.replace(tmp, w)
        after = w.stat().st_size
        log(f"{w.name}: {n_drop} members dropped, {before / 2**20:.1f} -> {after / 2**20:.1f} MiB")
        saved += before - after
    left = sum(w.stat().st_size for w in folder.glob("*.whl")) - (saved if dry_run else 0)
    verb = "would be saved" if dry_run else "saved"
    log(f"{folder}: {saved / 2**20:.1f} MiB {verb}, {left / 2**20:.1f} MiB left")
    return saved


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dir", default=".whl", help="the folder of wheels (default .whl)")
    p.add_argument("--dry-run", action="store_true", help="say what would go; change nothing")
    args = p.parse_args(argv)
    try:
        slim_dir(Path(args.dir), args.dry_run)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
