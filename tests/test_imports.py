"""The package's import graph: no circles, and no module reaching into another's private names.

The graph is read from the source with `ast`, not by importing: an edge is every
`import relayjax.X` / `from relayjax(.X) import Y` of a module, at module level or inside a
function (a lazy import that closes a circle is still a circle). A package's `__init__` is not
added as an edge of its submodules: importing `relayjax.zoo.specs` runs `relayjax/zoo/__init__.py`
first, but that only matters where the `__init__` imports at module level, which its own edges
show.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = "relayjax"
ROOT = Path(__file__).resolve().parent.parent / PACKAGE


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def imports(name: str, path: Path, known: set[str]) -> list[tuple[str, list[str]]]:
    """(imported module, names taken from it) for every relayjax import in the module's source.
    `from relayjax.a import b` where `relayjax.a.b` is a module imports that module; a name read
    off an imported module (`relay._kernel`, the module bound by `from relayjax import relay`)
    counts as taken from it."""
    out: list[tuple[str, list[str]]] = []
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text(), str(path))
    bound: dict[str, str] = {}  # local name -> the relayjax module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == PACKAGE:
                    out.append((a.name, []))
                    if a.asname:
                        bound[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            if base.split(".")[0] != PACKAGE:
                continue
            names = []
            for a in node.names:
                if f"{base}.{a.name}" in known:
                    out.append((f"{base}.{a.name}", []))
                    bound[a.asname or a.name] = f"{base}.{a.name}"
                else:
                    names.append(a.name)
            if names:
                out.append((base, names))
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in bound
        ):
            out.append((bound[node.value.id], [node.attr]))
    return out


def is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def graph() -> tuple[dict[str, set[str]], list[str]]:
    """The import edges between relayjax's modules, and every `from relayjax.X import _private`."""
    mods = modules()
    edges: dict[str, set[str]] = {m: set() for m in mods}
    private: list[str] = []
    for name, path in mods.items():
        for target, names in imports(name, path, set(mods)):
            if target != name and target in mods:
                edges[name].add(target)
            private += [f"{name}: from {target} import {n}" for n in names if is_private(n)]
    return edges, private


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """One circle per strongly connected component of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_the_graph_sees_relayjax_imports():
    edges, _ = graph()
    gen = edges["relayjax.relay.generate"]
    assert "relayjax.envs" in gen  # `from relayjax.envs import ...`
    assert "relayjax.checkpoint" in gen  # `from relayjax import checkpoint`
    assert "relayjax.relay.kernels" in gen  # `from relayjax.relay import kernels`


def test_no_import_circles():
    assert cycles(graph()[0]) == []


def test_the_cycle_finder_finds_a_circle():
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(edges) == [["a", "b", "c"]]


def test_no_module_imports_another_modules_private_names():
    assert graph()[1] == []


def test_private_names_are_seen(tmp_path):
    src = tmp_path / "relayjax" / "m.py"
    src.parent.mkdir()
    src.write_text("from relayjax import relay\nfrom relayjax.envs import _x\nrelay._y()\n")
    known = {"relayjax.relay", "relayjax.envs"}
    got = imports("relayjax.m", src, known)
    assert ("relayjax.envs", ["_x"]) in got and ("relayjax.relay", ["_y"]) in got
