"""The daemon's state of a recording, and the plan that puts a live daemon into it before a HIL check.

Where it sits: ``rtc record --control EP`` stores a snapshot of the daemon at the start (``status`` and every
parameter value) in the manifest (``daemon``) and in ``events.jsonl`` (topic ``state``); the daemon's telemetry
adds every change during the recording (topics ``param`` and ``event``, each stamped with the daemon's frame
count). Before ``rtc replay --check`` compares outputs, :func:`plan` turns that into requests for the live
daemon (the parameters as they were at the first recorded frame, the loop state, a zeroed integrator) and the
changes to re-apply at their recorded frames, or into refusals that say what differs and cannot be set (another
engine, another mode count, a recording that did not start from a known integrator state).

Nothing here talks to the daemon: the requests are sent by :mod:`rtc.record.hil` through the transport ``rtc replay`` gives it
(:func:`rtc.client.request`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rtc.record.session import Session

__all__ = ["RecordedState", "Change", "Plan", "recorded_state", "plan", "STATELESS_OUTPUTS", "same_value"]

# Parameters the HIL check restores; telemetry_hz and safety thresholds do not change the outputs of a clean run.
RESTORED = ("gain", "leak", "mult", "limit", "gain_factors", "leak_factors", "mult_factors", "limit_factors",
            "zeropoint", "dark", "reference", "image_norm", "flux_min", "safety", "max_modes_at_limit")
# Output name suffixes that depend only on the current frame (and the preprocessing), not on the integrator.
STATELESS_OUTPUTS = ("_modeval",)


@dataclass(frozen=True)
class Change:
    """One control change during the recording, re-applied at the same frame of the replay."""

    index: int
    """Replay position: applied before the ``index``-th recorded input frame (0-based) is written."""
    request: dict
    """The control request (``{"cmd": "set", ...}``, ``{"cmd": "zero"}``, ``{"cmd": "step", "n": N}``)."""
    text: str
    """What it is, for the operator."""


@dataclass
class RecordedState:
    """What the session knows of the daemon's state at its first recorded frame and after."""

    snapshot: bool
    """The recorder took a snapshot (``rtc record --control``)."""
    params: dict = field(default_factory=dict)
    """Parameter values at the start (from the snapshot, else the ``old`` value of each first change)."""
    loop: bool | None = None
    """Loop closed at the start (None: unknown)."""
    engine: str = ""
    """Engine label at the start ('' unknown)."""
    n_modes: int = 0
    """Mode count (0 unknown)."""
    frames_at_start: int = -1
    """Frames the daemon had processed when the recording started (-1 unknown; 0: a fresh daemon)."""
    events: list = field(default_factory=list)
    """``(daemon frame, topic, data)`` of every control change and loop event during the recording."""
    endpoint: str = ""
    """Control endpoint the snapshot came from."""
    tools_config: str = ""
    """The daemon's ``tools_config`` digest ('' unknown): how its operator's tools were configured."""

    @property
    def integrator_known_zero(self) -> bool:
        """The integrator was zero at the first recorded frame: a fresh daemon, or the loop open and zeroed."""
        return self.frames_at_start == 0


def recorded_state(session: Session) -> RecordedState:
    """Read the daemon snapshot and the control changes of ``session``."""
    d = session.manifest.daemon or {}
    status = d.get("status", {}) if isinstance(d, dict) else {}
    st = RecordedState(snapshot=bool(d), params=dict(d.get("params", {})) if d else {},
                       loop=status.get("loop"), engine=str(status.get("engine", "")),
                       n_modes=int(status.get("n_modes", 0) or 0), frames_at_start=int(status.get("frames", -1)),
                       endpoint=str(d.get("endpoint", "")) if d else "",
                       tools_config=str(status.get("tools_config", "") or ""))
    for ev in session.events():
        topic, data = ev.get("topic"), ev.get("data")
        if topic not in ("param", "event") or not isinstance(data, dict):
            continue
        frame = int(data.get("frame", -1)) if isinstance(data.get("frame", -1), (int, float)) else -1
        st.events.append((frame, topic, data))
        if topic == "param" and not st.snapshot:
            name = data.get("name")
            if name == "loop":
                st.loop = bool(data.get("old")) if st.loop is None else st.loop
            elif isinstance(name, str) and name not in st.params and "old" in data:
                st.params[name] = data["old"]  # its value before the first change = at the start
    return st


def same_value(a: object, b: object) -> bool:
    """Equal as the daemon stores them (float32 arrays, floats)."""
    if isinstance(a, (list, tuple, np.ndarray)) or isinstance(b, (list, tuple, np.ndarray)):
        try:
            x, y = np.asarray(a, np.float32), np.asarray(b, np.float32)
        except (TypeError, ValueError):
            return False
        return x.shape == y.shape and np.array_equal(x, y)
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b or a == b
    try:
        return float(a) == float(b)
    except (TypeError, ValueError):
        return a == b


def _value(v: object) -> object:
    """A parameter value as a request carries it (arrays as float32 numpy arrays, not nested lists)."""
    if isinstance(v, (list, tuple)):
        return np.asarray(v, np.float32)
    return v


@dataclass
class Plan:
    """What to do to the live daemon before and during the replay."""

    before: list = field(default_factory=list)
    """Requests to send before the first frame, in order."""
    changes: list = field(default_factory=list)
    """:class:`Change` s at their replay positions."""
    refusals: list = field(default_factory=list)
    """Why the check cannot reproduce the recording (empty: go)."""
    notes: list = field(default_factory=list)
    """What was set or assumed, for the report."""


