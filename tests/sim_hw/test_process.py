"""The `rtc sim` process on real streams: lockstep determinism, DM application, clean stop on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

streams = pytest.importorskip("streams")

ROOT = Path(__file__).resolve().parents[2]


def _spawn(*args):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", RTC_LOG_LEVEL="WARNING")
    return subprocess.Popen([sys.executable, "-m", "rtc.cli", "sim", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(path: Path, proc, timeout=60.0):
    end = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"rtc sim exited early ({proc.returncode}): {proc.stderr.read()}")
        if time.monotonic() > end:
            raise AssertionError(f"{path} did not appear")
        time.sleep(0.02)


def _lockstep_run(shm: Path, n_frames: int, seed: int):
    """Play the daemon: read each camera frame, answer with one DM update (a poke growing per frame)."""
    for f in shm.glob("*.im.shm"):       # start from nothing: the sim adopts an existing DM's shape
        f.unlink()
    proc = _spawn("small", "--clock", "lockstep", "--frames", str(n_frames), "--seed", str(seed),
                  "--wait-reader", "60", "--unmodulated")
    try:
        _wait_for(shm / "camwfs.im.shm", proc)
        cam = streams.StreamReader("camwfs")
        dm = streams.Stream.open("dm00disp")
        frames, keys = [], []
        for k in range(n_frames):
            fr = cam.read(timeout=30.0)
            frames.append(fr.data.copy())
            keys.append(cam.stream.keywords["frame"])
            cmd = np.zeros(dm.shape, np.float32)
            cmd[7, 7] = 0.02 * k
            if k < n_frames - 1:
                dm.write(cmd)
        rc = proc.wait(timeout=60)
        truth = streams.Stream.open("simtruth")
        sci = streams.Stream.open("camsci")
        extra = (truth.shape, dict(sci.keywords))
        cam.close(), dm.close(), truth.close(), sci.close()
        return rc, np.stack(frames), keys, extra
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_lockstep_with_a_fixed_seed_is_identical_run_to_run(shm):
    rc1, a, keys, (truth_shape, sci_kw) = _lockstep_run(shm, 8, seed=3)
    rc2, b, _, _ = _lockstep_run(shm, 8, seed=3)
    assert rc1 == rc2 == 0
    assert keys == list(range(8))
    assert a.shape == (8, 48, 48) and a.dtype == np.float32
    assert np.array_equal(a, b)
    assert truth_shape == (140,)
    assert 0.0 < sci_kw["strehl"] <= 1.0 and sci_kw["resid_rms_nm"] > 0 and sci_kw["lambda_nm"] == 1600.0


def test_sigterm_ends_a_run_cleanly(shm):
    proc = _spawn("small", "--clock", "lockstep", "--no-truth")
    try:
        _wait_for(shm / "camwfs.im.shm", proc)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        cam = streams.Stream.open("camwfs")
        assert not cam.write_flag and cam.cnt0 >= 1
        cam.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_wrong_dm_shape_is_refused_with_the_fix(shm):
    s = streams.Stream.create("dm00disp", (5, 5), np.float32)
    s.close()
    proc = _spawn("small", "--frames", "2")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert "dm00disp" in err and "(14, 14)" in err and "rtc streams rm" in err


def test_bad_config_is_a_usage_error_naming_the_key(shm):
    proc = _spawn("small", "--set", "wfs.padding_q=2.0", "--frames", "1")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "wfs.padding_q" in err


def test_lockstep_process_applies_the_command_one_and_a_half_frames_after_mid_exposure(shm):
    proc = _spawn("small", "--frames", "7", "--wait-reader", "60", "--no-truth", "--set", "atmosphere.enabled=false",
                  "--set", "camera.model=noiseless")
    try:
        _wait_for(shm / "camwfs.im.shm", proc)
        cam = streams.StreamReader("camwfs")
        dm = streams.Stream.open("dm00disp")
        frames = []
        for k in range(7):
            frames.append(cam.read(timeout=30.0).data.copy())
            cmd = np.zeros(dm.shape, np.float32)
            if k >= 2:
                cmd[7, 7] = 0.05                  # the answer to frame 2 is the step
            if k < 6:
                dm.write(cmd)
        assert proc.wait(timeout=60) == 0
        cam.close(), dm.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    changed = [not np.array_equal(f, frames[0]) for f in frames]
    # Computed from frame 2 (centre 2.5 T) -> applied at 4.0 T: frames 0-3 flat, frames 4+ see the poke.
    assert changed == [False, False, False, False, True, True, True]
