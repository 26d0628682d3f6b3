"""benchmarks/slim_wheels.py on made-up wheels: the listed members and their RECORD lines go,
every other member stays byte for byte, PyOpenGL's wheel goes, and a second run changes
nothing."""

from __future__ import annotations

import sys
import zipfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import slim_wheels  # noqa: E402

KEEP = {
    "mujoco/__init__.py": b"from mujoco._structs import *\n",
    "mujoco/libmujoco.so.3": bytes(range(256)) * 40,
    "mujoco/plugin/libelasticity.so": b"\x7fELF plugin",
}
DROP = {
    "mujoco/experimental/studio/web/client.wasm": b"\0asm" * 1000,
    "mujoco/_render_filament.cpython-312-x86_64-linux-gnu.so": b"\x7fELF filament",
}


def _wheel(path: Path, members: dict[str, bytes]) -> None:
    record = "".join(f"{n},sha256=x,{len(d)}\n" for n, d in members.items())
    record += "mujoco-3.17.0.dist-info/RECORD,,\n"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for n, d in members.items():
            z.writestr(n, d)
        z.writestr("mujoco-3.17.0.dist-info/RECORD", record)


def test_slimming_drops_the_listed_members_and_keeps_the_rest_exactly(tmp_path):
    whl = tmp_path / "mujoco-3.17.0-cp312-cp312-manylinux_2_28_x86_64.whl"
    _wheel(whl, {**KEEP, **DROP})
    _wheel(tmp_path / "PyOpenGL-4.0.0-py3-none-any.whl", {"OpenGL/__init__.py": b"x"})
    untouched = tmp_path / "brax-0.14.2-py3-none-any.whl"
    _wheel(untouched, {"brax/__init__.py": b"y"})
    before = untouched.read_bytes()

    assert slim_wheels.slim_dir(tmp_path, dry_run=True, log=lambda _: None) > 0
    assert len(list(tmp_path.glob("*.whl"))) == 3  # a dry run changes nothing

    assert slim_wheels.slim_dir(tmp_path, log=lambda _: None) > 0
    assert sorted(p.name for p in tmp_path.glob("*.whl")) == sorted([whl.name, untouched.name])
    assert untouched.read_bytes() == before
    with zipfile.ZipFile(whl) as z:
        names = set(z.namelist())
        assert names == {*KEEP, "mujoco-3.17.0.dist-info/RECORD"}
        assert all(z.read(n) == d for n, d in KEEP.items())
        record = z.read("mujoco-3.17.0.dist-info/RECORD").decode()
    assert all(n in record for n in KEEP) and not any(n in record for n in DROP)

    slimmed = whl.read_bytes()
    assert slim_wheels.slim_dir(tmp_path, log=lambda _: None) == 0
    assert whl.read_bytes() == slimmed


def test_an_empty_folder_says_where_wheels_come_from(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="gpu-wheels"):
        slim_wheels.slim_dir(tmp_path)
    assert slim_wheels.main(["--dir", str(tmp_path)]) == 2
    assert "no wheels in" in capsys.readouterr().err
