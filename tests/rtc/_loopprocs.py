"""The simulator, the daemon and the recorder as separate processes in one private stream directory, for the
shipped-config and restart tests: start, kill, stop, and watch streams and the control socket.

Every process's output goes to a log file in the test's folder; :meth:`LoopProcs.logs` puts their tails into
assertion messages.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


class LoopProcs:
    """Processes of one closed loop: ``rtc sim``, ``rtc run`` and ``rtc record``, talking through streams in
    ``shm`` and a control socket in ``ipc_dir``."""

    def __init__(self, shm: Path, ipc_dir: str, logdir: Path, tag: str = "p") -> None:
        self.shm, self.logdir = Path(shm), Path(logdir)
        self.endpoint = f"ipc://{ipc_dir}/{tag}.ctl"
        self.env = {**os.environ, "MILK_SHM_DIR": str(shm), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                    "RTC_LOG_LEVEL": "INFO"}
        self.procs: dict[str, subprocess.Popen] = {}
        self.history: list[tuple[str, int, int | None]] = []  # (role, pid, exit code when it ended)
        self._n = 0

    # ------------------------------------------------------------------ processes
    def start(self, role: str, *args: str) -> subprocess.Popen:
        """Start ``rtc ARGS...`` under the name ``role`` (sim, daemon, recorder); its log is role-N.log."""
        self._n += 1
        log = open(self.logdir / f"{self._n:02d}-{role}.log", "w")
        p = subprocess.Popen([sys.executable, "-m", "rtc.cli", *args], cwd=ROOT, env=self.env, stdout=log,
                             stderr=subprocess.STDOUT)
        log.close()
        self.procs[role] = p
        return p

    def start_sim(self, *extra: str, sim: str = "small", modulated: bool = False, seed: int = 1):
        return self.start("sim", "sim", sim, "--clock", "lockstep", "--seed", str(seed), "--wait-reader", "60",
                          "--modulated" if modulated else "--unmodulated", *extra)

    def start_daemon(self, config: Path | str, *sets: str):
        args = ["run", str(config), "--endpoint", self.endpoint, "--telemetry", ""]
        for s in sets:
            args += ["--set", s]
        return self.start("daemon", *args)

    def start_recorder(self, out: Path, *streams: str):
        return self.start("recorder", "record", *(streams or ("camwfs", "aol0_modeval", "dm00disp01")),
                          "--out", str(out), "--open-timeout", "60", "--quiet")

    def kill(self, role: str) -> None:
        """SIGKILL a process (no clean-up of any kind: leftover files, semaphores, write flags stay)."""
        p = self.procs.pop(role)
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        self.history.append((role, p.pid, None))

    def stop(self, role: str, timeout: float = 30.0) -> int:
        """SIGTERM a process and return its exit code (SIGKILL and -9 after ``timeout``)."""
        from rtc.procs import stop_process

        p = self.procs.pop(role)
        code = stop_process(p, timeout)
        self.history.append((role, p.pid, code))
        return code

    def stop_all(self) -> dict[str, int]:
        """Stop every running process (recorder first, daemon, sim); their exit codes."""
        return {r: self.stop(r) for r in ("recorder", "daemon", "sim") if r in self.procs}

    def dead(self) -> dict[str, int]:
        """Processes that ended on their own (role -> exit code)."""
        return {r: p.returncode for r, p in self.procs.items() if p.poll() is not None}

    def logs(self, lines: int = 15) -> str:
        out = []
        for f in sorted(self.logdir.glob("*.log")):
            tail = f.read_text(errors="replace").splitlines()[-lines:]
            out.append(f"--- {f.name}\n" + "\n".join(tail))
        return "\n".join(out)

    # ------------------------------------------------------------------ streams and control
    def cnt0(self, name: str) -> int:
        """The stream's cnt0 now (-1 when it does not exist or cannot be opened)."""
        from streams import Stream, StreamError

        try:
            s = Stream.open(name)
        except StreamError:
            return -1
        try:
            return int(s.cnt0)
        finally:
            s.close()

    def keywords(self, name: str) -> dict:
        from streams import Stream, StreamError

        try:
            s = Stream.open(name)
        except StreamError:
            return {}
        try:
            return dict(s.keywords)
        finally:
            s.close()

    def array(self, name: str) -> np.ndarray | None:
        from streams import Stream, StreamError

        try:
            s = Stream.open(name)
        except StreamError:
            return None
        try:
            return np.array(s.array)
        finally:
            s.close()

    def advancing(self, names: tuple[str, ...], n: int, timeout: float) -> dict[str, int]:
        """Wait until every stream's cnt0 moved by at least ``n``; returns how far each moved (short on timeout).

        Fails early (returns) when a process ended on its own.
        """
        start = {k: self.cnt0(k) for k in names}
        moved = dict.fromkeys(names, 0)
        end = time.monotonic() + timeout
        while time.monotonic() < end and not self.dead():
            for k in names:
                c = self.cnt0(k)
                if start[k] < 0:
                    start[k] = c  # appeared meanwhile: count from here
                moved[k] = c - start[k] if c >= 0 and start[k] >= 0 else 0
                if c < start[k]:  # re-created from scratch: count from its new start
                    start[k], moved[k] = c, 0
            if all(v >= n for v in moved.values()):
                break
            time.sleep(0.05)
        return moved

    def request(self, msg: dict, timeout: float = 10.0) -> dict:
        from rtc.client import request

        return request(self.endpoint, msg, timeout=timeout)

    def wait_daemon(self, timeout: float = 60.0) -> dict:
        """The daemon's status once it answers (TimeoutError otherwise)."""
        end = time.monotonic() + timeout
        while True:
            if "daemon" in self.dead():
                raise AssertionError(f"the daemon exited with {self.dead()['daemon']}\n{self.logs()}")
            try:
                reply = self.request({"cmd": "status"}, timeout=2.0)
            except TimeoutError:
                reply = None
            if reply is not None and reply.get("ok", True) and "loop" in reply:
                return reply
            if time.monotonic() > end:
                raise TimeoutError(f"the daemon did not answer 'status' ({reply})\n{self.logs()}")
            time.sleep(0.1)

    def residual_nm(self, samples: int = 6, spacing_s: float = 0.05) -> float:
        """Median over a few readings of the simulator's true residual (simtruth keyword ``resid_rms_nm``)."""
        vals = []
        for _ in range(samples):
            v = self.keywords("simtruth").get("resid_rms_nm")
            if v is not None:
                vals.append(float(v))
            time.sleep(spacing_s)
        return float(np.median(vals)) if vals else float("nan")

    def command(self, msg: dict, settle: int, timeout: float = 60.0) -> dict:
        """Send a control command, then wait ``settle`` camera frames; returns the daemon's status after."""
        reply = self.request(msg)
        assert reply.get("ok", True) is not False, f"{msg} -> {reply}"
        moved = self.advancing(("camwfs",), settle, timeout)
        assert moved["camwfs"] >= settle, f"camera moved {moved} after {msg}\n{self.logs()}"
        return self.request({"cmd": "status"})

    def open_and_closed_residual(self, open_frames: int = 40, closed_frames: int = 300) -> tuple[float, float, dict]:
        """Open the loop with a flat DM and measure the true residual, then close it and measure again.

        Returns (open nm, closed nm, the daemon's status with the loop closed).
        """
        self.command({"cmd": "loop", "state": "off"}, 1)
        self.command({"cmd": "zero"}, open_frames)
        open_nm = self.residual_nm()
        status = self.command({"cmd": "loop", "state": "on"}, closed_frames)
        return open_nm, self.residual_nm(), status


def recorded_frames(session: Path) -> dict[str, int]:
    """Frames written per stream in a session's manifest (empty when there is none)."""
    path = Path(session) / "manifest.json"
    if not path.exists():
        return {}
    d = json.loads(path.read_text())
    return {name: int(s.get("frames_written", 0)) for name, s in d.get("streams", {}).items()}
