"""No import cycles inside batloc, function-level imports included; no simulator in the core.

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


# The modules that may import the digital twin (batloc.sim): the fault campaigns, the CLI's
# ``simulate`` / ``demo`` (through ``cli._runner``) and the twin camera (``SimCamera``, lazily).
SIM_USERS = {"batloc.campaign", "batloc.cli._runner", "batloc.cli._simulate", "batloc.acquisition.devices"}
# Apps that reach the twin only through those (the service's camera choice, the CLI's commands).
APPS = ("batloc.cli", "batloc.service")


def _is_sim(m: str) -> bool:
    return m == "batloc.sim" or m.startswith("batloc.sim.")


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for w in graph[todo.pop()] - seen:
            seen.add(w)
            todo.append(w)
    return seen


def test_only_the_named_modules_import_the_simulator():
    g = import_graph()
    users = {m for m, deps in g.items() if not _is_sim(m) and any(_is_sim(d) for d in deps)}
    assert users <= SIM_USERS, sorted(users - SIM_USERS)


def test_no_simulator_in_the_core():
    """No stage, type, reader or result module reaches batloc.sim, directly or through others."""
    g = import_graph()
    core = [m for m in g if not _is_sim(m) and m not in SIM_USERS
            and not m.startswith(APPS)]
    assert "batloc.pipeline" in core and "batloc.transforms" in core
    bad = {m: sorted(d for d in reachable(g, m) if _is_sim(d)) for m in core}
    assert not {m: d for m, d in bad.items() if d}


def test_the_simulator_check_sees_an_import():
    g = {"batloc.pipeline": {"batloc.stage"}, "batloc.stage": {"batloc.sim._scene"}, "batloc.sim._scene": set()}
    assert reachable(g, "batloc.pipeline") == {"batloc.stage", "batloc.sim._scene"}