def plan(rec: RecordedState, daemon_status: dict, daemon_params: dict, checked: str) -> Plan:
    """The requests that put the daemon into the recorded state, or the refusals.

    Parameters
    ----------
    rec : RecordedState
        From :func:`recorded_state`.
    daemon_status : dict
        The live daemon's ``status`` reply.
    daemon_params : dict
        The live daemon's parameter values (name -> value).
    checked : str
        The output stream compared (``aol0_modeval`` needs no integrator state).
    """
    p = Plan()
    stateless = checked.endswith(STATELESS_OUTPUTS)
    if rec.n_modes and int(daemon_status.get("n_modes", 0)) != rec.n_modes:
        p.refusals.append(f"the daemon has {daemon_status.get('n_modes')} modes, the recording {rec.n_modes}")
    if rec.engine and daemon_status.get("engine") != rec.engine:
        p.refusals.append(f"the daemon runs engine {daemon_status.get('engine')!r}, the recording ran "
                          f"{rec.engine!r}: swap to it first (rtc ctl swap), or compare with --tolerance/--rtol "
                          f"as a new-engine check")
    for name, value in sorted(rec.params.items()):
        if name not in RESTORED:
            continue
        if name not in daemon_params:
            p.refusals.append(f"parameter {name!r} was recorded but the daemon has none (another input kind?)")
            continue
        if not same_value(daemon_params[name], value):
            p.before.append({"cmd": "set", "name": name, "value": _value(value)})
            p.notes.append(f"set {name} to its recorded value")
    live_tools = str(daemon_status.get("tools_config", "") or "")
    if not stateless and rec.tools_config and live_tools != rec.tools_config:
        p.refusals.append(f"the daemon's operator tools are configured otherwise than the recorded daemon's "
                          f"([og_tracking], [modal_gains], [predictor]: digest {live_tools or 'none'}, recorded "
                          f"{rec.tools_config}): run it with the recorded loop config")
    if not stateless:
        if rec.integrator_known_zero:
            p.before.append({"cmd": "zero", "tools": True})
            p.notes.append("zeroed the integrator and restarted the operator's tools as configured (the recording "
                           "started from a fresh daemon)")
        elif rec.snapshot:
            p.refusals.append(f"the recording started after the daemon had run {rec.frames_at_start} frames: its "
                              f"integrator state at the first recorded frame was not recorded, so {checked} "
                              f"cannot be reproduced; record from a freshly started daemon, or check the "
                              f"reconstruction (<loop>_modeval), which depends on no state")
        else:
            p.before.append({"cmd": "zero"})
            p.notes.append("zeroed the integrator, ASSUMING the recording started from a fresh daemon (the session "
                           "has no daemon snapshot: record with 'rtc record --control ENDPOINT' to know)")
    if rec.loop is not None and bool(daemon_params.get("loop", daemon_status.get("loop"))) != bool(rec.loop):
        p.before.append({"cmd": "set", "name": "loop", "value": bool(rec.loop)})
        p.notes.append(f"loop {'closed' if rec.loop else 'opened'} as recorded")
    _changes(rec, p)
    return p


# The tools' events a replay re-applies: optical-gain tracking on/off, the predictor on/off and its fits (each
# recorded with the fit installed, which the replay installs again: the POL ring it was fitted on is not recorded)
_TOOL_EVENTS = ("og", "predictor", "predictor_fit")


def _tool_request(data: dict) -> dict | None:
    kind = data["kind"]
    if kind == "og":
        return {"cmd": "og", "action": "on" if data.get("tracking") else "off"}
    if kind == "predictor":
        return {"cmd": "predictor", "action": "on" if data.get("enabled") else "off"}
    fit = data.get("fit")
    if not isinstance(fit, dict):
        return None
    return {"cmd": "predictor", "action": "install",
            "fit": {k: np.asarray(v, np.float64) if isinstance(v, list) else v for k, v in fit.items()}}


def _changes(rec: RecordedState, p: Plan) -> None:
    """Control changes during the recording, placed by the daemon's frame count at the recording start."""
    todo = []
    for frame, topic, data in rec.events:
        if topic == "param" and data.get("name") in (*RESTORED, "loop"):
            todo.append((frame, {"cmd": "set", "name": data["name"], "value": _value(data.get("new"))},
                         f"set {data['name']}"))
        elif topic == "event" and data.get("kind") in ("zero", "step"):
            req = ({"cmd": "zero", "tools": bool(data.get("tools", False))} if data["kind"] == "zero"
                   else {"cmd": "step", "n": int(data.get("n", 1))})
            todo.append((frame, req, data["kind"]))
        elif topic == "event" and data.get("kind") in _TOOL_EVENTS:
            req = _tool_request(data)
            if req is None:
                p.refusals.append(f"the {data['kind']} event at daemon frame {frame} does not say what it set (a "
                                  "daemon that did not record its fits): the replay cannot re-apply it")
                continue
            todo.append((frame, req, f"{req['cmd']} {req['action']}"))
        elif topic == "event" and data.get("kind") in ("swap", "trip", "fallback", "handover"):
            p.refusals.append(f"the recording has a {data['kind']} at daemon frame {frame} "
                              f"({data.get('engine') or data.get('reason') or ''}): a replay cannot re-create it; "
                              f"check a session recorded without one")
    if not todo:
        return
    if rec.frames_at_start < 0:
        p.refusals.append(f"the events log has {len(todo)} control change(s) during the recording but no daemon "
                          f"snapshot to place them at their frames (record with 'rtc record --control ENDPOINT')")
        return
    for frame, req, text in todo:
        # the change was emitted after it applied, at the boundary before daemon frame `frame` + 1
        index = max(0, frame - rec.frames_at_start)
        p.changes.append(Change(index, req, f"{text} before recorded frame {index}"))
    p.notes.append(f"{len(p.changes)} control change(s) of the recording re-applied at their frames")
