"""Single-process behaviour of Stream and StreamReader: every datatype and naxis, circular buffer, keywords,
times, trigger tracing, missed frames, torn-copy accounting, slots."""

from __future__ import annotations

import time

import numpy as np
import pytest

from streams import (
    CLOCK_ISIO,
    Stream,
    StreamBusyError,
    StreamClosedError,
    StreamReader,
    now_ns,
)
from streams._layout import DATATYPES


@pytest.mark.parametrize("code", sorted(DATATYPES))
@pytest.mark.parametrize("shape", [(7,), (3, 5), (2, 3, 5)])
def test_every_datatype_and_naxis_round_trips(shm, name, code, shape):
    dt = DATATYPES[code]
    rng = np.random.default_rng(code)
    raw = rng.integers(0, 256, size=int(np.prod(shape)) * dt.itemsize, dtype=np.uint8)
    frame = raw.view(dt).reshape(shape)  # arbitrary bit patterns (NaNs included): compare bytes
    with Stream.create(name, shape, dt) as s, Stream.open(name) as t:
        assert t.layout.datatype == code and t.shape == shape and t.dtype == dt
        assert s.layout.size == tuple(reversed(shape))
        with t.reader() as r:
            s.write(frame)
            f = r.read(timeout=1.0)
        assert f.data.tobytes() == frame.tobytes()
        assert s.layout.total == (shm / f"{name}.im.shm").stat().st_size


def test_circular_buffer_write_and_read_back(shm, name):
    frames = [np.full((2, 3), i, np.int32) for i in range(1, 8)]
    with Stream.create(name, (2, 3), np.int32, cbsize=3) as s:
        assert s.cb_frames().shape == (0, 2, 3)
        s.write(frames[0])
        assert (s.cb_index, s.cb_cycle) == (1, 0)
        np.testing.assert_array_equal(s.cb_frames(), frames[:1])
        for f in frames[1:]:
            s.write(f)
        # C order: slot CBindex+1, wrapping to 0 with CBcycle+1 -> 7 writes: slots 1,2,0,1,2,0,1
        assert (s.cb_index, s.cb_cycle) == (1, 2)
        np.testing.assert_array_equal(s.cb_frames(), frames[4:])
        np.testing.assert_array_equal(s.cb_frames(ordered=False)[:, 0, 0], [6, 7, 5])
        md = s._cb_md[1]
        assert md.cnt0 == 7 and md.writetime.ns() == s.times()[1]


def test_keywords_of_every_type(shm, name):
    with Stream.create(name, (2,), np.float32, nb_keywords=5) as s:
        s.set_keyword("I", -(2**63), "min int64")
        s.set_keyword("F", 1e-300)
        s.set_keyword("S", "fifteen-bytes!!", "x" * 79)
        s.set_keyword("B", True)
        s.set_keyword("I", 5)
        assert s.keywords == {"I": 5, "F": 1e-300, "S": "fifteen-bytes!!", "B": 1}
        assert s.keyword_comments()["S"] == "x" * 79
        with Stream.open(name) as t:
            assert t.keywords == s.keywords


def test_times_use_clock_isio_and_atime_propagates(shm, name):
    with Stream.create(name, (2,), np.float32) as s:
        t0 = time.clock_gettime_ns(CLOCK_ISIO)
        s.write(np.zeros(2))
        at, wt = s.times()
        assert at == wt and t0 <= wt <= now_ns()
        s.write(np.zeros(2), atime=123_456_789_012)
        assert s.times()[0] == 123_456_789_012 and s.times()[1] >= wt


def test_trigger_is_recorded_and_reported(shm, name):
    with Stream.create(name, (2,), np.float32) as s, s.reader() as r:
        s.write(np.ones(2), trigger=(4242, 17, 3, 1_000_000_123))
        f = r.read(timeout=1.0)
        assert (f.trigger_inode, f.trigger_cnt0) == (4242, 17)
        tr = s.trace(0)
        assert (tr.trigsemindex, tr.ts_procstart.ns(), tr.triggermode, tr.triggerstatus) == (3, 1_000_000_123, 3, 2)
        assert tr.ts_streamupdate.ns() == s.times()[1]


