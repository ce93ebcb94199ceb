"""The benchmark scripts cannot break unseen: every bench/*.py imports, every ``batloc`` name it
imports (function-level imports included) exists, and ``bench/run_all.py``'s argument lists
(full and ``--quick``) are accepted by each script's parser. Nothing is benchmarked here: a
script's ``main`` is stopped right after it parses its arguments."""
from __future__ import annotations

import argparse
import ast
import importlib
import importlib.util
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
SCRIPTS = sorted(p for p in BENCH.glob("*.py"))


def _load(path: Path, monkeypatch):
    """Import a bench script as a module named after its file (siblings import each other so)."""
    monkeypatch.syspath_prepend(str(BENCH))
    name = path.stem
    if name in sys.modules and getattr(sys.modules[name], "__file__", None) == str(path):
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, name, mod)
    spec.loader.exec_module(mod)
    return mod


def test_there_are_bench_scripts():
    assert len(SCRIPTS) >= 10 and (BENCH / "run_all.py") in SCRIPTS


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.name)
def test_script_imports(path, monkeypatch):
    mod = _load(path, monkeypatch)
    if path.name != "_env.py":
        assert callable(getattr(mod, "main", None)), f"{path.name} has no main()"


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.name)
def test_batloc_names_it_imports_exist(path):
    missing = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "batloc":
            mod = importlib.import_module(node.module)
            for alias in node.names:
                if not hasattr(mod, alias.name):
                    try:  # a submodule imported by name
                        importlib.import_module(f"{node.module}.{alias.name}")
                    except ImportError:
                        missing.append(f"line {node.lineno}: {node.module}.{alias.name}")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "batloc":
                    importlib.import_module(alias.name)
    assert not missing, f"{path.name} imports names batloc no longer has: {missing}"


class _Parsed(Exception):
    pass


def _run_all_args():
    spec = importlib.util.spec_from_file_location("_bench_run_all", BENCH / "run_all.py")
    run_all = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_all)
    for name, (full, quick) in run_all.BENCHES.items():
        script = BENCH / run_all.SCRIPTS.get(name, f"bench_{name}.py")
        yield pytest.param(script, full, id=f"{name}-full")
        yield pytest.param(script, quick, id=f"{name}-quick")


@pytest.mark.parametrize("script, args", list(_run_all_args()))
def test_run_all_arguments_parse(script, args, monkeypatch):
    assert script.is_file(), f"run_all.py names {script.name}, which does not exist"
    if "ArgumentParser" not in script.read_text():
        assert args == [], f"{script.name} takes no arguments but run_all.py passes {args}"
        return
    mod = _load(script, monkeypatch)
    original = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, argv=None, namespace=None):
        raise _Parsed(original(self, argv, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    monkeypatch.setattr(sys, "argv", [str(script), *args])
    with pytest.raises(_Parsed):
        mod.main()
