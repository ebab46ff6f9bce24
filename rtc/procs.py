"""Child processes of the ``rtc`` command line: a private stream directory, waiting for and stopping them.

Where it sits: under :mod:`rtc.demo.run` (the closed-loop cases), :mod:`rtc.demo.hil` (the replay check) and
:mod:`rtc.bench.operator_case` (the operator's tools through the daemon), which start ``rtc sim``, ``rtc run``
and ``rtc record`` as separate processes.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["python_rtc", "wait_for_file", "private_shm_dir", "stop_process"]


def python_rtc(*args: str) -> list[str]:
    """``rtc ARGS...`` run by this interpreter (the venv's, whatever PATH says)."""
    return [sys.executable, "-m", "rtc.cli", *args]


def wait_for_file(path: Path, proc: subprocess.Popen, timeout: float) -> None:
    """Wait until ``path`` exists; fail early when ``proc`` (the process that makes it) has exited."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args[3]} exited early with code {proc.returncode} (see its log)")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path.name} did not appear within {timeout:g} s")
        time.sleep(0.05)


def private_shm_dir(prefix: str) -> Path:
    """A fresh stream directory for one run, on tmpfs where there is one."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir="/dev/shm" if Path("/dev/shm").is_dir() else None))


def stop_process(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    """SIGTERM a process we started (it stops cleanly), SIGKILL it after ``timeout`` s; returns its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode
