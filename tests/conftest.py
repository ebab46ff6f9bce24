"""Fixtures shared by every test package."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture
def shm(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A fresh stream directory, exported as MILK_SHM_DIR (spawned children inherit it)."""
    d = tmp_path / "shm"
    d.mkdir()
    monkeypatch.setenv("MILK_SHM_DIR", str(d))
    return d
