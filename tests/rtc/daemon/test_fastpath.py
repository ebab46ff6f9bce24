"""Each micro-optimisation of rtc/daemon/fastpath.py gives exactly what its plain version gives."""

from __future__ import annotations

import time

import numpy as np

from rtc.daemon import fastpath
from rtc.daemon.timing import STAGES, LoopTimer
from streams import CLOCK_ISIO, now_ns


def test_record_stages_equals_a_plain_2d_store_and_counts_the_budget():
    rng = np.random.default_rng(0)
    t = LoopTimer(ring_size=7, busy_budget_ns=30_000)
    plain = np.zeros((len(STAGES), 7), np.int64)
    over = streak = 0
    for i in range(25):  # wraps the ring three times
        v = tuple(int(x) for x in rng.integers(0, 20_000, len(STAGES)))
        busy = sum(v[1:6])
        plain[:, i % 7] = v
        streak = streak + 1 if busy > 30_000 else 0
        over += busy > 30_000
        assert t.record(*v) == (busy > 30_000)
        np.testing.assert_array_equal(t.ring, plain)
    assert (t.frames, t.over_budget, t.over_budget_streak) == (25, over, streak) and over > 0


def test_stage_times_us_rounds_like_item_stores():
    rng = np.random.default_rng(1)
    values = tuple(int(x) for x in rng.integers(0, 10**10, len(STAGES)))
    plain = np.zeros(len(STAGES), np.float32)
    for k, v in enumerate(values):
        plain[k] = v
        plain[k] *= np.float32(1e-3)
    out = np.zeros(len(STAGES), np.float32)
    np.testing.assert_array_equal(fastpath.stage_times_us(out, values), plain)


def test_sq_norm_is_not_finite_exactly_when_an_element_is_not():
    rng = np.random.default_rng(2)
    for k in range(200):
        v = (rng.standard_normal(140) * 10.0 ** rng.uniform(-3, 6)).astype(np.float32)
        if k % 3 == 1:
            v[rng.integers(140)] = rng.choice([np.nan, np.inf, -np.inf])
        p = fastpath.sq_norm(v)
        assert np.isfinite(p) == bool(np.all(np.isfinite(v)))
        if np.isfinite(p):
            assert abs(p - float(np.sum(v.astype(np.float64) ** 2))) <= 1e-5 * p + 1e-30
    with np.errstate(over="ignore"):  # absurd values count as non-finite
        assert not np.isfinite(fastpath.sq_norm(np.full(4, 2e19, np.float32)))


def test_project_equals_matmul_bit_for_bit():
    rng = np.random.default_rng(3)
    m2c = rng.standard_normal((196, 140)).astype(np.float32)
    out = np.empty((14, 14), np.float32)
    for _ in range(5):
        cmd = rng.standard_normal(140).astype(np.float32)
        fastpath.project(m2c, cmd, out.reshape(-1))
        np.testing.assert_array_equal(out.reshape(-1), np.matmul(m2c, cmd))


def test_clock_ns_is_the_stream_clock():
    a = now_ns()
    b = fastpath.clock_ns(CLOCK_ISIO)
    c = now_ns()
    assert a <= b <= c
    assert abs(fastpath.clock_ns(CLOCK_ISIO) - time.clock_gettime_ns(CLOCK_ISIO)) < 10**9
