"""HIL regression through the real daemon (``rtc run``): a lockstep recording is reproduced bit for bit."""

from __future__ import annotations

import json
import time

import numpy as np

from rtc.cli import replay as replay_cli
from rtc.record.recorder import Recorder, RecorderConfig
from rtc.record.session import Session
from streams import Stream

from .test_replay import _seen


def _start_daemon(procs, path, cam):
    p = procs(["-m", "rtc.cli", "run", str(path), "--loop-on"])
    deadline = time.monotonic() + 60
    while p.pid not in cam.reader_pids():
        assert p.poll() is None, f"daemon exited: {p.stderr.read()}"
        assert time.monotonic() < deadline, "daemon never attached to the camera stream"
        time.sleep(0.02)
    return p


def test_lockstep_replay_through_the_daemon_reproduces_the_recorded_dm_commands(
        shm, tmp_path, kit, loop_config, camera, procs, capsys):
    path, names = loop_config(safety={"trip_on_timeout": False})  # frames come only when we send them
    cam = camera(names["cam"])
    modeval, dm01 = f"{names['loop']}_modeval", f"{names['dm']}01"
    daemon = _start_daemon(procs, path, cam)
    Stream.open(modeval, timeout=30).close()
    rec = Recorder(RecorderConfig(streams=(cam.name, modeval, dm01), out=str(tmp_path / "sess"))).start()
    rng = np.random.default_rng(0)
    n = 30
    for k in range(n):  # a lockstep recording: each frame after the daemon's outputs for the previous one
        frame = (kit.reference_raw * (1 + 0.05 * rng.standard_normal(kit.frame_shape))).astype(np.float32)
        cam.write(frame)
        _seen(rec, [k + 1] * 3, timeout=20)  # and after the recorder has all three (none missed under load)
    rec.stop()
    daemon.terminate()
    daemon.wait(10)
    log = daemon.stderr.read()
    sess = Session(tmp_path / "sess")
    for name in (cam.name, modeval, dm01):
        assert (sess.entry(name).frames_written, sess.entry(name).drops) == (n, 0), name
    assert np.any(sess.read(dm01)["data"][-1]), f"loop closed: the recorded DM commands are not flat; daemon log: {log}"

    _start_daemon(procs, path, cam)  # a fresh daemon, same config: same initial state
    report = tmp_path / "report.json"
    import tomllib

    control = tomllib.loads(path.read_text())["control"]["endpoint"]
    rc = replay_cli.main([str(tmp_path / "sess"), "--stream", cam.name, "--check", dm01, "--report", str(report),
                          "--control", control])
    out = capsys.readouterr().out
    assert rc == 0, out
    d = json.loads(report.read_text())
    assert d["verdict"] == "PASS" and d["bit_exact"] and d["link"] == "trigger"
    assert d["compared"] == n and d["missing"] == 0 and d["max_abs"] == 0.0
