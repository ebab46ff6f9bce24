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
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["clock_ns", "flat_ring", "record_stages", "stage_times_us", "sq_norm", "project"]

clock_ns = time.clock_gettime_ns
_dot = np.dot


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
