"""The per-frame micro-optimisations of the daemon, in one place, each beside the plain code it replaces.

Every item gives exactly the result of its plain version (``tests/rtc/daemon/test_fastpath.py`` checks each
against it) at a lower interpreter cost per frame, which is the whole reason for it; the costs are measured by
``rtc bench loop`` (stages ``control``, ``aux``), not quoted here. The plain versions, for reading:

- :data:`clock_ns`: ``streams.now_ns()``; the loop stamps six times per frame, so it calls the clock directly
  (one Python frame less per stamp).
- :func:`record_stages` (``LoopTimer.record``): ``ring[:, i] = (wake, ..., period)``. Here: eight item stores
  through a flat ``memoryview`` of the ring at precomputed row offsets (a 2-D numpy item store goes through
  index tuple parsing each time).
- :func:`stage_times_us`: the ``<loop>_timing`` frame, ``tv[k] = float32(v_k); tv[k] *= 1e-3`` per stage. Here:
  one slice store of the tuple and one in-place multiply (the same float32 roundings, two ufunc calls).
- :func:`sq_norm`: ``not np.all(np.isfinite(v))`` for the NaN/Inf test of the engine output. Here: one dot
  product, whose result is not finite when any element is NaN or Inf (or absurd, above ~1.8e19 nm, where the
  float32 sum overflows: refused too); the value is also the divergence interlock's input.
- :func:`project`: ``np.matmul(m2c, cmd, out=flat)`` for M2C x modal command. Here: ``np.dot``, the same BLAS
  gemv with less dispatch.

Kept where they are, with their own equality tests: the modal filter's skipped ``- zeropoint`` / ``* (1 -
leak)`` ufuncs and the norm bound that skips the clip test (:func:`rtc.daemon.controller.mfilt_update`,
``tests/rtc/daemon/test_controller.py``), and the DM combiner's cached operator channels (re-read only when
their ``cnt0`` moved, :meth:`rtc.daemon.dmcomb.DmCombiner.refresh_others`).

The trimmed hot path (``RtcLoop(hotpath="trimmed")``, ``tests/rtc/daemon/test_hotpath.py`` checks it against the
reference path bit for bit) adds:

- :class:`ZeroCopyReader`: ``reader.read(out=buf)`` (wait, seqlock copy into ``buf``). Here: the same wait, no
  copy; the frame's ``data`` is the stream's own mapping, and the loop calls :meth:`ZeroCopyReader.intact`
  after it has used the pixels (``write`` clear and ``cnt0`` unchanged: the seqlock check moved to after the
  use). On an overwrite the loop takes the newer frame once more, then falls back to the copy.
- :func:`write_sum`: ``stream.write(a + b)`` (a temporary, then the copy). Here: the sum is stored straight into
  the stream's data area, the body of ``Stream.writing()`` without its generator.
"""

from __future__ import annotations

import os
import time

import numpy as np

from streams._fastpath import new_frame
from streams._layout import (
    B_WRITE,
    Q_ATIME,
    Q_CNT0,
    Q_CNT1,
    Q_WTIME,
    TRQ_CNT0,
    TRQ_INODE,
)

__all__ = ["clock_ns", "flat_ring", "record_stages", "stage_times_us", "sq_norm", "project", "ZeroCopyReader",
           "write_sum"]

clock_ns = time.clock_gettime_ns
_dot = np.dot
_add = np.add
_lseek = os.lseek
_NS = 1_000_000_000


def flat_ring(ring: np.ndarray) -> tuple[memoryview, tuple[int, ...]]:
    """A flat ``memoryview`` of a C-contiguous 2-D int64 ring and the offset of each row in it."""
    if ring.ndim != 2 or not ring.flags.c_contiguous or ring.dtype != np.int64:
        raise ValueError("the stage ring must be a C-contiguous 2-D int64 array")
    return memoryview(ring.reshape(-1)), tuple(k * ring.shape[1] for k in range(ring.shape[0]))


def record_stages(timer, wake: int, preprocess: int, inference: int, control: int, post: int, aux: int,
                  total: int, period: int) -> bool:
    """Store one frame's stage durations (ns) in the timer's ring; returns whether the frame was over budget.

    The body of :meth:`rtc.daemon.timing.LoopTimer.record` (see there for the meaning).
    """
    i = timer.frames % timer.size
    r = timer._flat
    o0, o1, o2, o3, o4, o5, o6, o7 = timer._offsets
    r[o0 + i] = wake
    r[o1 + i] = preprocess
    r[o2 + i] = inference
    r[o3 + i] = control
    r[o4 + i] = post
    r[o5 + i] = aux
    r[o6 + i] = total
    r[o7 + i] = period
    timer.frames += 1
    busy = preprocess + inference + control + post + aux
    if timer.busy_budget_ns and busy > timer.busy_budget_ns:
        timer.over_budget += 1
        timer.over_budget_streak += 1
        return True
    timer.over_budget_streak = 0
    return False


def stage_times_us(out: np.ndarray, values_ns: tuple) -> np.ndarray:
    """``out`` (float32) = ``values_ns`` (int ns) in µs: each value rounded to float32, then times 1e-3."""
    out[:] = values_ns
    out *= 1e-3
    return out


