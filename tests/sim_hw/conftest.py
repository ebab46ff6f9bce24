"""Fixtures of the sim_hw tests: a private cache directory and one small bench per session."""

from __future__ import annotations

import pytest

from sim_hw import build_bench, load_sim_config


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    # Modal-basis caches go to a temporary directory, never to ~/.cache.
    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))


@pytest.fixture(scope="session")
def small_cfg():
    return load_sim_config("small")


@pytest.fixture(scope="session")
def small_bench(small_cfg, tmp_path_factory):
    import os

    os.environ.setdefault("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))
    return build_bench(small_cfg, seed=1)
