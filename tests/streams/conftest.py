"""Fixtures for the streams tests: a private MILK_SHM_DIR per test, and unique stream names."""

from __future__ import annotations

import itertools
import os
import shutil
from pathlib import Path

import pytest

# files written by the ImageStreamIO C library (copied from the project's shared reference material: README.md)
REFERENCE_DIR = Path(__file__).resolve().parent / "isio_reference"
_counter = itertools.count()


@pytest.fixture
def name() -> str:
    """A unique stream name."""
    return f"t{os.getpid()}_{next(_counter)}"


@pytest.fixture
def reference(shm: Path) -> Path:
    """The ImageStreamIO reference files, copied (writable) into the test's stream directory."""
    if not REFERENCE_DIR.is_dir():
        pytest.skip(f"reference files not found at {REFERENCE_DIR}")
    for f in REFERENCE_DIR.glob("*.im.shm"):
        dst = shm / f.name
        shutil.copyfile(f, dst)
        dst.chmod(0o644)
    return shm
