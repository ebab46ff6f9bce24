"""Shape of the ``streams`` package: no import cycle between its modules (function-level imports included), and
no import of the project's other packages."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[2] / "streams"
OURS = {"rtc", "engines", "sim_hw", "conftree", "tests"}


def _imports(path: Path) -> tuple[set[str], set[str]]:
    """(modules of streams that ``path`` imports, top-level names of absolute imports), anywhere in the file."""
    inner, outer = set(), set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = node.module
            if base:
                inner.add(base.split(".")[0])
            else:
                inner.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            outer.add(node.module.split(".")[0])
            if node.module.startswith("streams."):
                inner.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            for a in node.names:
                outer.add(a.name.split(".")[0])
                if a.name.startswith("streams."):
                    inner.add(a.name.split(".")[1])
    return inner, outer


def _graph() -> dict[str, set[str]]:
    mods = {p.stem for p in PKG.glob("*.py") if p.stem != "__init__"}
    return {m: _imports(PKG / f"{m}.py")[0] & mods for m in mods}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (found := visit(n)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_import_cycle_inside_streams():
    assert _cycle(_graph()) is None, " -> ".join(_cycle(_graph()))


def test_the_cycle_finder_finds_one():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_streams_imports_none_of_our_other_packages():
    for p in PKG.glob("*.py"):
        assert not (_imports(p)[1] & OURS), p.name


@pytest.mark.parametrize("module", sorted(p.stem for p in PKG.glob("*.py") if p.stem != "__init__"))
def test_each_module_imports_first_in_a_fresh_interpreter(module):
    # the package __init__ runs first anyway; importing each module first catches an order that only works
    # because some other module happened to be imported before it
    code = f"import importlib, sys; importlib.import_module('streams.{module}'); print('ok')"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=PKG.parent)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr
