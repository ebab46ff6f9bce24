"""Calibration through streams: a free-running fake camera thread reflecting the DM stream gives the same
interaction matrix as poking the fake bench directly."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from rtc.offline.calibrate import SimBackend, calibrate
from rtc.offline.calibrate_streams import StreamsBackend
from rtc.offline.errors import CalibrationError
from streams import Stream
from tests.rtc.offline.fake_bench import FakeBench, N, P


@pytest.fixture
def fake_streams(tmp_path, monkeypatch):
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    bench = FakeBench()
    dm = Stream.create("caltest_dm", (N, N), np.float32)
    cam = Stream.create("caltest_cam", (2 * P, 2 * P), np.float32)
    stop = threading.Event()

    def camera_loop():
        wfs = bench.wfs(False)
        while not stop.is_set():
            opd = dm.array.astype(np.float64) * 2e3  # µm surface -> nm OPD on the fake's sim grid
            cam.write(wfs.frame(opd))
            stop.wait(0.0005)

    t = threading.Thread(target=camera_loop, daemon=True)
    t.start()
    yield bench
    stop.set()
    t.join(2)
    for s in (dm, cam):
        s.close()
        s.unlink()


def test_streams_backend_measures_the_same_interaction_matrix(fake_streams):
    bench = fake_streams
    backend = StreamsBackend("caltest_dm", "caltest_cam", bench.modes.m2c, settle_frames=2, average_frames=2,
                             modulated=False)
    try:
        res = calibrate(backend, progress=False)
    finally:
        backend.close()
    direct = calibrate(SimBackend(bench, False), progress=False)
    np.testing.assert_allclose(res.interaction_matrix, direct.interaction_matrix, rtol=0,
                               atol=1e-3 * np.abs(direct.interaction_matrix).max())
    with Stream.open("caltest_dm") as dm:
        assert np.all(dm.array == 0)  # flat restored


def test_streams_backend_refuses_a_wrong_m2c(fake_streams):
    with pytest.raises(CalibrationError, match="actuators"):
        StreamsBackend("caltest_dm", "caltest_cam", np.zeros((10, 3)))
