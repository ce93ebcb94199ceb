"""No import cycles inside batloc, function-level imports included.

The one allowed exception: :class:`batloc.types.ViewSet` and ``CaptureSet`` load their files
through the readers in :mod:`batloc.io`, which import the types; the types import the readers
lazily, inside ``load`` (so ``import batloc.types`` never needs :mod:`batloc.io`).
"""
from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
ALLOWED = {("batloc.types", "batloc.io._clouds"), ("batloc.types", "batloc.io._folders")}


def _modules() -> dict[str, tuple[Path, bool]]:
    out = {}
    for p in (SRC / "batloc").rglob("*.py"):
        parts = list(p.relative_to(SRC).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (p, is_pkg)
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the batloc modules it imports anywhere in its body (``from . import x`` -> ``pkg.x``)."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, (path, is_pkg) in mods.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                pkg = m.split(".") if is_pkg else m.split(".")[:-1]
                base = pkg[:len(pkg) - node.level + 1] if node.level else []
                target = ".".join(base + ([node.module] if node.module else []))
                names = [target] + [f"{target}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            graph[m].update(n for n in names if n in mods and n != m and (m, n) not in ALLOWED)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a list of modules (first == last), or None."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    path: list[str] = []

    def visit(v):
        state[v] = 1
        path.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state and (c := visit(w)):
                return c
        path.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state and (c := visit(v)):
            return c
    return None


def test_the_checker_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_graph_sees_relative_imports():
    g = import_graph()
    assert "batloc.registration._certify" in g["batloc.registration.teaser"]
    assert "batloc.types" in g["batloc.io._clouds"]


def test_no_import_cycles():
    assert find_cycle(import_graph()) is None
