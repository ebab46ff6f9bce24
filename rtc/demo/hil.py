"""Hardware-in-the-loop regression of a demo run: replay its recorded camera frames through a fresh daemon.

Chain: ``rtc demo --record DIR`` records one case's session (camera frames, the daemon's modal coefficients,
modal commands, DM loop channel, combined DM, per-frame timing and every parameter change) with ``rtc record``;
:func:`hil_check` then starts a new daemon with the same loop config in a private stream directory, replays the
recorded ``camwfs`` frames in lockstep (``rtc replay --check``) and compares the daemon's outputs with the
recording: bit-exact is expected for the deterministic CPU engines. One fresh daemon per checked stream, so the
controller starts from the same state as in the recording.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from rtc.procs import private_shm_dir, stop_process

__all__ = ["RECORDED_STREAMS", "recorder_command", "hil_check"]

# Daemon outputs first, the camera last: the recorder attaches its camera reader after every output reader, and
# the simulator (``--readers 2``) waits for it and the daemon, so no frame of the session is missed.
# Kept to what the regression needs (plus the per-frame timing): every extra stream is another reader thread.
RECORDED_STREAMS = ("aol0_modeval", "dm00disp01", "aol0_timing", "camwfs")
CHECKED_STREAMS = ("aol0_modeval", "dm00disp01")


def recorder_command(out: Path, events_endpoint: str, control_endpoint: str = "") -> list[str]:
    """The ``rtc record`` command line for a demo session (with the daemon's state snapshot when given)."""
    return [sys.executable, "-m", "rtc.cli", "record", *RECORDED_STREAMS, "--out", str(out), "--open-timeout",
            "300", "--events", events_endpoint, "--quiet",
            *(["--control", control_endpoint] if control_endpoint else [])]


def _wait_reader(name: str, daemon: subprocess.Popen, timeout: float) -> None:
    from streams import Stream

    s = Stream.open(name)
    try:
        deadline = time.monotonic() + timeout
        while not s.reader_pids():
            if daemon.poll() is not None:
                raise RuntimeError(f"the daemon exited with code {daemon.returncode} before reading {name}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"the daemon did not attach to {name} within {timeout:g} s")
            time.sleep(0.02)
    finally:
        s.close()


def _check_one(session: Path, loop_toml: Path, stream: str, report: Path, log_dir: Path) -> dict:
    from rtc.record import Session
    from streams import Stream

    shm = private_shm_dir("rtc-hil-")
    saved = os.environ.get("MILK_SHM_DIR")
    os.environ["MILK_SHM_DIR"] = str(shm)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    cam = Session(session).entry("camwfs")
    # the camera stream as the replay will (re)use it, so the daemon can attach before the first frame
    Stream.create("camwfs", tuple(cam.shape), np.dtype(cam.dtype)).close()
    cmd = [sys.executable, "-m", "rtc.cli", "run", str(loop_toml), "--endpoint", f"ipc://{shm}/ctl.sock",
           "--telemetry", ""]
    with open(log_dir / f"hil_daemon_{stream}.log", "w") as dlog:
        daemon = subprocess.Popen(cmd, env=env, stdout=dlog, stderr=subprocess.STDOUT)
        try:
            _wait_reader("camwfs", daemon, 120)
            replay = subprocess.run(
                [sys.executable, "-m", "rtc.cli", "replay", str(session), "--stream", "camwfs", "--check", stream,
                 "--report", str(report), "--control", f"ipc://{shm}/ctl.sock"], env=env, capture_output=True,
                text=True, timeout=600)
        finally:
            stop_process(daemon)
            shutil.rmtree(shm, ignore_errors=True)
            if saved is None:
                os.environ.pop("MILK_SHM_DIR", None)
            else:
                os.environ["MILK_SHM_DIR"] = saved
    (log_dir / f"hil_replay_{stream}.txt").write_text(replay.stdout + replay.stderr)
    if not report.exists():
        raise RuntimeError(f"rtc replay --check {stream} wrote no report (exit {replay.returncode}): "
                           f"{replay.stderr.strip()[-400:]}")
    rep = json.loads(report.read_text())
    return {"stream": stream, "returncode": replay.returncode, "text": replay.stdout.strip(), "report": rep,
            "counts": _counts(Session(session), stream, rep)}


def _counts(session, stream: str, rep: dict) -> str:
    """How many outputs were compared, out of how many recorded, and what the recorder lost on the way."""
    out, cam = session.entry(stream), session.entry("camwfs")
    return (f"compared {rep.get('compared')} outputs of {out.frames_written} recorded {stream} frames "
            f"(recorder dropped {out.drops}) from {cam.frames_written} recorded camera frames (recorder dropped "
            f"{cam.drops}); missing {rep.get('missing')}, unmatched {rep.get('unmatched')}"
            + (f"; the replay lacks the {cam.drops} camera frame(s) the recorder dropped, so an output that "
               f"integrates every frame (the DM loop channel) cannot match after the first gap" if cam.drops else ""))


def hil_check(session: Path, loop_toml: Path, out: Path) -> list[dict]:
    """Replay ``session`` through a fresh daemon per checked stream; returns the check reports."""
    results = []
    for stream in CHECKED_STREAMS:
        print(f"- HIL regression: replaying {session.name} through a fresh daemon, checking {stream}",
              file=sys.stderr, flush=True)
        results.append(_check_one(session, loop_toml, stream, out / f"hil_{stream}.json", out))
    return results
