"""Hardware-in-the-loop regression: compare a daemon's outputs on replayed inputs with the recorded outputs.

Where it sits: after a replay (:mod:`rtc.record.replay`) through a running daemon. The replayer wrote the
recorded WFS frames with new counters and kept ``new cnt0 -> recorded cnt0``; the daemon stamped each output with
the ``cnt0`` of the input that made it (``trigger_cnt0``); the recorded outputs carry the recorded input
``cnt0``. So each captured output is paired with the recorded output of the same input frame (``trigger``
linking), or, when either side carries no trigger stamps, by order.

Per element of the output (a mode of ``aol0_modeval``, an actuator of ``dm00disp01``) the report gives the
largest and the RMS deviation, and overall figures. A deterministic CPU engine must reproduce the recording
bit for bit (``tolerance = 0``, the default); FP16 or GPU engines are judged against a stated tolerance,
``|deviation| <= tolerance + rtol * rms(recorded)``.

Recorded outputs that the recorder caught up from a stream's circular buffer carry no trigger (ImageStreamIO's
buffer keeps counters and times only); they carry the input frame's ``atime``, which the daemon propagates, so
:func:`fill_triggers` finds their input frame by acquisition time.

A verdict is only about the engine when the daemon ran in the recorded state (``state="prepared"``: same
parameters, loop state, zeroed integrator, see :mod:`rtc.record.state`); otherwise a FAIL says so instead of
pointing at FP16 numerics.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["CheckReport", "compare_outputs", "pair_outputs", "fill_triggers"]


@dataclass(frozen=True)
class CheckReport:
    """Result of one HIL comparison."""

    stream: str
    """Output stream compared."""
    link: str
    """How outputs were paired: ``trigger`` or ``order``."""
    compared: int
    """Pairs of (captured, recorded) outputs compared."""
    missing: int
    """Replayed inputs whose recorded output has no captured counterpart (daemon skipped or timed out)."""
    unmatched: int
    """Captured outputs that pair with no recorded output (not made by a replayed frame)."""
    bit_exact: bool
    """Every compared output identical byte for byte."""
    max_abs: float
    """Largest absolute deviation over every element and frame (stream units: nm for modes, µm for DM)."""
    rms: float
    """RMS deviation over every element and frame."""
    rms_recorded: float
    """RMS of the recorded outputs (scale for ``rtol``)."""
    tolerance: float
    """Absolute tolerance (0 = bit-exact required)."""
    rtol: float
    """Tolerance relative to ``rms_recorded``."""
    per_element_max: tuple[float, ...]
    """Largest absolute deviation per element (mode or actuator, flattened C order)."""
    per_element_rms: tuple[float, ...]
    """RMS deviation per element."""
    passed: bool
    """The verdict."""
    reason: str
    """Why it failed (empty when passed)."""
    first_deviation: int = -1
    """Recorded output (0-based, in recorded order) of the first pair that differs (-1: none): where a replay
    of a stateful loop parted from the recording."""

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["verdict"] = "PASS" if self.passed else "FAIL"
        d["per_element_max"] = list(self.per_element_max)
        d["per_element_rms"] = list(self.per_element_rms)
        return d

    def text(self, worst: int = 5) -> str:
        lines = [
            f"HIL check {self.stream}: {'PASS' if self.passed else 'FAIL'}"
            + (f" ({self.reason})" if self.reason else ""),
            f"  compared {self.compared} outputs (linked by {self.link}), missing {self.missing}, "
            f"unmatched {self.unmatched}",
            f"  bit-exact {'yes' if self.bit_exact else 'no'}; max |dev| {self.max_abs:.6g}, rms dev {self.rms:.6g} "
            f"(recorded rms {self.rms_recorded:.6g}); tolerance {self.tolerance:g} + rtol {self.rtol:g}",
        ]
        if self.per_element_max and not self.bit_exact:
            order = np.argsort(self.per_element_max)[::-1][:worst]
            worst_txt = ", ".join(f"#{i}: max {self.per_element_max[i]:.3g} rms {self.per_element_rms[i]:.3g}"
                                  for i in order)
            lines.append(f"  worst elements: {worst_txt}")
        if self.first_deviation >= 0:
            lines.append(f"  first deviation at recorded output {self.first_deviation}")
        return "\n".join(lines)

    def save(self, path: Path) -> None:
        """Write the JSON report."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")


