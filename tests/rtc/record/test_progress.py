"""Progress of ``rtc replay`` and ``rtc record``: redrawn on a terminal, separate lines at a low rate in a pipe."""

from __future__ import annotations

import io
import time

import numpy as np

from rtc.record.chunks import ChunkWriter, record_dtype
from rtc.record.manifest import Manifest, StreamEntry
from rtc.record.progress import ProgressLine
from streams import Stream


def _session(path, name: str, n: int, rate_hz: float) -> None:
    """A one-stream session written directly (no streams involved): ``n`` frames at ``rate_hz``."""
    dt = record_dtype((4,), "float32")
    (path / name).mkdir(parents=True)
    rel = f"{name}/{name}_000000.npy"
    w = ChunkWriter(path / rel, dt, rel)
    r = np.zeros(n, dt)
    r["cnt0"] = np.arange(1, n + 1)
    r["atime_ns"] = 10**18 + np.arange(n) * int(1e9 / rate_hz)
    r["data"] = np.arange(n * 4, dtype=np.float32).reshape(n, 4)
    w.append(r)
    entry = StreamEntry(name=name, shape=[4], dtype="<f4", frames_written=n, chunks=[w.close()])
    Manifest(created_utc="now", streams={name: entry}, complete=True).save(path)


def test_progress_line_redraws_on_a_terminal_and_prints_lines_at_a_low_rate_elsewhere(monkeypatch):
    t = [0.0]
    monkeypatch.setattr(time, "monotonic", lambda: t[0])
    tty, pipe = io.StringIO(), io.StringIO()
    on_tty = ProgressLine(tty, tty=True)
    piped = ProgressLine(pipe, tty=False, interval_s=5.0, step=0.1)
    for k in range(1, 101):  # 100 updates over 20 s, 1 % each
        t[0] = k * 0.2
        on_tty.update(f"done {k}", k / 100)
        piped.update(f"done {k}", k / 100)
    on_tty.close()
    assert tty.getvalue().count("\r") == 100 and tty.getvalue().endswith("\n")
    lines = pipe.getvalue().splitlines()
    assert "\r" not in pipe.getvalue()
    assert lines == [f"done {k}" for k in range(10, 101, 10)]  # every 10 % (it is faster than every 5 s)
    slow = io.StringIO()
    by_time = ProgressLine(slow, tty=False, interval_s=5.0, step=0.1)
    t[0] = 0.0
    by_time._last_t = 0.0
    for k in range(1, 101):  # no fraction known (an endless replay): only the interval counts
        t[0] = k * 0.2
        by_time.update(f"n {k}")
    assert slow.getvalue().splitlines() == ["n 25", "n 50", "n 75", "n 100"]


def test_replay_progress_in_a_pipe_is_whole_lines(shm, uid, tmp_path, procs):
    name = f"{uid}p"
    _session(tmp_path / "sess", name, n=300, rate_hz=300.0)
    p = procs(["-m", "rtc.cli", "replay", str(tmp_path / "sess"), "--timing", "rate:300"])
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert "\r" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("replayed ")]
    assert 3 <= len(lines) <= 12, err  # about every 10 % of a 1 s replay, never 4 a second
    assert lines[-1] == "replayed 300/300 frames (100 %)"
    assert "replayed 300 frames in 1 loop(s)" in out
    Stream.open(name).close()


def test_record_progress_in_a_pipe_is_whole_lines(shm, uid, procs, tmp_path):
    s = Stream.create(f"{uid}r", (4,), np.float32)
    p = procs(["-m", "rtc.cli", "record", s.name, "--out", str(tmp_path / "sess"), "--duration", "2.5",
               "--progress-s", "0.5"])
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end and p.poll() is None:
        s.write(np.ones(4, np.float32))
        time.sleep(0.01)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert "\r" not in err
    lines = [ln for ln in err.splitlines() if f"[{s.name} cnt" in ln]
    assert len(lines) >= 2, err  # a whole line every 10 % of the 2.5 s (or 0.5 s), not one run-together line
    assert all(ln.strip().split()[1] == "s" for ln in lines)
    assert "complete" in out
    s.close()
