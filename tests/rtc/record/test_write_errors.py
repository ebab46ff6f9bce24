"""A full disk or a failing write ends the session cleanly; ``rtc record info`` says when a session is not intact;
a manifest cannot point the reader outside the session directory."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import time

import numpy as np
import pytest

from rtc.cli import record as cli
from rtc.record import chunks as chunks_mod
from rtc.record import manifest as manifest_mod
from rtc.record.errors import ChunkCorruptError, SessionFormatError
from rtc.record.recorder import RESERVE_NAME, Recorder, RecorderConfig
from rtc.record.session import Session
from streams import Stream

SHAPE = (32, 32)  # 4 KiB frames: a 1 MiB disk holds ~200


def _frame(k: int) -> np.ndarray:
    return np.random.default_rng(k).standard_normal(SHAPE).astype(np.float32)


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs (needs root and mount permission; skipped otherwise)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True,
                       text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.strip() or r.returncode}); the injected-ENOSPC "
                    f"test covers the same path")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _feed_until_stopped(rec: Recorder, stream: Stream, limit: int = 2000) -> int:
    """Write frames one by one (each seen before the next) until the recorder ends the session; returns count."""
    sr = rec.recorders[0]
    for k in range(limit):
        stream.write(_frame(k))
        deadline = time.monotonic() + 5
        while sr.seen < k + 1 and not rec.stop_event.is_set():
            assert time.monotonic() < deadline, f"frame {k} never seen"
            time.sleep(0.0005)
        if rec.stop_event.is_set():
            return sr.seen
    pytest.fail(f"the recorder never stopped after {limit} frames on a full disk")


def _assert_clean_session_dir(out):
    files = [p for p in out.rglob("*") if p.is_file()]
    assert not [p for p in files if p.stat().st_size == 0], "a 0-byte file was left"
    assert not [p for p in files if p.name.endswith(".tmp")], "a temporary manifest was left"
    assert not (out / RESERVE_NAME).exists(), "the space reserve was not released"


def _check_lost_accounting(out, seen: int, name: str):
    m = json.loads((out / "manifest.json").read_text())  # valid JSON: the final manifest made it
    assert m["complete"] is False
    assert any("No space left" in e for e in m["errors"]), m["errors"]
    e = m["streams"][name]
    assert e["frames_written"] > 0 and e["frames_not_written"] >= 1
    assert e["frames_written"] + e["drops"] + e["frames_not_written"] == seen  # every frame seen is accounted
    got = Session(out).read(name)  # closed and checksummed: what was written reads back bit for bit
    assert len(got) == e["frames_written"]
    for r in got[[0, -1]]:
        assert r["data"].tobytes() == _frame(int(r["cnt0"]) - 1).tobytes()
    return e


def test_full_disk_ends_the_session_with_a_valid_manifest_and_a_summary(shm, uid, small_disk, capsys):
    s = Stream.create(f"{uid}full", SHAPE, np.float32)
    out = small_disk / "sess"
    rec = Recorder(RecorderConfig(streams=(s.name,), out=str(out), queue=8)).start()
    _feed_until_stopped(rec, s)
    m = rec.stop()  # no traceback: the write error is data
    seen = rec.recorders[0].seen  # after the stop: a frame written as the session ended may be seen late
    assert not m.complete and "write error" in m.stop_reason
    _assert_clean_session_dir(out)
    e = _check_lost_accounting(out, seen, s.name)
    text = "\n".join(rec.summary_lines())
    assert f"not written {e['frames_not_written']}" in text and "INCOMPLETE" in text
    assert cli.main(["info", str(out)]) == 1
    err = capsys.readouterr().err
    assert "not written" in err and "incomplete" in err
    s.close()


def test_full_disk_under_the_record_command_exits_1_without_traceback(shm, uid, small_disk, record_cli):
    from .conftest import wait_for_line

    s = Stream.create(f"{uid}cli", SHAPE, np.float32)
    out = small_disk / "sess"
    p = record_cli([s.name, "--out", str(out), "--quiet"])
    wait_for_line(p, "recording")
    k = 0
    while p.poll() is None and k < 5000:
        s.write(_frame(k))
        k += 1
        time.sleep(0.001)
    stdout, stderr = p.communicate(timeout=20)
    assert p.returncode == 1, stderr
    assert "Traceback" not in stderr, stderr
    assert "not written" in stdout and "INCOMPLETE" in stdout and "No space left" in stdout
    _assert_clean_session_dir(out)
    m = json.loads((out / "manifest.json").read_text())
    assert m["complete"] is False and m["streams"][s.name]["frames_written"] > 0
    s.close()


class _FillingFile:
    """Stands in for a chunk file on a disk with ``budget`` bytes left: a short write, then ENOSPC (overwriting
    bytes the file already has needs no new space, as on a real disk)."""

    def __init__(self, f, budget: int) -> None:
        self._f, self.budget = f, budget

    def write(self, b) -> int:
        in_place = max(0, os.fstat(self._f.fileno()).st_size - self._f.tell())
        room = in_place + self.budget
        if room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = min(len(b), room)
        self.budget -= max(0, n - in_place)
        return self._f.write(b[:n])

    def __getattr__(self, name):
        return getattr(self._f, name)


def test_injected_enospc_keeps_whole_records_and_counts_the_rest(shm, uid, tmp_path):
    s = Stream.create(f"{uid}inj", SHAPE, np.float32)
    out = tmp_path / "sess"
    rec = Recorder(RecorderConfig(streams=(s.name,), out=str(out), queue=8)).start()
    sr = rec.recorders[0]
    itemsize = sr.rec_dtype.itemsize
    sr._chunk._f = _FillingFile(sr._chunk._f, budget=5 * itemsize + itemsize // 2)  # 5.5 records fit
    _feed_until_stopped(rec, s)
    m = rec.stop()
    seen = sr.seen  # after the stop (see above)
    e = m.streams[s.name]
    assert e.frames_written == 5  # the half record was cut off again
    assert e.frames_written + e.drops + e.frames_not_written == seen
    chunk = out / e.chunks[0].file
    header = len(chunks_mod._header_bytes(sr.rec_dtype, 0))
    assert chunk.stat().st_size == header + 5 * itemsize  # the file ends on a record boundary
    assert e.chunks[0].crc32 >= 0 and len(Session(out).read(s.name)) == 5  # the CRC covers what is there
    _assert_clean_session_dir(out)
    assert cli.main(["info", str(out)]) == 1
    s.close()


def test_a_manifest_that_cannot_be_written_leaves_no_temp_file_and_no_traceback(shm, uid, tmp_path, monkeypatch):
    s = Stream.create(f"{uid}man", (4,), np.float32)
    out = tmp_path / "sess"
    rec = Recorder(RecorderConfig(streams=(s.name,), out=str(out))).start()
    s.write(np.ones(4, np.float32))
    before = (out / "manifest.json").read_text()

    class _NoSpace:  # creates the file (as a full disk does), then refuses its bytes
        def __init__(self, path, mode="r", *a, **k):
            self._f = open(path, mode, *a, **k)

        def write(self, text):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._f.close()

    monkeypatch.setattr(manifest_mod, "open", _NoSpace, raising=False)
    m = rec.stop()
    assert not m.complete and any("final manifest NOT written" in e for e in m.errors)
    assert (out / "manifest.json").read_text() == before  # the last good manifest stays, whole
    assert not list(out.glob("*.tmp"))
    monkeypatch.undo()
    assert cli.main(["info", str(out)]) == 1  # it still says incomplete
    s.close()


def _recorded(shm, uid, tmp_path, n=5):
    s = Stream.create(f"{uid}ok", (4,), np.float32)
    out = tmp_path / "sess"
    rec = Recorder(RecorderConfig(streams=(s.name,), out=str(out))).start()
    sr = rec.recorders[0]
    for k in range(n):
        s.write(np.full(4, k, np.float32))
        deadline = time.monotonic() + 5
        while sr.seen < k + 1:
            assert time.monotonic() < deadline
            time.sleep(0.0005)
    rec.stop()
    s.close()
    return out, s.name


def test_info_exits_0_only_for_a_complete_session_whose_checksums_match(shm, uid, tmp_path, capsys):
    out, name = _recorded(shm, uid, tmp_path)
    assert cli.main(["info", str(out)]) == 0
    assert "OK: complete" in capsys.readouterr().out
    chunk = out / Session(out).entry(name).chunks[0].file
    raw = bytearray(chunk.read_bytes())
    raw[-1] ^= 0xFF  # one bit of the last frame
    chunk.write_bytes(bytes(raw))
    assert cli.main(["info", str(out)]) == 1  # checksums are verified by default
    assert "damaged" in capsys.readouterr().err
    assert cli.main(["info", str(out), "--no-verify"]) == 0  # sizes only: says it did not verify
    assert "not verified" in capsys.readouterr().out


@pytest.mark.parametrize("bad", ["../../etc/passwd", "/etc/passwd", "x/../../y.npy"])
def test_a_chunk_path_outside_the_session_is_refused(shm, uid, tmp_path, capsys, bad):
    out, name = _recorded(shm, uid, tmp_path)
    m = json.loads((out / "manifest.json").read_text())
    m["streams"][name]["chunks"][0]["file"] = bad
    (out / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(SessionFormatError, match="leaves the session directory"):
        Session(out)
    assert cli.main(["info", str(out)]) == 1
    assert "leaves the session directory" in capsys.readouterr().err


def test_a_chunk_symlinked_outside_the_session_is_refused(shm, uid, tmp_path, capsys):
    out, name = _recorded(shm, uid, tmp_path)
    chunk = out / Session(out).entry(name).chunks[0].file
    outside = tmp_path / "outside.npy"
    outside.write_bytes(chunk.read_bytes())
    chunk.unlink()
    chunk.symlink_to(outside)
    with pytest.raises(ChunkCorruptError, match="outside the session"):
        Session(out).read(name)
    assert cli.main(["info", str(out)]) == 1
    assert "DAMAGED" in capsys.readouterr().out