def pair_outputs(rec_trigger: np.ndarray, cap_trigger: np.ndarray, link: dict[int, int],
                 method: str = "auto") -> tuple[np.ndarray, np.ndarray, int, int, str]:
    """Pair captured outputs with recorded outputs.

    Parameters
    ----------
    rec_trigger : ndarray of uint64
        ``trigger_cnt0`` of each recorded output (recorded input ``cnt0``).
    cap_trigger : ndarray of uint64
        ``trigger_cnt0`` of each captured output (new input ``cnt0`` of the replay).
    link : dict
        New input ``cnt0`` -> recorded input ``cnt0``, from :class:`~rtc.record.replay.ReplayResult`.
    method : {"auto", "trigger", "order"}
        ``auto`` uses triggers when both sides carry them.

    Returns
    -------
    (cap_index, rec_index, missing, unmatched, method_used)
    """
    if method == "auto":
        # unstamped outputs (a daemon's start-up posts) carry trigger 0 and simply pair with nothing
        method = "trigger" if (link and np.any(rec_trigger != 0) and np.any(cap_trigger != 0)) else "order"
    if method == "order":
        n = min(len(rec_trigger), len(cap_trigger))
        idx = np.arange(n)
        return idx, idx, len(rec_trigger) - n, len(cap_trigger) - n, "order"
    rec_index: dict[int, int] = {}
    for j, t in enumerate(rec_trigger.tolist()):
        rec_index.setdefault(t, j)  # one output per input; keep the first if a frame was processed twice
    cap_i, rec_j, used = [], [], set()
    unmatched = 0
    for i, t in enumerate(cap_trigger.tolist()):
        j = rec_index.get(link.get(t, -1))
        if j is None or j in used:
            unmatched += 1
            continue
        used.add(j)
        cap_i.append(i)
        rec_j.append(j)
    replayed = {v for v in link.values() if v in rec_index}
    missing = len(replayed) - len(used)
    return np.asarray(cap_i, int), np.asarray(rec_j, int), missing, unmatched, "trigger"


def fill_triggers(rec_trigger: np.ndarray, rec_atime: np.ndarray, input_cnt0: np.ndarray,
                  input_atime: np.ndarray) -> tuple[np.ndarray, int]:
    """Recorded output triggers with the unstamped ones (0) found from their ``atime`` among the inputs'.

    Returns the filled copy and how many were filled. An ``atime`` that matches no input, or several, stays 0.
    """
    out = np.array(rec_trigger, dtype=np.uint64, copy=True)
    todo = np.flatnonzero(out == 0)
    if not len(todo) or not len(input_cnt0):
        return out, 0
    at = np.asarray(input_atime, np.int64)
    order = np.argsort(at, kind="stable")
    at_sorted = at[order]
    want = np.asarray(rec_atime, np.int64)[todo]
    lo = np.searchsorted(at_sorted, want, side="left")
    hi = np.searchsorted(at_sorted, want, side="right")
    unique = hi - lo == 1
    out[todo[unique]] = np.asarray(input_cnt0, np.uint64)[order[lo[unique]]]
    return out, int(unique.sum())


_STATE_HINTS = {
    "prepared": "with the daemon in the recorded state, so the engine or its numerics differ; give "
                "--tolerance/--rtol for an FP16 or GPU engine",
    "assumed": "the daemon's parameters were set, but the session has no snapshot of its integrator at the "
               "start (assumed zero): a recording that did not start from a fresh daemon differs for that reason",
    "unprepared": "the daemon's state was NOT set to the recorded one (--control none): another integrator "
                  "state, gain or loop state gives other outputs, so this says nothing about the engine yet",
}


