"""Fixtures of the daemon tests: a private MILK_SHM_DIR, unique names, a synthetic loop kit and its config.

Nothing here is autouse, so the other rtc test modules (demo, record) are unaffected.
"""

from __future__ import annotations

import itertools
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

_counter = itertools.count()


@pytest.fixture
def uid() -> str:
    """A unique prefix for stream and loop names."""
    return f"t{os.getpid()}x{next(_counter)}"


@pytest.fixture
def kit(tmp_path: Path):
    """Synthetic linear engine (P = 8, 6 modes) and M2C (5x5 actuators)."""
    from rtc.bench.synthetic import make_kit

    return make_kit(tmp_path / "kit", p=8, n_modes=6, n_act=5, seed=0)


@pytest.fixture
def ipc_dir():
    """A short private folder for ipc:// endpoints (socket paths are limited to ~107 characters)."""
    d = tempfile.mkdtemp(prefix="rtcz")
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def loop_config(tmp_path: Path, kit, uid: str, shm: Path, ipc_dir: str):
    """A factory writing a loop TOML for ``kit`` with unique stream names; returns (path, names)."""
    from rtc.bench.synthetic import write_config

    def make(**sections):
        names = {"cam": f"{uid}cam", "loop": f"{uid}aol", "dm": f"{uid}dm"}
        base = {
            "name": names["loop"],
            "input": {"stream": names["cam"], "trigger_timeout_s": 0.2, "open_timeout_s": 2.0},
            "dm": {"prefix": names["dm"]},
            "control": {"endpoint": f"ipc://{ipc_dir}/{uid}.ctl",
                        "telemetry_endpoint": f"ipc://{ipc_dir}/{uid}.tel", "telemetry_hz": 20.0},
            "realtime": {"gc_freeze": False},
        }
        for k, v in sections.items():
            if isinstance(v, dict):
                base.setdefault(k, {}).update(v)
            else:
                base[k] = v
        path = write_config(tmp_path / f"{uid}.toml", kit, **base)
        return path, names

    return make


@pytest.fixture
def camera(kit, loop_config):
    """Create the camera stream named by a config; returns a function making it (name -> Stream)."""
    from streams import Stream

    made = []

    def make(name: str):
        s = Stream.create(name, kit.frame_shape, np.float32)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()
