"""HIL regression of a run that uses the operator's tools: a daemon tracking the optical gains (from its config)
and switching a fitted predictor on mid-run, recorded in lockstep with a synthetic plant, is reproduced bit for
bit by ``rtc replay --check`` against the same daemon after it ran on (its tracker, POL ring, predictor and
integrator all elsewhere by then): the check restarts the tools, re-applies the recorded ``og``/``predictor``
changes at their frames and installs the very fit the run used. Without the recorded fit the check fails.

The plant: the loop reads preprocessed frames ``x = A (g (d + c) + n)`` with ``A = pinv(CM)`` of its linear
engine, ``g`` known optical gains, ``d`` a damped vibration per mode, ``c`` the modal command on the DM two
frames earlier (read back from the loop channel) and ``n`` white noise: a closed loop the predictor can beat.
"""

from __future__ import annotations

import json
import time
import tomllib

import numpy as np

from engines import load_engine
from rtc.cli import record as record_cli
from rtc.cli import replay as replay_cli
from rtc.client import request
from rtc.daemon.loop.dm_channels import load_m2c
from rtc.daemon.process.config import load_loop_config
from rtc.record.recorder import Recorder, RecorderConfig
from rtc.record.session import Session
from streams import Stream
from tests.rtc.daemon.loop.tool_plant import ar2

from .test_daemon_hil import _start_daemon
from .test_replay import _seen

FIT_AT, ON_AT, FRAMES = 300, 320, 480
RUN_ON = 200  # frames the daemon runs after the recording, with the plant's feedback cut: its state moves on
TOOLS = {"og_tracking": {"enabled": True, "probes": 3, "window": 64, "amplitude_nm": 5.0},
         "modal_gains": {"pol_ring_frames": 512},
         "predictor": {"method": "ls", "order": 4, "margin": 0.0}}


class _Plant:
    """The synthetic plant of the module docstring, fed to the daemon's camera stream in lockstep."""

    def __init__(self, path, names) -> None:
        cfg = load_loop_config(path)
        engine = load_engine(cfg.engine.path)
        self.shape = tuple(engine.input_shape)
        self.a = np.linalg.pinv(np.asarray(engine.control_matrix, np.float64))
        self.m2c_pinv = np.linalg.pinv(load_m2c(cfg.dm.m2c).astype(np.float64))
        self.n = engine.n_modes
        self.cam = Stream.create(names["cam"], self.shape, np.float32)
        rng = np.random.default_rng(3)
        self.d = ar2(0.99, 0.3, 20.0, FRAMES, self.n, rng)
        self.noise = rng.normal(0.0, 0.5, (FRAMES, self.n))
        self.g = np.linspace(0.9, 0.6, self.n)
        self.sent = [np.zeros(self.n), np.zeros(self.n)]

    def frame(self, k: int) -> np.ndarray:
        y = self.g * (self.d[k] + self.sent[-2]) + self.noise[k]
        return (self.a @ y).reshape(self.shape).astype(np.float32)

    def read_dm(self, dm01: Stream) -> None:
        self.sent.append(self.m2c_pinv @ dm01.array.ravel().astype(np.float64))


def test_a_recorded_run_with_tracking_and_prediction_replays_bit_for_bit(shm, tmp_path, loop_config, procs,
                                                                          capsys):
    path, names = loop_config(input={"kind": "preprocessed"}, controller={"gain": 0.4},
                              safety={"trip_on_timeout": False, "divergence_frames": 0}, **TOOLS)
    ctl = tomllib.loads(path.read_text())["control"]
    plant = _Plant(path, names)
    loop = names["loop"]
    modeval, dm01, og = f"{loop}_modeval", f"{names['dm']}01", f"{loop}_og"
    _start_daemon(procs, path, plant.cam)
    for s in (modeval, dm01, og):
        Stream.open(s, timeout=30).close()
    snapshot = record_cli._daemon_snapshot(ctl["endpoint"])  # what `rtc record --control` stores
    assert snapshot["status"]["frames"] == 0 and snapshot["status"]["tools_config"]
    rec = Recorder(RecorderConfig(streams=(plant.cam.name, modeval, dm01, og), out=str(tmp_path / "sess"),
                                  events_endpoint=ctl["telemetry_endpoint"]))
    rec.manifest.daemon = snapshot
    rec.start()
    time.sleep(0.5)  # the telemetry subscription reaches the publisher (PUB drops what comes before)
    dm = Stream.open(dm01)
    fit = None
    for k in range(FRAMES):  # lockstep: each frame after the daemon's DM command for the previous one
        if k == FIT_AT:
            fit = request(ctl["endpoint"], {"cmd": "predictor", "action": "fit"}, timeout=30)
            assert fit["ok"] and fit["installed"], fit
        if k == ON_AT:
            assert request(ctl["endpoint"], {"cmd": "predictor", "action": "on"})["applied"]
        plant.cam.write(plant.frame(k))
        _seen(rec, [k + 1] * 3 + [0], timeout=20)
        plant.read_dm(dm)
    time.sleep(0.5)  # the last events reach the log
    rec.stop()
    dm.close()
    assert fit["summary"]["driven"] > 0, fit["summary"]  # the predictor drives modes: the test can tell
    status = request(ctl["endpoint"], {"cmd": "status"})
    assert status["og"]["tracking"] and status["og"]["windows"] >= 6 and status["predictor"]["enabled"]
    sess = Session(tmp_path / "sess")
    for name in (plant.cam.name, modeval, dm01):
        assert (sess.entry(name).frames_written, sess.entry(name).drops) == (FRAMES, 0), name
    assert sess.entry(og).frames_written >= 6  # the tracker's gains, one frame per window, recorded too
    kinds = [json.loads(line)["data"].get("kind") for line in (tmp_path / "sess" / "events.jsonl").read_text()
             .splitlines()]
    assert "predictor_fit" in kinds and "predictor" in kinds

    # the daemon runs on: integrator, tracker, ring and predictor state all moved on from the recorded start
    for k in range(RUN_ON):
        plant.cam.write(plant.frame(k))
        time.sleep(0.002)
    report = tmp_path / "report.json"
    rc = replay_cli.main([str(tmp_path / "sess"), "--stream", plant.cam.name, "--check", dm01, "--report",
                          str(report), "--control", ctl["endpoint"]])
    out = capsys.readouterr().out
    assert rc == 0, out
    d = json.loads(report.read_text())
    assert d["verdict"] == "PASS" and d["bit_exact"] and (d["compared"], d["missing"]) == (FRAMES, 0), d
    notes = " | ".join(d["daemon_state"]["notes"])
    assert "restarted the operator's tools" in notes and "2 control change(s)" in notes, notes

    # the same check without the recorded fit: the predictor switched on has nothing installed -> it fails
    events = tmp_path / "sess" / "events.jsonl"
    lines = [ln for ln in events.read_text().splitlines() if json.loads(ln)["data"].get("kind") != "predictor_fit"]
    events.write_text("\n".join(lines) + "\n")
    rc = replay_cli.main([str(tmp_path / "sess"), "--stream", plant.cam.name, "--check", dm01, "--report",
                          str(tmp_path / "nofit.json"), "--control", ctl["endpoint"]])
    out = capsys.readouterr().out
    assert rc == 1, out
    assert json.loads((tmp_path / "nofit.json").read_text())["verdict"] == "FAIL"