def test_missed_frames_are_counted_from_cnt0(shm, name):
    with Stream.create(name, (2,), np.float32) as s, s.reader() as r:
        s.write(np.zeros(2))
        assert r.read(timeout=1.0).missed == 0
        for i in range(5):
            s.write(np.full(2, i))
        f = r.read(timeout=1.0)
        assert (f.cnt0, f.missed, r.missed_frames) == (6, 4, 4)
        np.testing.assert_array_equal(f.data, [4, 4])
        with pytest.raises(TimeoutError):  # the stale posts of the skipped frames do not fake a new frame
            r.read(timeout=0.05)


def test_torn_copy_is_retried(shm, name, monkeypatch):
    with Stream.create(name, (4,), np.float32) as s, s.reader() as r:
        s.write(np.zeros(4))
        real = np.copyto
        calls = []

        def racing_copyto(dst, src, *a, **k):  # the writer overwrites the frame during the first copy
            real(dst, src, *a, **k)
            if not calls:
                calls.append(1)
                monkeypatch.setattr(np, "copyto", real)
                s.write(np.ones(4))

        monkeypatch.setattr(np, "copyto", racing_copyto)
        f = r.read(timeout=1.0)
        assert r.torn_retries == 1 and f.cnt0 == 2
        np.testing.assert_array_equal(f.data, np.ones(4))


def test_each_reader_gets_its_own_slot_and_the_eleventh_fails(shm, name):
    with Stream.create(name, (2,), np.float32) as s:
        readers = [StreamReader(name) for _ in range(10)]
        assert sorted(r.sem_index for r in readers) == list(range(10))
        with pytest.raises(StreamBusyError, match=name):
            StreamReader(name)
        readers[3].close()
        again = StreamReader(name)
        assert again.sem_index == 3
        s.write(np.ones(2))
        for r in readers[:3] + readers[4:] + [again]:
            assert r.read(timeout=1.0).cnt0 == 1
        for r in readers + [again]:
            r.close()
        assert list(s._read_pids) == [0] * 10


def test_closed_objects_raise(shm, name):
    s = Stream.create(name, (2,), np.float32)
    r = s.reader()
    r.close()
    with pytest.raises(StreamClosedError):
        r.read(timeout=0.01)
    s.close()
    with pytest.raises(StreamClosedError):
        s.write(np.zeros(2))
    with pytest.raises(StreamClosedError):
        _ = s.cnt0


def test_wait_survives_signals_and_keeps_its_deadline(shm, name):
    import signal

    old = signal.signal(signal.SIGALRM, lambda *a: None)
    signal.setitimer(signal.ITIMER_REAL, 0.01, 0.01)  # EINTR every 10 ms during the wait
    try:
        with Stream.create(name, (2,), np.float32) as s, s.reader() as r:
            t0 = time.monotonic()
            with pytest.raises(TimeoutError):
                r.read(timeout=0.15)
            assert time.monotonic() - t0 >= 0.15  # interrupted waits resumed, not returned early
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0, 0)
        signal.signal(signal.SIGALRM, old)


def test_waiting_releases_the_gil(shm, name):
    import threading

    count, stop = [0], threading.Event()

    def spin() -> None:
        while not stop.is_set():
            count[0] += 1

    with Stream.create(name, (2,), np.float32) as s, s.reader() as r:
        t = threading.Thread(target=spin)
        t.start()
        try:
            before = count[0]
            time.sleep(0.3)  # releases the GIL: the reference amount of work
            sleeping = count[0] - before
            with pytest.raises(TimeoutError):
                r.read(timeout=0.3)
            waiting = count[0] - before - sleeping
        finally:
            stop.set()
            t.join()
    # a wait holding the GIL would let the other thread run only a switch interval (5 ms) between 0.1 s slices
    assert waiting > 0.25 * sleeping
