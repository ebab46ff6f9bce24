"""A shadow engine beside the loop's, and the bumpless hand-over between them.

**Shadow.** A second engine (the linear reconstructor beside the CNN, or a candidate model before a swap) runs on
the same camera frames *after* the DM post, off the latency path, with its own preprocessing. Its reconstruction
goes to ``<loop>_modeval_shadow``, and per-mode agreement with the loop's reconstruction (rms difference,
correlation) accumulates for ``rtc ctl status`` and the telemetry. When the shadow would make the loop miss its
next frame (its measured cost, added now, passes the frame's deadline), it is skipped and counted; so is a frame
the camera overwrote while the shadow read it.

**Bumpless hand-over.** At an engine switch the integrator state (the modal command) is kept: both engines
estimate the same modes, so the DM command itself does not move at the switch. What moves it is the first
update after it, ``gain * (y_new - y_old)`` through the M2C, where the two engines disagree on the same
wavefront. With both running on the same frames, that disagreement is known before the switch:
:func:`predicted_step_um` is the largest actuator step it would cause. Bumpless mode removes it: the mismatch
``y_old - y_new`` (the shadow's recent mean) is added to the new engine's output and ramped to zero over
``ramp_frames`` frames (:class:`HandoverRamp`). A switch whose step (ramped or not) would exceed the configured
bound is refused with the numbers.

The new engine's zero is not the old one's, so the DM must move in the end by the mismatch seen through the
loop, ``Delta = -G m / (leak + G g)`` per mode (``m = y_new - y_old``, ``G`` the controller's gain, ``g`` the
optical gain; ``-m / g`` without leak). A linear ramp of the measurement makes the integrator follow a ramp,
which it overshoots (its velocity response rings through the loop delay: 12 % at gain 0.4 and 2 frames), so
the ramp's weights are shaped (:func:`bumpless_profile`) so that, in the loop's model (integrator with leak,
the delay's command lags, the optical gains), the command moves by exactly ``Delta / ramp_frames`` a frame:
the largest DM step is the mismatch's ``1 / ramp_frames`` share, ``max |M2C Delta| / ramp_frames``
(:func:`handover_steps` predicts both the ramped and the plain switch's steps).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ShadowEngine", "HandoverRamp", "DmStepWatch", "predicted_step_um", "bumpless_profile", "handover_steps"]

_COST_SMOOTHING = 16  # the shadow's cost estimate: a running mean over ~16 runs


class ShadowEngine:
    """A second engine on the loop's frames, and its agreement with the loop's engine, per mode.

    Parameters
    ----------
    engine
        Any :class:`engines.Engine` of the loop's mode count.
    label : str
        Its name in ``status``.
    pre : engines.Preprocessor or None
        Its preprocessing (None: the frames are already the engine's input).
    """

    def __init__(self, engine, label: str, pre) -> None:
        self.engine, self.label, self.pre = engine, label, pre
        n = int(engine.n_modes)
        self.modeval = np.zeros(n, np.float32)
        self.x = np.zeros(tuple(engine.input_shape), np.float32)
        self.cost_ns = 0
        self.runs = self.skipped = self.overwritten = 0
        self.last_run_frame = -1  # the loop's frame of the last run (set by the loop)
        self._diff = np.zeros(n, np.float32)
        self._acc = np.zeros((5, n), np.float64)  # sums of a, b, a*a, b*b, a*b (a: loop's, b: shadow's)
        self._sq = np.zeros(n, np.float64)  # sum of (a - b)^2
        self._tmp = np.zeros(n, np.float64)
        self.recent_delta = np.zeros(n, np.float64)  # running mean of (a - b): the hand-over mismatch
        self._n = 0

    def would_miss(self, now_ns: int, deadline_ns: int) -> bool:
        """Whether running now would pass ``deadline_ns`` (the next frame's due time), by its measured cost."""
        return bool(self.cost_ns) and now_ns + self.cost_ns > deadline_ns

    def run(self, raw: np.ndarray, primary: np.ndarray) -> None:
        """Reconstruct ``raw`` and accumulate the agreement with the loop's ``primary`` modeval (the caller
        times the call and gives the cost to :meth:`note_cost`)."""
        self.preprocess(raw)
        self.reconstruct(primary)

    def preprocess(self, raw: np.ndarray) -> None:
        """The first half of :meth:`run`: ``raw`` into :attr:`x` (its preprocessing, or a copy), so that the
        caller can check the camera did not overwrite ``raw`` meanwhile; raises ``LowFluxError``."""
        if self.pre is not None:
            self.pre.run(raw, self.x)
        else:
            np.copyto(self.x, raw)

    def reconstruct(self, primary: np.ndarray) -> None:
        """The second half of :meth:`run`: the engine on :attr:`x`, and the agreement with ``primary``."""
        self.engine.run(self.x, out=self.modeval)
        self.runs += 1
        self._accumulate(primary, self.modeval)

    def note_cost(self, elapsed_ns: int) -> None:
        """The caller's measurement of the last :meth:`run` (preprocess + engine + statistics)."""
        c = self.cost_ns
        self.cost_ns = elapsed_ns if not c else (c * (_COST_SMOOTHING - 1) + elapsed_ns) // _COST_SMOOTHING

    def _accumulate(self, a: np.ndarray, b: np.ndarray) -> None:
        acc, t = self._acc, self._tmp
        np.add(acc[0], a, out=acc[0])
        np.add(acc[1], b, out=acc[1])
        np.multiply(a, a, out=t)
        np.add(acc[2], t, out=acc[2])
        np.multiply(b, b, out=t)
        np.add(acc[3], t, out=acc[3])
        np.multiply(a, b, out=t)
        np.add(acc[4], t, out=acc[4])
        np.subtract(a, b, out=self._diff)
        np.multiply(self._diff, self._diff, out=t)
        np.add(self._sq, t, out=self._sq)
        # the hand-over mismatch: a running mean of a - b over ~16 frames
        self.recent_delta *= 15.0 / 16.0
        self.recent_delta += self._diff / 16.0
        self._n += 1

    def reset_statistics(self) -> None:
        self._acc[:] = 0.0
        self._sq[:] = 0.0
        self._n = 0

    def agreement(self) -> dict:
        """Per-mode rms difference (nm) and correlation of the loop's and the shadow's reconstructions since the
        last reset, with a summary (median and worst)."""
        n = self._n
        if n == 0:
            return {"frames": 0}
        s_a, s_b, s_aa, s_bb, s_ab = self._acc / n
        var_a, var_b = np.maximum(s_aa - s_a**2, 0.0), np.maximum(s_bb - s_b**2, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = np.where((var_a > 0) & (var_b > 0), (s_ab - s_a * s_b) / np.sqrt(var_a * var_b), np.nan)
        rms = np.sqrt(self._sq / n)
        worst = int(np.nanargmax(rms)) if np.any(np.isfinite(rms)) else -1
        return {"frames": n, "rms_diff_nm": rms.astype(np.float32), "correlation": corr.astype(np.float32),
                "rms_diff_nm_total": float(np.sqrt(np.sum(self._sq) / n)),
                "correlation_median": float(np.nanmedian(corr)) if np.any(np.isfinite(corr)) else float("nan"),
                "worst_mode": worst, "runs": self.runs, "skipped": self.skipped, "overwritten": self.overwritten,
                "cost_us": self.cost_ns / 1e3}


def predicted_step_um(m2c: np.ndarray, gain_mult: np.ndarray, mismatch_nm: np.ndarray, ramp_frames: int = 1) -> float:
    """The largest DM actuator step (µm) the first update after a switch makes when the new engine reads
    ``mismatch_nm`` (``y_new - y_old``) off the old one's: ``max |M2C (gain*mult * mismatch)| / ramp_frames``."""
    step = np.dot(m2c, (gain_mult * mismatch_nm).astype(np.float32))
    return float(np.max(np.abs(step))) / max(int(ramp_frames), 1)


class DmStepWatch:
    """The measured side of a hand-over: the largest actuator step of the loop channel, frame by frame, for
    ``frames`` frames from the switch (the DM as posted, beside the predicted step).

    Parameters
    ----------
    loop_cmd : (n_act, n_act) array
        The loop channel before the switch (copied).
    frames : int
        Frames to watch; :meth:`result` then says ``first_step_um`` (the switch's frame), ``max_step_um`` (all
        watched frames) and ``typical_step_um`` (median over the last half: the loop's own frame-to-frame motion,
        the scale a step is judged against), and ``switch_step_um`` (:meth:`counterfactual`).
    """

    def __init__(self, loop_cmd: np.ndarray, frames: int) -> None:
        self.prev = np.array(loop_cmd, np.float32)
        self.frames = max(2, int(frames))
        self.steps: list[float] = []
        self._diff = np.empty_like(self.prev)
        self.switch_step_um: float | None = None

    def counterfactual(self, m2c: np.ndarray, gain_mult: np.ndarray, used_nm: np.ndarray, old_nm: np.ndarray) -> None:
        """The switch's own step, once, on the first frame the engine left ran on as the shadow: the DM
        difference between this frame's update and the one the old engine would have made from the same state
        on the same frame, ``max |M2C (gain_mult (used - old))|`` (``used``: the reconstruction the loop
        integrated, the ramp's share in it). Unlike the posted steps it holds nothing of the loop's own motion."""
        if self.switch_step_um is None:
            d = gain_mult.astype(np.float64) * (used_nm.astype(np.float64) - old_nm.astype(np.float64))
            self.switch_step_um = float(np.max(np.abs(m2c.astype(np.float64) @ d)))

    def note(self, loop_cmd: np.ndarray) -> bool:
        """One posted frame; True once ``frames`` were watched."""
        np.subtract(loop_cmd, self.prev, out=self._diff)
        self.steps.append(float(np.max(np.abs(self._diff))))
        np.copyto(self.prev, loop_cmd)
        return len(self.steps) >= self.frames

    def result(self) -> dict:
        s = np.asarray(self.steps)
        return {"first_step_um": float(s[0]), "max_step_um": float(s.max()),
                "typical_step_um": float(np.median(s[len(s) // 2:])), "frames_watched": len(s),
                "switch_step_um": self.switch_step_um}


class HandoverRamp:
    """The mismatch between two engines, added to the new one's output and ramped to zero (bumpless).

    Parameters
    ----------
    mismatch_nm : ndarray
        ``y_old - y_new`` on the same wavefront (the shadow's running mean).
    frames : int
        Frames over which the correction decays linearly to zero (>= 1); ignored with ``profile``.
    profile : (frames, n_modes) array, optional
        The weight of the mismatch at each frame, per mode (:func:`bumpless_profile`); default linear,
        ``1 - k / frames``.
    """

    def __init__(self, mismatch_nm: np.ndarray, frames: int = 1, profile: np.ndarray | None = None) -> None:
        self.mismatch = np.asarray(mismatch_nm, np.float32).copy()
        if profile is not None:
            profile = np.asarray(profile, np.float32)
            if profile.ndim != 2 or profile.shape[1] != self.mismatch.shape[0] or not len(profile):
                raise ValueError(f"ramp profile must be (frames >= 1, {self.mismatch.shape[0]}), got {profile.shape}")
            frames = len(profile)
        if frames < 1:
            raise ValueError(f"ramp frames must be >= 1, got {frames}")
        self.profile = profile
        self.frames = int(frames)
        self.k = 0
        self._out = np.zeros_like(self.mismatch)

    @property
    def done(self) -> bool:
        return self.k >= self.frames

    def apply(self, modeval: np.ndarray) -> None:
        """Add this frame's share of the mismatch to ``modeval`` (in place), then step the ramp."""
        if self.done:
            return
        if self.profile is None:
            np.multiply(self.mismatch, np.float32(1.0 - self.k / self.frames), out=self._out)
        else:
            np.multiply(self.mismatch, self.profile[self.k], out=self._out)
        np.add(modeval, self._out, out=modeval)
        self.k += 1


def _loop_terms(gain_mult, one_minus_leak, optical_gains):
    g_c = np.asarray(gain_mult, np.float64)
    leak = 1.0 - np.asarray(one_minus_leak, np.float64)
    g_o = np.broadcast_to(np.asarray(1.0 if optical_gains is None else optical_gains, np.float64), g_c.shape)
    den = leak + g_c * g_o
    moves = (g_c > 0) & (den > 0)
    final = np.where(moves, -g_c / np.where(moves, den, 1.0), 0.0)  # the command's final move per unit mismatch
    return g_c, leak, g_o, moves, final


def bumpless_profile(gain_mult: np.ndarray, one_minus_leak: np.ndarray, ramp_frames: int, lags: np.ndarray,
                     weights: np.ndarray, optical_gains: np.ndarray | None = None) -> np.ndarray:
    """The weights of the mismatch, per frame and mode, that make the command move linearly (module docstring).

    For a unit mismatch ``m`` the command is made to follow ``dc_k = Delta min(k + 1, N) / N`` (``N``
    ``ramp_frames``, ``Delta = -G / (leak + G g)``): the measurement fed to the integrator must then be
    ``dy_k = -(dc_k - (1 - leak) dc_{k-1}) / G``, and since the new engine reads ``g sum_q w_q dc_{k-lag_q} + m``
    the ramp adds ``-(1 + g sum_q w_q dc_{k-lag_q} - dy_k)`` times the mismatch ``y_new - y_old`` (that is,
    the returned weight times ``y_old - y_new``). The weights are exactly 0 from frame ``N + max lag`` on,
    where the profile ends. Modes without gain keep a weight of 0 (the integrator does not move them).

    Parameters
    ----------
    gain_mult, one_minus_leak : (n_modes,) arrays
        The controller's effective gain and ``1 - leak`` per mode.
    ramp_frames : int
    lags, weights : arrays
        The loop delay (:func:`~rtc.daemon.loop.og_tracker.command_lags`).
    optical_gains : (n_modes,) array, optional
        The optical gains of the loop's model (default 1).

    Returns
    -------
    float32 (ramp_frames + max lag, n_modes)
    """
    n_ramp = int(ramp_frames)
    if n_ramp < 1:
        raise ValueError(f"ramp frames must be >= 1, got {ramp_frames}")
    g_c, leak, g_o, moves, final = _loop_terms(gain_mult, one_minus_leak, optical_gains)
    top = int(np.max(lags))
    frames = n_ramp + top
    k = np.arange(-top - 1, frames)  # history first: dc_k = 0 for k < 0
    dc = final * (np.clip(k + 1, 0, n_ramp) / n_ramp)[:, None]  # (top + 1 + frames, n)
    off = top + 1  # row of k = 0
    safe = np.where(moves, g_c, 1.0)
    out = np.zeros((frames, len(g_c)))
    for j in range(frames):
        i = off + j
        dy = -(dc[i] - (1.0 - leak) * dc[i - 1]) / safe
        seen = sum(w * dc[i - lag] for lag, w in zip(np.asarray(lags).tolist(), np.asarray(weights).tolist()))
        out[j] = np.where(moves, 1.0 + g_o * seen - dy, 0.0)
    out[np.abs(out) < 1e-12] = 0.0
    return out.astype(np.float32)


def handover_steps(m2c: np.ndarray, mismatch_nm: np.ndarray, gain_mult: np.ndarray, one_minus_leak: np.ndarray,
                   lags: np.ndarray, weights: np.ndarray, *, ramp_frames: int = 0,
                   optical_gains: np.ndarray | None = None, settle: int = 200) -> dict:
    """The DM steps a switch would make, in the loop's model: plain (``ramp_frames`` 0) or bumpless.

    Plain: the integrator with leak, fed ``g sum_q w_q dc_{k-lag_q} + m``, simulated for ``settle`` frames; its
    first step is :func:`predicted_step_um`'s. Bumpless: ``max |M2C Delta| / ramp_frames`` a frame for
    ``ramp_frames`` frames.

    Returns
    -------
    dict
        ``max_step_um`` (the largest actuator step of any frame), ``total_um`` (the largest actuator move in
        all), ``frames`` (over which it moves).
    """
    m = np.asarray(mismatch_nm, np.float64)
    g_c, leak, g_o, _, final = _loop_terms(gain_mult, one_minus_leak, optical_gains)
    m2c64 = np.asarray(m2c, np.float64)
    total = float(np.max(np.abs(m2c64 @ (final * m)))) if m.size else 0.0
    if ramp_frames:
        return {"max_step_um": total / int(ramp_frames), "total_um": total, "frames": int(ramp_frames)}
    top = int(np.max(lags))
    hist = np.zeros((top + 1 + settle, len(m)))
    pairs = list(zip(np.asarray(lags).tolist(), np.asarray(weights).tolist()))
    worst = 0.0
    for j in range(settle):
        i = top + 1 + j
        y = g_o * sum(w * hist[i - lag] for lag, w in pairs) + m
        hist[i] = (1.0 - leak) * hist[i - 1] - g_c * y
        worst = max(worst, float(np.max(np.abs(m2c64 @ (hist[i] - hist[i - 1])))))
    return {"max_step_um": worst, "total_um": total, "frames": settle}
