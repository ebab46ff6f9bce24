"""The machine and software a benchmark ran on: one description, printed above every table and stored in its JSON.

Where it sits: under every ``rtc bench NAME``. Speed figures are only comparable on the same CPU, kernel and
library versions, and only with the load at the start known, so each benchmark states all of them the same way.
"""

from __future__ import annotations

import importlib
import os
import platform
from pathlib import Path

__all__ = ["describe", "header_lines"]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(module: str) -> str | None:
    try:
        mod = importlib.import_module(module)
    except ImportError:
        return None
    return str(getattr(mod, "__version__", getattr(mod, "VERSION", "?")))


def describe(*libraries: str) -> dict:
    """Host, CPU, kernel, load and the versions of python, numpy and ``libraries`` (None: not installed)."""
    import numpy as np

    return {
        "host": platform.node(),
        "cpu": _cpu_model(),
        "cpus": os.cpu_count(),
        "kernel": f"{platform.system()} {platform.release()}",
        "loadavg_1min": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
        "numpy": np.__version__,
        **{lib: _version(lib) for lib in libraries},
    }


def header_lines(info: dict) -> list[str]:
    """The two lines above a benchmark's table: machine, then versions."""
    soft = ", ".join(f"{k} {v if v is not None else 'not installed'}" for k, v in info.items()
                     if k not in ("host", "cpu", "cpus", "kernel", "loadavg_1min"))
    return [f"machine: {info['host']}, {info['cpu']}, {info['cpus']} CPUs, {info['kernel']}, "
            f"load avg {info['loadavg_1min']:.2f}", f"versions: {soft}"]