def compare_outputs(stream: str, recorded: np.ndarray, rec_trigger: np.ndarray, captured: np.ndarray,
                    cap_trigger: np.ndarray, link: dict[int, int], *, tolerance: float = 0.0, rtol: float = 0.0,
                    method: str = "auto", allow_missing: bool = False, state: str = "prepared") -> CheckReport:
    """Compare captured daemon outputs with the recorded ones and give a verdict.

    Parameters
    ----------
    stream : str
        Output stream name (for the report).
    recorded : ndarray
        Recorded output frames ``(n_rec, *shape)``.
    rec_trigger : ndarray
        Their ``trigger_cnt0``.
    captured : ndarray
        Output frames captured during the replay ``(n_cap, *shape)``.
    cap_trigger : ndarray
        Their ``trigger_cnt0``.
    link : dict
        New input ``cnt0`` -> recorded input ``cnt0``.
    tolerance, rtol : float
        Pass when every ``|deviation| <= tolerance + rtol * rms(recorded)``; both 0 = bit-exact required.
    method : {"auto", "trigger", "order"}
        Pairing (see :func:`pair_outputs`).
    allow_missing : bool
        Pass even if some replayed inputs have no captured output (non-lockstep replays may skip frames).
    state : {"prepared", "assumed", "unprepared"}
        Whether the daemon was put into the recorded state (chooses the hint of a failure).
    """
    ci, rj, missing, unmatched, used = pair_outputs(rec_trigger, cap_trigger, link, method)
    n_el = int(np.prod(recorded.shape[1:])) if recorded.ndim > 1 else 1
    if len(ci) == 0:
        return CheckReport(stream, used, 0, missing, unmatched, False, float("nan"), float("nan"), float("nan"),
                           tolerance, rtol, (), (), False,
                           "no output could be paired: is the daemon running and reading the replayed stream?")
    cap = captured[ci].reshape(len(ci), n_el)
    rec = recorded[rj].reshape(len(rj), n_el)
    bit_exact = cap.tobytes() == rec.tobytes()
    dev = cap.astype(np.float64) - rec.astype(np.float64)
    absdev = np.abs(dev)
    per_max = absdev.max(axis=0)
    per_rms = np.sqrt(np.mean(dev**2, axis=0))
    max_abs = float(absdev.max())
    rms = float(np.sqrt(np.mean(dev**2)))
    rms_rec = float(np.sqrt(np.mean(rec.astype(np.float64) ** 2)))
    differs = np.flatnonzero(np.any(cap.view(np.uint8).reshape(len(ci), -1) != rec.view(np.uint8).reshape(
        len(rj), -1), axis=1)) if not bit_exact else np.zeros(0, np.int64)
    first = int(np.min(np.asarray(rj)[differs])) if differs.size else -1
    limit = tolerance + rtol * rms_rec
    reason = ""
    if not np.isfinite(dev).all():
        reason = "non-finite outputs differ"  # NaN on one side only (byte-equal NaNs count as exact)
    elif limit == 0 and not bit_exact:
        reason = f"not bit-exact (max |dev| {max_abs:.3g}) {_STATE_HINTS.get(state, _STATE_HINTS['prepared'])}"
    elif limit > 0 and max_abs > limit:
        reason = f"max |dev| {max_abs:.3g} > tolerance {limit:.3g}"
        if state != "prepared":
            reason += f"; {_STATE_HINTS[state]}"
    if bit_exact:
        reason = ""
    if not reason and missing and not allow_missing:
        reason = f"{missing} replayed frame(s) produced no output (use lockstep timing)"
    return CheckReport(
        stream=stream, link=used, compared=len(ci), missing=missing, unmatched=unmatched, bit_exact=bit_exact,
        max_abs=max_abs, rms=rms, rms_recorded=rms_rec, tolerance=tolerance, rtol=rtol,
        per_element_max=tuple(float(v) for v in per_max), per_element_rms=tuple(float(v) for v in per_rms),
        passed=not reason, reason=reason, first_deviation=first,
    )
