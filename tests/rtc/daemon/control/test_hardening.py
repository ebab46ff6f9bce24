"""Silent misconfiguration and local denial of service: endpoints are validated (config and flags), an input whose
reader slots are all taken is waited for (the PIDs named) instead of ending the daemon, reads are answered at
once whatever the loop and the change requests are doing, a secret key open to others is refused, and ``zero``
over the control socket answers a failed DM post."""

from __future__ import annotations

import os
import sys
import threading
import time

import numpy as np
import pytest
import zmq

from conftree import ConfigError
from rtc.cli import ctl
from rtc.cli import run as run_cli
from rtc.daemon.control.auth import load_keys
from rtc.daemon.loop import RtcLoop
from rtc.daemon.process.config import endpoint_problem, load_loop_config
from rtc.errors import DaemonConfigError
from streams import Stream, StreamReader, stream_path
from tests._util import wait_until as _wait
from tests.rtc.daemon.control.test_server import run_daemon


# ---------------------------------------------------------------- endpoints
@pytest.mark.parametrize("endpoint,why", [
    ("tcp://127.0.0.1:99999", "port '99999' is not a number from 1 to 65535"),
    ("tcp://127.0.0.1:0", "port '0' is not a number from 1 to 65535"),
    ("tcp://127.0.0.1:*", "port '*' is not a number"),
    ("tcp://127.0.0.1", "tcp needs HOST:PORT"),
    ("udp://127.0.0.1:5560", "scheme 'udp' is not one of tcp, ipc, inproc"),
    ("127.0.0.1:5560", "not an endpoint"),
    ("ipc://", "ipc needs a socket path"),
    ("ipc:///" + "x" * 120, "longer than the 107 a Unix socket holds"),
])
def test_a_bad_endpoint_is_refused_naming_the_key(loop_config, endpoint, why):
    path, _ = loop_config(control={"endpoint": endpoint})
    with pytest.raises(ConfigError, match="control.endpoint: .*" + why.replace("*", r"\*").replace("(", r"\(")):
        load_loop_config(path)
    assert endpoint_problem("tcp://127.0.0.1:5560") == "" and endpoint_problem("ipc:///tmp/a.ctl") == ""


def test_a_bad_telemetry_endpoint_is_refused_and_empty_disables_it(loop_config):
    path, _ = loop_config(control={"telemetry_endpoint": "tcp://127.0.0.1:70000"})
    with pytest.raises(ConfigError, match="control.telemetry_endpoint: 'tcp://127.0.0.1:70000': port"):
        load_loop_config(path)
    path, _ = loop_config(control={"telemetry_endpoint": ""})
    assert load_loop_config(path).control.telemetry_endpoint == ""


def test_the_endpoint_flags_are_checked(loop_config, capsys):
    path, _ = loop_config()
    assert run_cli.main([str(path), "--endpoint", "tcp://127.0.0.1:99999"]) == 1
    assert "rtc run: --endpoint 'tcp://127.0.0.1:99999': port '99999'" in capsys.readouterr().err
    assert ctl.main(["--endpoint", "tcp://127.0.0.1:99999", "ping"]) == 2
    assert "rtc ctl: --endpoint 'tcp://127.0.0.1:99999': port '99999'" in capsys.readouterr().err


# ---------------------------------------------------------------- reader slots
def test_an_input_whose_reader_slots_are_taken_is_waited_for(loop_config, kit):
    path, names = loop_config(input={"open_timeout_s": 1.0})
    cam = Stream.create(names["cam"], kit.frame_shape, np.float32, nb_sem=2)
    idle = [StreamReader(names["cam"]) for _ in range(2)]  # every slot held by a live reader
    loop = RtcLoop(load_loop_config(path))
    loop.open_streams()  # no exception: the input counts as lost
    stop = threading.Event()
    th = threading.Thread(target=loop.run, kwargs={"stop": stop}, daemon=True)
    th.start()
    try:
        assert "all 2 semaphore slots have live readers" in loop.input_lost
        assert f"PIDs [{os.getpid()}]" in loop.input_lost
        assert loop.status()["input_state"].startswith("lost: ")
        idle[0].close()  # a slot frees: the loop attaches (it retries at a low rate)
        assert _wait(lambda: not loop.input_lost, 10.0)
        n = loop.timer.frames
        t0 = time.monotonic()
        while loop.timer.frames <= n:
            assert time.monotonic() - t0 < 10, "no frame processed after the input came back"
            cam.write(kit.reference_raw)
            time.sleep(0.01)
    finally:
        stop.set()
        th.join(5)
        loop.shutdown()
        idle[1].close()
        cam.close()


