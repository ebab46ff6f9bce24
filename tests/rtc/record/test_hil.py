""":class:`rtc.record.hil.DaemonState` against a fake control endpoint: the requests that put the daemon into
the recorded state, the recorded changes re-applied at their frames, and the refusals that stop a check."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from rtc.record.hil import (
    DEFAULT_CONTROL,
    DaemonRefused,
    DaemonState,
    DaemonUnprepared,
    HilVerdict,
)


class _Session:
    """What :func:`rtc.record.state.recorded_state` reads: the manifest's daemon snapshot and the events."""

    def __init__(self, daemon: dict, events: list[dict]) -> None:
        self.manifest = SimpleNamespace(daemon=daemon)
        self._events = events

    def events(self) -> list[dict]:
        return self._events


class _Daemon:
    """A control endpoint: status, params, get, set, zero; ``trip_on_set`` trips it on the next set."""

    def __init__(self, **params) -> None:
        self.params = params
        self.sent: list[dict] = []
        self.trips = 0
        self.applied = True
        self.trip_on_set = False

    def __call__(self, msg: dict, timeout: float = 30.0) -> dict:
        self.sent.append(msg)
        cmd = msg["cmd"]
        if cmd == "status":
            return {"ok": True, "n_modes": 6, "engine": "a.onnx", "trips": self.trips, "loop": self.params["loop"]}
        if cmd == "params":
            return {"ok": True, "params": [{"name": n} for n in self.params]}
        if cmd == "get":
            return {"ok": True, "value": self.params[msg["name"]]}
        if cmd == "set":
            self.params[msg["name"]] = msg["value"]
            self.trips += self.trip_on_set
            return {"ok": True, "applied": self.applied}
        return {"ok": True}


SNAPSHOT = {"status": {"frames": 0, "loop": True, "n_modes": 6, "engine": "a.onnx"},
            "params": {"gain": 0.3, "leak": 0.01}, "endpoint": "tcp://rec:1"}
CHANGE = {"topic": "param", "data": {"name": "gain", "old": 0.3, "new": 0.15, "frame": 5}}


def _route(daemon, asked=None):
    """The control transport of :class:`DaemonState`, to a fake daemon; the endpoints asked go to ``asked``."""
    def request(ep, msg, timeout=30.0):
        if asked is not None:
            asked.append(ep)
        return daemon(msg, timeout)
    return request


def _state(daemon, snapshot=SNAPSHOT, events=(CHANGE,), control=None, capture=None) -> DaemonState:
    return DaemonState(_Session(snapshot, list(events)), control, "aol0_dm01", capture, request=daemon)


def test_prepare_sets_what_differs_zeroes_and_reapplies_a_change_at_its_frame():
    daemon = _Daemon(gain=0.5, leak=0.01, loop=False)
    asked = []
    drains = []
    ds = _state(_route(daemon, asked), capture=SimpleNamespace(drain=lambda: drains.append(1)))
    assert ds.prepare() is None and ds.state == "prepared"
    assert set(asked) == {"tcp://rec:1"}                     # the endpoint the session recorded
    before = [m for m in daemon.sent if m["cmd"] not in ("status", "params", "get")]
    assert before == [{"cmd": "set", "name": "gain", "value": 0.3}, {"cmd": "zero", "tools": True},
                      {"cmd": "set", "name": "loop", "value": True}]
    assert drains == [1]                                     # the zero's DM post is not a replayed frame's
    assert any("set gain" in n for n in ds.notes) and any("zeroed the integrator" in n for n in ds.notes)
    daemon.sent.clear()
    ds.before_frame(4)
    assert daemon.sent == []                                 # not due yet
    ds.before_frame(5)
    assert daemon.sent[0] == {"cmd": "set", "name": "gain", "value": 0.15} and daemon.params["gain"] == 0.15
    assert ds.changes == [] and drains == [1, 1]
    assert ds.to_dict() == {"state": "prepared", "endpoint": "tcp://rec:1", "notes": ds.notes}


def test_a_change_the_daemon_did_not_apply_or_that_tripped_it_stops_the_replay():
    daemon = _Daemon(gain=0.3, leak=0.01, loop=True)
    ds = _state(_route(daemon))
    ds.prepare()
    daemon.applied = False
    with pytest.raises(DaemonRefused, match="did not apply it in time"):
        ds.before_frame(5)
    daemon.applied, daemon.trip_on_set = True, True
    ds = _state(_route(daemon))
    ds.prepare()
    with pytest.raises(DaemonRefused, match="tripped"):
        ds.before_frame(5)


def test_what_cannot_be_set_or_reached_is_unprepared_and_none_leaves_the_daemon_alone():
    other = dict(SNAPSHOT, status=dict(SNAPSHOT["status"], n_modes=8))
    with pytest.raises(DaemonUnprepared, match="^refused: the daemon cannot be put .* 6 modes, the recording 8"):
        _state(_route(_Daemon(gain=0.3, leak=0.01, loop=True)), snapshot=other).prepare()

    def busy(msg, timeout):  # answers status, refuses the rest
        return {"ok": True, "n_modes": 6, "trips": 0} if msg["cmd"] == "status" else {"ok": False, "error": "busy"}

    with pytest.raises(DaemonUnprepared, match="^refused: the daemon refused params : busy"):
        _state(_route(busy)).prepare()

    def unreachable(msg, timeout):
        raise TimeoutError("no reply in 5 s")

    with pytest.raises(DaemonUnprepared, match="cannot reach .* --control none"):
        _state(_route(unreachable)).prepare()
    daemon = _Daemon(gain=0.5, leak=0.01, loop=False)
    ds = _state(_route(daemon), control="none")
    assert "not checked nor set" in ds.prepare() and daemon.sent == [] and ds.state == "unprepared"
    assert DaemonState(_Session({}, []), None, "x", request=daemon).endpoint == DEFAULT_CONTROL


def test_verdict_joins_the_report_the_replay_and_the_daemon_state():
    report = SimpleNamespace(passed=False, text=lambda: "FAIL x", to_dict=lambda: {"verdict": "FAIL"})
    replay = SimpleNamespace(to_dict=lambda: {"timing": "lockstep"})
    ds = DaemonState(_Session({}, []), "none", "x", request=_route(_Daemon()))
    ds.notes = ["a", "b"]
    v = HilVerdict(report, replay, ds, "/s")
    assert not v.passed and v.text() == "FAIL x\n  daemon: a\n  daemon: b"
    assert v.to_dict() == {"verdict": "FAIL", "session": "/s", "replay": {"timing": "lockstep"},
                           "daemon_state": {"state": "unprepared", "endpoint": "none", "notes": ["a", "b"]}}
