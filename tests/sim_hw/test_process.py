"""The `rtc sim` process on real streams: lockstep determinism, DM application, clean stop on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import logging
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


def test_a_restarted_sim_reuses_its_leftover_streams_so_readers_stay_attached(shm):
    assert _spawn("small", "--frames", "2", "--no-truth").wait(timeout=60) == 0
    ino = (shm / "camwfs.im.shm").stat().st_ino
    cam = streams.StreamReader("camwfs")       # a daemon that outlives the simulator
    proc = _spawn("small", "--frames", "3", "--no-truth", "--wait-reader", "60")
    try:
        first = cam.read(timeout=30.0)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert (shm / "camwfs.im.shm").stat().st_ino == ino and cam.reopens == 0 and first.cnt0 >= 3
    cam.close()


@pytest.mark.parametrize("text, key", [
    ('[streams]\ncamera = "../evil"\n', "streams.camera"),
    ('[streams]\nscience = "dm00disp"\n', "streams.science"),
    ("[modes]\nn_modes = 150\n", "modes.n_modes"),
])
def test_config_errors_come_before_any_stream_is_made(shm, tmp_path, capsys, text, key):
    from sim_hw.cli import main

    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main([str(path), "--frames", "1"]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err
    assert list(shm.iterdir()) == []


def test_unreadable_configs_are_clear_errors(shm, tmp_path, capsys):
    from sim_hw.cli import main

    (tmp_path / "latin1.toml").write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    (tmp_path / "folder.toml").mkdir()
    assert main([str(tmp_path / "latin1.toml"), "--frames", "1"]) == 2
    assert "not UTF-8" in capsys.readouterr().err
    assert main([str(tmp_path / "folder.toml"), "--frames", "1"]) == 2
    assert "is a directory" in capsys.readouterr().err
    assert list(shm.iterdir()) == []


def test_realtime_clock_warns_once_when_it_cannot_keep_the_rate(shm, caplog):
    import logging

    from sim_hw import load_sim_config
    from sim_hw.process import SimProcess

    cfg = load_sim_config("small", {"timing": {"frame_rate_hz": 50000.0, "dm_timeout_s": 0.01}})
    proc = SimProcess(cfg, clock="realtime", truth=False)
    with caplog.at_level(logging.WARNING, logger="sim_hw.process"):
        stats = proc.run(frames=40)
    assert stats.frames == 40 and stats.overruns > 10
    warnings = [r for r in caplog.records if "realtime clock behind" in r.getMessage()]
    assert len(warnings) == 1 and "50000 frames/s" in warnings[0].getMessage()


def test_output_streams_removed_or_truncated_under_the_sim_are_made_again(shm):
    proc = _spawn("small", "--clock", "realtime", "--no-truth", "--set", "timing.frame_rate_hz=100.0")
    path = shm / "camwfs.im.shm"

    def advancing(timeout=20.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                s = streams.Stream.open("camwfs")
            except streams.StreamError:
                time.sleep(0.05)
                continue
            c0 = s.cnt0
            time.sleep(0.1)
            moved = s.cnt0 > c0
            s.close()
            if moved:
                return
        raise AssertionError(f"camwfs does not advance; rtc sim {proc.poll()}")

    try:
        _wait_for(path, proc)
        size = path.stat().st_size
        advancing()
        os.unlink(path)
        advancing()             # a new file (the sim looks every second), written on
        os.truncate(path, 1000)
        advancing()             # no SIGBUS: the write saw the size, a whole new file replaced it
        assert path.stat().st_size == size
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_lockstep_without_a_loop_says_what_it_waits_for(shm, caplog):
    """Alone, the lockstep simulator runs at one frame per DM timeout: it says once that it waits for a loop's DM
    command, and every status line says so while it lasts."""
    from sim_hw import load_sim_config
    from sim_hw.process import SimProcess

    cfg = load_sim_config("small", {"timing": {"dm_timeout_s": 0.05, "status_interval_s": 0.1}})
    proc = SimProcess(cfg, clock="lockstep", truth=False)
    with caplog.at_level(logging.INFO, logger="sim_hw.process"):
        stats = proc.run(frames=8)
    assert stats.dm_timeouts == 7 and stats.dm_updates == 0
    said = [r.getMessage() for r in caplog.records if "lockstep: no update of DM stream" in r.getMessage()]
    assert len(said) == 1 and "no loop has answered yet" in said[0] and "timing.dm_timeout_s" in said[0]
    status = [r.getMessage() for r in caplog.records if r.getMessage().startswith("frame ")]
    assert status and all("waiting 0.05 s per frame for a DM command" in m for m in status)


def test_the_summary_is_the_long_exposure_from_settle_with_the_science_path_ncpa(shm, tmp_path):
    """No turbulence, DM flat: the on-axis Strehl is the NCPA's alone, exp(-(2 pi sigma / lambda)^2) to a few
    1e-3 (Marechal is exact to second order), and 1 without it; the long exposure counts the frames after
    --settle only."""
    from sim_hw.science import ncpa_map

    out = {}
    for ncpa in (0.0, 60.0):
        path = tmp_path / f"summary{ncpa:g}.json"
        p = _spawn("small", "--clock", "realtime", "--frames", "30", "--settle", "10", "--summary", str(path),
                   "--set", "atmosphere.enabled=false", "--set", f"science.ncpa_nm={ncpa}", "--no-truth")
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        out[ncpa] = __import__("json").loads(path.read_text())
    flat, aberrated = out[0.0], out[60.0]
    assert (flat["frames"], flat["settle"]) == (20, 10) and aberrated["ncpa_nm"] == 60.0
    assert flat["strehl_long"] == pytest.approx(1.0, abs=1e-6)
    lam = aberrated["wavelength_nm"]
    assert aberrated["strehl_long"] == pytest.approx(np.exp(-(2 * np.pi * 60.0 / lam) ** 2), abs=3e-3)
    assert abs(aberrated["pointing_lambda_over_d"]) < 1e-3  # the map is tip-tilt free: no pointing offset
    m = np.ones((40, 40), bool)
    a, b = ncpa_map(m, 10.0, 3.0, 0), ncpa_map(m, 10.0, 3.0, 1)
    assert np.sqrt(np.mean(a[m] ** 2)) == pytest.approx(10.0) and not np.allclose(a, b)  # seeded, scaled


def test_settle_must_leave_frames_to_measure(shm):
    p = _spawn("small", "--frames", "10", "--settle", "10")
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "--settle" in err