# ---------------------------------------------------------------- reads at once
@pytest.fixture
def daemon(loop_config, camera, kit):
    yield from run_daemon(loop_config, camera, kit)


def _req(endpoint: str, timeout_ms: int = 10000) -> zmq.Socket:
    s = zmq.Context.instance().socket(zmq.REQ)
    s.setsockopt(zmq.RCVTIMEO, timeout_ms)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(endpoint)
    return s


def test_reads_are_answered_without_waiting_for_a_frame_boundary(daemon, monkeypatch):
    loop, call, cfg = daemon
    waits = []
    real = loop.wait_frame_boundary

    def recorded(timeout):
        caller = sys._getframe(2).f_code.co_name  # the server's method that asked for the boundary
        if caller != "_iteration":  # the telemetry snapshot's own wait
            waits.append(caller)
        return real(timeout)
    monkeypatch.setattr(loop, "wait_frame_boundary", recorded)
    for msg in ({"cmd": "ping"}, {"cmd": "status"}, {"cmd": "stats"}, {"cmd": "params"}, {"cmd": "trips"},
                {"cmd": "get", "name": "gain"}, {"cmd": "get", "name": "telemetry_hz"}):
        assert call(msg)["ok"], msg
    assert waits == []
    assert call({"cmd": "set", "name": "gain", "value": 0.4})["applied"]
    assert len(waits) == 1  # a change acts at a frame boundary


def test_a_ping_is_answered_while_a_change_waits(daemon):
    loop, call, cfg = daemon
    release, entered = threading.Event(), threading.Event()
    original = call.server.commands.cmd_set

    def slow_set(msg):  # a change that takes as long as the test wants
        entered.set()
        release.wait(30)
        return original(msg)
    call.server.commands.cmd_set = slow_set
    changer = _req(cfg.control.endpoint, 30000)
    try:
        from rtc.daemon.control.wire import pack, unpack

        changer.send(pack({"cmd": "set", "name": "gain", "value": 0.2}))
        assert entered.wait(10)
        assert call({"cmd": "ping"})["ok"]  # the control thread is not the one waiting
        assert call({"cmd": "status"})["ok"]
        release.set()
        assert unpack(changer.recv())["applied"]
        assert loop.controller.gain == 0.2
    finally:
        release.set()
        changer.close()


# ---------------------------------------------------------------- zero over the socket
def test_zero_over_the_socket_answers_a_failed_dm_post(loop_config, camera, kit):
    _, names = loop_config()
    sim = Stream.create(names["dm"], (5, 5), np.float32)  # the DM stream of another process
    gen = run_daemon(loop_config, camera, kit)
    loop, call, cfg = next(gen)
    try:
        assert call({"cmd": "zero"}) == {"ok": True, "applied": True, "tools": False}
        os.truncate(stream_path(names["dm"]), 1000)
        reply = call({"cmd": "zero"})
        assert reply["ok"] is False and reply["type"] == "OutputError"
        assert "DM post failed" in reply["error"] and names["dm"] in reply["error"]
    finally:
        next(gen, None)  # the rest of run_daemon: everything stopped
        sim.close()


# ---------------------------------------------------------------- secret keys
@pytest.mark.skipif(not zmq.has("curve"), reason="libzmq without CURVE")
def test_a_secret_key_readable_by_others_is_refused_with_the_fix(tmp_path, capsys):
    assert ctl.main(["keygen", str(tmp_path), "server"]) == 0
    secret = tmp_path / "server.key_secret"
    assert load_keys(secret, "control.curve_secret_key_file", need_secret=True)[1]
    os.chmod(secret, 0o644)
    with pytest.raises(DaemonConfigError, match=rf"control.curve_secret_key_file: secret key file {secret} has mode "
                                                rf"0644: .*chmod 600 {secret}"):
        load_keys(secret, "control.curve_secret_key_file", need_secret=True)
    assert load_keys(tmp_path / "server.key", "--server-key", need_secret=False)[0]  # public keys: any mode
