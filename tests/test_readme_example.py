"""The README's Python example runs as written (the first ```python block of README.md)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def readme_example() -> str:
    blocks = re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)
    assert blocks, f"{README}: no ```python block"
    return blocks[0]


def test_the_readme_example_runs(capsys):
    exec(compile(readme_example(), f"{README}:python", "exec"), {"__name__": "readme"})
    out = capsys.readouterr().out
    assert re.search(r"^\d+ relay starts: the STA agent fails from \d+%,$", out, flags=re.M), out
    assert "the stranger itself from" in out
