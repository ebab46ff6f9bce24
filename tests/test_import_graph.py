"""The packages import one way: streams and conftree at the bottom, engines beside them, sim_hw on streams,
rtc on top. Heavy or training-only libraries stay out of the real-time path."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = {"streams", "engines", "sim_hw", "rtc", "conftree"}

ALLOWED = {
    "conftree": set(),
    "streams": set(),
    "engines": {"conftree"},
    "sim_hw": {"streams", "conftree"},
    "rtc": {"streams", "engines", "conftree", "sim_hw"},
}
# Orchestration modules of rtc that may drive the simulator directly (everything else reaches it via streams).
RTC_MAY_IMPORT_SIM = ("rtc/demo", "rtc/datagen", "rtc/calibrate", "rtc/eval", "rtc/evaluate", "rtc/train_cli")
# Modules on the control computer's path never import these at all.
TRAINING_ONLY = {"torch", "onnx", "matplotlib", "hcipy"}


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(top-level module, imported at module level?) for every import in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    top_level = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found += [(n.split(".")[0], id(node) in top_level) for n in names]
    return found


def _modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_point_one_way(package):
    bad = []
    for path in _modules(package):
        rel = path.relative_to(ROOT).as_posix()
        for name, _ in _imports(path):
            if name in OURS and name != package and name not in ALLOWED[package]:
                bad.append(f"{rel} imports {name}")
            if package == "rtc" and name == "sim_hw" and not rel.startswith(RTC_MAY_IMPORT_SIM):
                bad.append(f"{rel} imports sim_hw (only orchestration modules may; use streams)")
    assert not bad, "\n".join(bad)


def test_runtime_path_never_imports_training_libraries_at_module_level():
    bad = []
    for package in ("streams", "engines", "rtc"):
        for path in _modules(package):
            rel = path.relative_to(ROOT).as_posix()
            if rel.startswith(("engines/training", "rtc/train_cli", "rtc/export_cli", "rtc/eval")):
                continue
            for name, module_level in _imports(path):
                if name in TRAINING_ONLY and module_level:
                    bad.append(f"{rel} imports {name} at module level")
    assert not bad, "\n".join(bad)