def sq_norm(v: np.ndarray) -> float:
    """``sum(v**2)`` as a Python float: not finite when ``v`` holds NaN or Inf (or overflows float32)."""
    return float(_dot(v, v))


def project(m2c: np.ndarray, cmd: np.ndarray, out_flat: np.ndarray) -> np.ndarray:
    """``out_flat = m2c @ cmd`` (float32, into the preallocated 1-D view)."""
    return _dot(m2c, cmd, out=out_flat)


class ZeroCopyReader:
    """A :class:`streams.StreamReader` whose ``read``/``poll`` wait exactly as the reader's but copy nothing.

    The returned frame's ``data`` is the stream's mapping (``reader.array``): valid until the writer's next
    frame, which :meth:`intact` detects after use. ``read``/``poll`` take the ``out`` argument of the
    reader's and ignore it, so :class:`~rtc.daemon.waiter.FrameWaiter` drives either unchanged.
    """

    def __init__(self, reader) -> None:
        self.reader = reader
        self.name = reader.name
        self.overwrites = 0  # frames overwritten while the loop used them (then taken again)

    @property
    def stream(self):
        return self.reader.stream

    @property
    def missed_frames(self) -> int:
        return self.reader.missed_frames

    @property
    def sem_index(self) -> int:
        return self.reader.sem_index

    def read(self, timeout: float | None = 1.0, out=None):
        """As :meth:`streams.StreamReader.read`, without the copy."""
        r = self.reader
        deadline = None if timeout is None else time.monotonic() + timeout
        r._wait_new(deadline, timeout)
        return self.take(deadline)

    def poll(self, timeout: float, out=None, *, yield_cpu: bool = True):
        """As :meth:`streams.StreamReader.poll`, without the copy."""
        r = self.reader
        r._live()
        s = r._s
        q, last, fd, size = s._mdq, r._last, s._fd, s._size
        if q[Q_CNT0] == last:
            clock, yld = time.monotonic_ns, os.sched_yield
            end = clock() + int(timeout * 1e9)
            while q[Q_CNT0] == last:
                if clock() > end:
                    r._check_health()
                    raise TimeoutError(r._timeout_message(timeout))
                if yield_cpu:
                    yld()
                if _lseek(fd, 0, 2) != size:
                    s._resized()
        return self.take(time.monotonic() + 0.1)

    def take(self, deadline: float | None):
        """The newest frame, zero-copy: header read consistently (``write`` clear, ``cnt0`` unchanged)."""
        r = self.reader
        s = r._s
        q, b, trq = s._mdq, s._mdb, s._trq
        while True:
            if b[B_WRITE]:
                r._await_write_clear(s._md, deadline)
            c = q[Q_CNT0]
            cnt1, at, wt = q[Q_CNT1], q[Q_ATIME] * _NS + q[Q_ATIME + 1], q[Q_WTIME] * _NS + q[Q_WTIME + 1]
            tc, ti = trq[TRQ_CNT0], trq[TRQ_INODE]
            if not b[B_WRITE] and q[Q_CNT0] == c:
                break
        last = r._last
        missed = c - last - 1 if c > last + 1 else 0
        r.missed_frames += missed
        r._last = c
        return new_frame(s.array, c, cnt1, at, wt, missed, tc, ti)

    def intact(self, frame) -> bool:
        """Whether the pixels of ``frame`` (from :meth:`take`) were not touched by the writer until now."""
        s = self.reader._s
        return not s._mdb[B_WRITE] and s._mdq[Q_CNT0] == frame.cnt0

    def retake(self):
        """After an overwrite: wait for the writer to finish and take its newer frame (zero-copy again)."""
        self.overwrites += 1
        self.reader.missed_frames += 1  # the overwritten frame is dropped unprocessed: frame accounting counts it
        return self.take(time.monotonic() + 0.1)

    def copy(self, out: np.ndarray):
        """A consistent copy of the newest frame (the reader's seqlock copy): the last resort."""
        self.overwrites += 1
        r = self.reader
        newest = r._s._mdq[Q_CNT0]
        r.missed_frames += max(newest - r._last, 1)  # the dropped frame and any skipped since it
        r._last = newest - 1  # the newest frame counts as new (it is the one being retaken)
        return r._take(out, time.monotonic() + 0.1)


def write_sum(s, a: np.ndarray, b: np.ndarray | None, atime: int | None, trigger: tuple | None) -> None:
    """``s.write(a + b, atime=atime, trigger=trigger)`` with the sum stored straight into the mapping (``b``
    None: ``s.write(a, ...)``); ``a``, ``b`` float32 of the stream's shape and dtype (the caller's buffers)."""
    if s._mm is None:
        s._live()  # raises StreamClosedError
    if not s._writer:
        s._take_over()
    if _lseek(s._fd, 0, 2) != s._size:
        s._resized()
    s._mdb[B_WRITE] = 1
    if b is None:
        np.copyto(s.array, a)
    else:
        _add(a, b, out=s.array)
    s._finish(atime, None, trigger)
