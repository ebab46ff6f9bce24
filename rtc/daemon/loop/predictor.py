"""Predictive control beside the integrator: per-mode predictors of the disturbance at the loop's delay.

Where it sits: after :class:`~rtc.daemon.loop.modal_gains.PseudoOpenLoop` and beside
:class:`~rtc.daemon.loop.controller.ModalController`. :meth:`Predictor.fit` (at a window end, off the frame path)
fits each mode from a window of pseudo-open-loop (POL) data and checks it on held-out frames; per frame,
:meth:`Predictor.predict` takes the frame's POL sample and returns the modal command that cancels the predicted
disturbance, ``c_k = -P_k``, on the modes it drives (:attr:`Predictor.active`); the other modes stay on the
integrator (:meth:`Predictor.merge` writes the predictor's modes into the controller's command).

The target. The command computed from frame k reaches exposure ``k + lag_q`` with weight ``w_q`` (the loop delay,
:func:`~rtc.daemon.loop.og_tracker.command_lags`; 1.5 frames from mid-exposure = exposure k + 2 alone), so the
predictor estimates ``sum_q w_q pol_{k + lag_q}`` from ``pol_k, pol_{k-1}, ...``. Persistence (``P_k = pol_k``)
is the implicit model of an integrator of gain 1 on POL data.

Methods (pyRTC 2.1's, fitted to this loop):

- ``ls``: a least-squares filter over the last ``order`` samples, ridge-regularised (``ridge`` times the mean
  diagonal of the normal matrix);
- ``kalman``: an AR(2) model of the disturbance (least squares on the POL's lagged products with the noise
  variance, the PSD's high-frequency floor, taken off lag 0; roots pulled inside ``max_root``) and its
  steady-state Kalman filter (white measurement noise of that variance), predicting ``lag`` steps ahead;
- ``best``: both, and per mode the one with the smaller held-out error.

Check and fallback. The last ``holdout`` of the window is not used for the fit. On it, each mode's predictor
error (the residual the WFS would measure) is compared with persistence and with the integrator at its best
gain of ``integrator_gains`` (the integrator run on the same POL data through the delay). A mode is driven by
the predictor only when its filter keeps the loop stable for optical-gain errors up to ``og_margin`` (a wrong
``g`` in the POL feeds the command back: closed-loop characteristic ``1 + beta F(z) D(z)`` with
``beta = g / g_est - 1``) and its error is below ``(1 - margin)`` times the integrator's; otherwise it falls
back to the integrator, and :class:`FitReport` says why.

Per-frame work is preallocated; fitting allocates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from conftree import ConfigError, bounds, choices
from rtc.daemon.loop.modal_gains import noise_floor, welch_psd
from rtc.daemon.loop.og_tracker import command_lags

__all__ = ["PredictorConfig", "FitReport", "Predictor", "closed_loop_stable"]

_METHODS = ("ls", "kalman", "best")


@dataclass(frozen=True)
class PredictorConfig:
    """Predictor fit and checks (off by default)."""

    enabled: bool = False
    """Drive the modes whose predictor passed the checks; off: every mode stays on the integrator."""
    method: str = field(default="ls", metadata=choices(*_METHODS))
    """``ls`` (least squares over ``order`` samples), ``kalman`` (AR(2) + steady-state Kalman) or ``best``."""
    order: int = field(default=8, metadata=bounds(1, 64))
    """Past samples of the least-squares filter."""
    ridge: float = field(default=1e-3, metadata=bounds(0.0))
    """Ridge weight, relative to the mean diagonal of the normal matrix."""
    holdout: float = field(default=0.25, metadata=bounds(0.05, 0.9))
    """Fraction of the window (its end) held out to check the fit."""
    margin: float = field(default=0.05, metadata=bounds(0.0, 0.9))
    """The predictor must beat the best integrator's held-out error by this fraction to be used."""
    og_margin: float = field(default=0.3, metadata=bounds(0.0, 0.99))
    """The loop with the predictor must stay stable for optical-gain errors up to this fraction."""
    integrator_gains: tuple[float, ...] = field(default=tuple(round(0.05 * i, 2) for i in range(1, 20)),
                                                metadata=bounds(0.0, 2.0, lo_open=True))
    """Gains of the integrator the predictor is compared with (the best on held-out data counts)."""
    max_root: float = field(default=0.999, metadata=bounds(0.0, 1.0, lo_open=True))
    """AR(2) roots are pulled inside this radius (``kalman``)."""
    noise_segment: int = field(default=256, metadata=bounds(16))
    """Welch segment of the noise floor (``kalman``)."""
    delay_frames: float = field(default=1.5, metadata=bounds(0.0, 20.0))
    """Loop delay from mid-exposure, frames (:func:`~rtc.daemon.loop.og_tracker.command_lags`)."""
    substeps: int = field(default=2, metadata=bounds(1, 64))
    """Sub-steps per exposure of the delay model."""

    def __post_init__(self) -> None:
        if self.method not in _METHODS:
            raise ConfigError(f"predictor.method: must be one of {', '.join(_METHODS)}, got {self.method!r}")
        if not self.integrator_gains:
            raise ConfigError("predictor.integrator_gains: give at least one gain")


@dataclass(frozen=True)
class FitReport:
    """One fit, per mode (arrays (n_modes,) unless said); rms errors are of the held-out residual, nm.

    Attributes
    ----------
    method : tuple of str
        What drives each mode: ``"ls"``, ``"kalman"`` or ``"integrator"`` (the fallback).
    reason : tuple of str
        Why a mode falls back (empty for a driven mode).
    active : bool
        Driven by the predictor.
    stable : bool
        The chosen filter (or the better of those tried) keeps the loop stable within ``og_margin``.
    coefficients : float64 (n_modes, order)
        Least-squares filter, newest sample first (0 where not fitted).
    ar2 : float64 (n_modes, 2)
        AR(2) coefficients ``(a1, a2)`` after the roots were pulled in (``kalman``; NaN where not fitted).
    kalman_gain : float64 (n_modes, 2)
        Steady-state Kalman gain (NaN where not fitted).
    err_ls_nm, err_kalman_nm : float64
        Held-out error of each method (NaN where not fitted).
    err_predictor_nm : float64
        Of the method chosen (or the better one tried, for a mode that falls back).
    err_persistence_nm : float64
    err_integrator_nm : float64
        Of the integrator at its best gain on the held-out frames, ``integrator_gain``.
    integrator_gain : float64
    frames_fit, frames_held_out : int
    """

    method: tuple[str, ...]
    reason: tuple[str, ...]
    active: np.ndarray
    stable: np.ndarray
    coefficients: np.ndarray
    ar2: np.ndarray
    kalman_gain: np.ndarray
    err_ls_nm: np.ndarray
    err_kalman_nm: np.ndarray
    err_predictor_nm: np.ndarray
    err_persistence_nm: np.ndarray
    err_integrator_nm: np.ndarray
    integrator_gain: np.ndarray
    frames_fit: int
    frames_held_out: int

    def table(self) -> list[dict]:
        """One row per mode: ``mode``, ``method``, ``stable``, ``err_predictor_nm``, ``err_persistence_nm``,
        ``err_integrator_nm``, ``integrator_gain``, ``reason``."""
        def r(x):
            return None if not np.isfinite(x) else round(float(x), 4)
        return [{"mode": i, "method": m, "stable": bool(s), "err_predictor_nm": r(p), "err_persistence_nm": r(q),
                 "err_integrator_nm": r(g), "integrator_gain": r(k), "reason": why}
                for i, (m, s, p, q, g, k, why) in enumerate(zip(self.method, self.stable, self.err_predictor_nm,
                                                                self.err_persistence_nm, self.err_integrator_nm,
                                                                self.integrator_gain, self.reason))]

    def summary(self) -> dict:
        """For status: modes driven per method, fallbacks, and the summed held-out errors (rss, nm)."""
        act = self.active
        def rss(x):
            return round(float(np.sqrt(np.sum(np.where(np.isfinite(x), x, 0.0) ** 2))), 3)
        best = np.where(act, self.err_predictor_nm, self.err_integrator_nm)
        return {"driven": int(act.sum()), "ls": self.method.count("ls"), "kalman": self.method.count("kalman"),
                "integrator": self.method.count("integrator"), "err_with_predictor_nm": rss(best),
                "err_integrator_nm": rss(self.err_integrator_nm), "err_persistence_nm": rss(self.err_persistence_nm),
                "frames_fit": self.frames_fit, "frames_held_out": self.frames_held_out}


    # ------------------------------------------------------------------ the wire and the record
    def to_wire(self) -> dict:
        """What installs this fit elsewhere (:meth:`from_wire`): the method per mode as codes (0 integrator, 1
        ``ls``, 2 ``kalman``) and every array in float64 (``frames_fit``, ``frames_held_out`` as ints). The
        ``predictor_fit`` event carries it, so a replay installs the very fit the recorded run used."""
        return {"method": np.array([_CODES[m] for m in self.method], np.int8), "active": self.active.copy(),
                "stable": self.stable.copy(), **{k: np.asarray(getattr(self, k), np.float64) for k in _WIRE_ARRAYS},
                "frames_fit": int(self.frames_fit), "frames_held_out": int(self.frames_held_out)}

    @classmethod
    def from_wire(cls, d: dict, n_modes: int, order: int) -> FitReport:
        """The fit of :meth:`to_wire` (arrays or nested lists, as a request or a recorded event carries them).

        Raises
        ------
        ValueError
            A key missing or unknown, an array of the wrong shape, a method code out of range, a non-finite
            least-squares coefficient: the message names the key.
        """
        if not isinstance(d, dict):
            raise ValueError(f"fit: a map of arrays (FitReport.to_wire), got {type(d).__name__}")
        want = {"method", "active", "stable", *_WIRE_ARRAYS, "frames_fit", "frames_held_out"}
        if set(d) != want:
            missing, extra = sorted(want - set(d)), sorted(set(d) - want)
            raise ValueError(f"fit: keys missing {missing}, unknown {extra}")
        shapes = {"coefficients": (n_modes, order), "ar2": (n_modes, 2), "kalman_gain": (n_modes, 2)}
        out: dict = {}
        for key in ("method", "active", "stable", *_WIRE_ARRAYS):
            try:
                a = np.asarray(d[key], np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"fit.{key}: not an array of numbers") from None
            shape = shapes.get(key, (n_modes,))
            if a.shape != shape:
                raise ValueError(f"fit.{key}: shape {a.shape}, this predictor needs {shape}")
            out[key] = a
        codes = out.pop("method")
        if not np.all(np.isin(codes, list(_CODES.values()))):
            raise ValueError(f"fit.method: codes must be {sorted(_CODES.values())} (integrator, ls, kalman)")
        if not np.all(np.isfinite(out["coefficients"])):
            raise ValueError("fit.coefficients: must be finite")
        names = {v: k for k, v in _CODES.items()}
        method = tuple(names[int(c)] for c in codes)
        for key in ("frames_fit", "frames_held_out"):
            if isinstance(d[key], bool) or not isinstance(d[key], (int, np.integer)) or d[key] < 0:
                raise ValueError(f"fit.{key}: a frame count (integer >= 0), got {d[key]!r}")
        active = out.pop("active") != 0
        if np.any(active & (codes == 0)):
            raise ValueError("fit.active: a mode on the integrator (method 0) cannot be active")
        reason = tuple("" if a else "installed fit: on the integrator" for a in active)
        return cls(method=method, reason=reason, active=active, stable=out.pop("stable") != 0, **out,
                   frames_fit=int(d["frames_fit"]), frames_held_out=int(d["frames_held_out"]))


_CODES = {"integrator": 0, "ls": 1, "kalman": 2}
_WIRE_ARRAYS = ("coefficients", "ar2", "kalman_gain", "err_ls_nm", "err_kalman_nm", "err_predictor_nm",
                "err_persistence_nm", "err_integrator_nm", "integrator_gain")


# ---------------------------------------------------------------------------------------------- stability
def closed_loop_stable(num: np.ndarray, den: np.ndarray | None, lags: np.ndarray, weights: np.ndarray,
                       og_margin: float, *, steps: int = 7) -> bool:
    """Does the POL loop with predictor ``F(u) = num(u) / den(u)`` (``u = z^-1``, coefficients in increasing
    powers) stay stable when the optical gain is off by up to ``og_margin``?

    The command is ``c = -F pol_est`` and ``pol_est = (1 + beta) d + beta D c`` when the POL used ``g_est`` and
    the sensor has ``g = (1 + beta) g_est``; the loop's characteristic polynomial is ``den + beta num D``
    (``D(u) = sum_q w_q u^lag_q``), checked for ``steps`` values of ``beta`` across ``[-og_margin, og_margin]``
    (and the filter alone, ``den``).
    """
    num = np.asarray(num, np.float64)
    den = np.ones(1) if den is None else np.asarray(den, np.float64)
    d = np.zeros(int(lags.max()) + 1)
    d[lags] = weights
    nd = np.convolve(num, d)
    size = max(len(den), len(nd))
    betas = np.linspace(-og_margin, og_margin, steps) if og_margin > 0 else np.zeros(1)
    for beta in np.concatenate([[0.0], betas]):
        poly = np.zeros(size)
        poly[:len(den)] += den
        poly[:len(nd)] += beta * nd
        poly = np.trim_zeros(poly, "b")
        # poly(u) = sum p_i u^i; times z^N: sum p_i z^(N - i), whose roots are the loop's poles
        if len(poly) > 1 and np.max(np.abs(np.roots(poly))) >= 1.0:
            return False
    return True


# ---------------------------------------------------------------------------------------------- the fits
def _targets(pol: np.ndarray, lags: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``sum_q w_q pol_{t + lag_q}`` for every t (NaN where it runs past the end)."""
    frames = pol.shape[0]
    out = np.zeros_like(pol)
    for lag, w in zip(lags.tolist(), weights.tolist()):
        out[:frames - lag] += w * pol[lag:]
        out[frames - lag:] = np.nan
    return out


def _fit_ls(pol: np.ndarray, tgt: np.ndarray, rows: np.ndarray, order: int, ridge: float) -> np.ndarray:
    """Ridge least squares per mode: ``tgt_t ~ sum_j a_j pol_{t-j}`` over the frames ``rows`` (views of the
    data over their span, the rows outside ``rows`` weighted 0: no copy of the lagged data)."""
    n = pol.shape[1]
    t0, t1 = int(rows[0]), int(rows[-1]) + 1
    w = np.zeros(t1 - t0)
    w[rows - t0] = 1.0
    lagged = [pol[t0 - j:t1 - j] for j in range(order)]      # views, (span, n) each
    gram = np.empty((n, order, order))
    rhs = np.empty((n, order))
    for i in range(order):
        wi = lagged[i] * w[:, None]
        rhs[:, i] = np.einsum("rn,rn->n", wi, tgt[t0:t1])
        for j in range(i, order):
            gram[:, i, j] = gram[:, j, i] = np.einsum("rn,rn->n", wi, lagged[j])
    lam = ridge * np.trace(gram, axis1=1, axis2=2) / order
    gram += lam[:, None, None] * np.eye(order)
    gram += 1e-12 * np.eye(order)                            # an all-zero mode: a = 0, not a singular matrix
    return np.linalg.solve(gram, rhs[..., None])[..., 0]


def _apply_ls(pol: np.ndarray, coef: np.ndarray, rows: np.ndarray) -> np.ndarray:
    pred = np.zeros((len(rows), pol.shape[1]))
    for j in range(coef.shape[1]):
        pred += coef[:, j] * pol[rows - j]
    return pred


def _fit_ar2(pol: np.ndarray, noise_var: np.ndarray, max_root: float):
    """AR(2) per mode by noise-corrected least squares; roots pulled inside ``max_root``.

    The normal equations of ``pol_t ~ a1 pol_{t-1} + a2 pol_{t-2}`` over exact lagged sums (the covariance
    method: Yule-Walker's tapered autocovariance is badly biased for roots near the unit circle) with the
    noise variance taken off their diagonal (white noise only adds to lag 0). The innovation variance is the
    residual's, less the noise it carries, ``noise (1 + a1^2 + a2^2)``.

    Returns ``(a (n, 2), innovation variance (n,), ok (n,))``; ``ok`` is False where no disturbance stands
    above the noise (lag-0 power not above the noise variance).
    """
    x = pol - pol.mean(axis=0)
    p0, p1, p2 = x[2:], x[1:-1], x[:-2]
    m = len(p0)
    s11 = np.einsum("tn,tn->n", p1, p1) / m - noise_var
    s22 = np.einsum("tn,tn->n", p2, p2) / m - noise_var
    s12 = np.einsum("tn,tn->n", p1, p2) / m
    b1 = np.einsum("tn,tn->n", p0, p1) / m
    b2 = np.einsum("tn,tn->n", p0, p2) / m
    power = np.einsum("tn,tn->n", p0, p0) / m
    det = s11 * s22 - s12 * s12
    ok = (s11 > 1e-3 * (s11 + noise_var)) & (det > 1e-12 * np.maximum(s11 * s22, 1e-300))
    safe = np.where(ok, det, 1.0)
    a = np.stack([np.where(ok, (b1 * s22 - b2 * s12) / safe, 0.0),
                  np.where(ok, (b2 * s11 - b1 * s12) / safe, 0.0)], axis=1)
    for i in np.flatnonzero(ok):
        r = np.roots([1.0, -a[i, 0], -a[i, 1]])
        big = np.abs(r) > max_root
        if big.any():
            r = np.where(big, r * max_root / np.abs(r), r)
            a[i] = [np.real(r[0] + r[1]), -np.real(r[0] * r[1])]
    resid = power - 2 * (a[:, 0] * b1 + a[:, 1] * b2) + (a[:, 0] ** 2 * (s11 + noise_var)
                                                         + 2 * a[:, 0] * a[:, 1] * s12
                                                         + a[:, 1] ** 2 * (s22 + noise_var))
    q = np.maximum(resid - noise_var * (1 + a[:, 0] ** 2 + a[:, 1] ** 2), 1e-6 * np.maximum(s11, 1e-30))
    return a, np.where(ok, q, 0.0), ok


def _kalman_gain(a: np.ndarray, q: np.ndarray, r: np.ndarray, iterations: int = 500) -> np.ndarray:
    """Steady-state Kalman gain per mode for ``x = [d_t, d_{t-1}]``, ``A = [[a1, a2], [1, 0]]``, ``Q = q e1 e1'``,
    measurement ``pol = d + noise`` of variance ``r`` (Riccati iteration of the prior covariance)."""
    n = len(q)
    A = np.zeros((n, 2, 2))
    A[:, 0, 0], A[:, 0, 1], A[:, 1, 0] = a[:, 0], a[:, 1], 1.0
    P = np.zeros((n, 2, 2))
    P[:, 0, 0] = P[:, 1, 1] = np.maximum(q, 1e-12) * 10
    rr = np.maximum(r, 1e-12)
    for _ in range(iterations):
        s = P[:, 0, 0] + rr
        k = P[:, :, 0] / s[:, None]                                    # (n, 2)
        post = P - k[:, :, None] * P[:, None, 0, :]                    # (I - K H) P
        P_new = A @ post @ np.transpose(A, (0, 2, 1))
        P_new[:, 0, 0] += q
        if np.allclose(P_new, P, rtol=1e-10, atol=1e-12):
            P = P_new
            break
        P = P_new
    return P[:, :, 0] / (P[:, 0, 0] + rr)[:, None]


def _kalman_readout(a: np.ndarray, lags: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``sum_q w_q H A^lag_q`` per mode: the prediction from the filtered state, (n, 2)."""
    n = len(a)
    A = np.zeros((n, 2, 2))
    A[:, 0, 0], A[:, 0, 1], A[:, 1, 0] = a[:, 0], a[:, 1], 1.0
    out = np.zeros((n, 2))
    power = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    for step in range(1, int(lags.max()) + 1):
        power = A @ power
        hit = lags == step
        if hit.any():
            out += weights[hit].sum() * power[:, 0, :]
    return out


def _kalman_run(pol: np.ndarray, a: np.ndarray, k: np.ndarray, readout: np.ndarray) -> np.ndarray:
    """Run the filters over ``pol`` (NaN rows: prediction only); the prediction made at each frame."""
    frames, n = pol.shape
    x0, x1 = np.zeros(n), np.zeros(n)
    out = np.empty((frames, n))
    for t in range(frames):
        p0 = a[:, 0] * x0 + a[:, 1] * x1
        p1 = x0
        s = pol[t]
        if np.isfinite(s[0]):
            innov = s - p0
            x0, x1 = p0 + k[:, 0] * innov, p1 + k[:, 1] * innov
        else:
            x0, x1 = p0, p1
        out[t] = readout[:, 0] * x0 + readout[:, 1] * x1
    return out


def _kalman_poly(a: np.ndarray, k: np.ndarray, readout: np.ndarray):
    """The Kalman predictor of one mode as ``num(u) / den(u)``, ``u = z^-1``: ``c (I - Phi u)^-1 K`` with
    ``Phi = (I - K H) A``."""
    A = np.array([[a[0], a[1]], [1.0, 0.0]])
    phi = A - np.outer(k, A[0])
    c0, c1 = readout
    k0, k1 = k
    den = np.array([1.0, -np.trace(phi), np.linalg.det(phi)])
    num = np.array([c0 * k0 + c1 * k1,
                    -c0 * k0 * phi[1, 1] + c0 * k1 * phi[0, 1] + c1 * k0 * phi[1, 0] - c1 * k1 * phi[0, 0]])
    return num, den


def _integrator_errors(pol: np.ndarray, gains: np.ndarray, lags: np.ndarray, weights: np.ndarray,
                       test: np.ndarray) -> np.ndarray:
    """Held-out rms of the measured residual ``y_t = pol_t + sum_q w_q c_{t - lag_q}`` of the integrator
    ``c_t = c_{t-1} - G y_t`` run on ``pol`` (NaN rows: the command holds), per gain and mode, over the
    frames where ``test``."""
    frames, n = pol.shape
    depth = int(lags.max())
    ring = np.zeros((depth, len(gains), n))          # slot t % depth: c_t
    c = np.zeros((len(gains), n))
    y = np.zeros((len(gains), n))
    acc = np.zeros((len(gains), n))
    g = gains[:, None]
    count = 0
    pairs = list(zip(lags.tolist(), weights.tolist()))
    for t in range(frames):
        s = pol[t]
        if np.isfinite(s[0]):
            y[...] = s
            for lag, w in pairs:
                y += w * ring[(t - lag) % depth]
            c -= g * y
            if test[t]:
                acc += y * y
                count += 1
        ring[t % depth] = c
    return np.sqrt(acc / max(count, 1))


# ---------------------------------------------------------------------------------------------- the predictor
class Predictor:
    """Per-mode predictive control from POL data (module docstring).

    Parameters
    ----------
    n_modes : int
    cfg : PredictorConfig

    Attributes
    ----------
    active : bool (n_modes,)
        Modes whose installed fit passed the checks (none before the first :meth:`install`); they are driven
        only while :attr:`enabled`.
    enabled : bool
        :meth:`predict` and :meth:`merge` act (``cfg.enabled`` at start; :meth:`set_enabled`).
    command : float32 (n_modes,)
        The last :meth:`predict` output: ``-prediction`` on the active modes, 0 elsewhere.
    report : FitReport or None
        The installed fit.
    """

    def __init__(self, n_modes: int, cfg: PredictorConfig = PredictorConfig()) -> None:
        self.cfg = cfg
        self.n_modes = n = int(n_modes)
        self.lags, self.weights = command_lags(cfg.delay_frames, cfg.substeps)
        k = self.order = int(cfg.order)
        self.enabled = bool(cfg.enabled)
        self.active = np.zeros(n, bool)
        self.report: FitReport | None = None
        self.command = np.zeros(n, np.float32)
        self._hist = np.zeros((2 * k, n))              # each sample twice: the last k are always one slice
        self._i = 0
        self._count = 0
        self._coef_rev = np.zeros((k, n))              # row r multiplies the sample of lag k - 1 - r
        self._tmp = np.zeros((k, n))
        self._pred = np.zeros(n)
        self._use_ls = np.zeros(n, bool)
        self._use_kal = np.zeros(n, bool)
        self._a = np.zeros((2, n))
        self._kg = np.zeros((2, n))
        self._ro = np.zeros((2, n))
        self._x = np.zeros((2, n))
        self._p0 = np.zeros(n)
        self._innov = np.zeros(n)
        self._kpred = np.zeros(n)
        self._last = np.zeros(n)
        self._neg = np.zeros(n)
        self._neg32 = np.zeros(n, np.float32)
        self._any_ls = self._any_kal = False

    # ------------------------------------------------------------------ fit (allocates)
    def fit(self, pol: np.ndarray, *, install: bool = True) -> FitReport:
        """Fit every mode on a window of POL data, check it on the held-out end, choose predictor or integrator.

        Parameters
        ----------
        pol : (frames, n_modes) array
            POL modal data, nm (rows of NaN for frames not reconstructed).
        install : bool
            Use the fit from the next :meth:`predict` (False: only report; :meth:`install` it later, e.g. at a
            frame boundary when the fit ran in another thread).

        Returns
        -------
        FitReport
        """
        cfg = self.cfg
        pol = np.asarray(pol, np.float64)
        if pol.ndim != 2 or pol.shape[1] != self.n_modes:
            raise ValueError(f"predictor: pol must be (frames, {self.n_modes}), got {pol.shape}")
        frames, n = pol.shape
        k, top = self.order, int(self.lags.max())
        split = int(round(frames * (1 - cfg.holdout)))
        if split < 4 * (k + top) or frames - split < 2 * (k + top):
            raise ValueError(f"predictor: {frames} frames are too few for order {k} with a {cfg.holdout:g} "
                             f"hold-out; give at least {8 * (k + top)}")
        valid = np.all(np.isfinite(pol), axis=1)
        filled = np.where(valid[:, None], pol, 0.0)
        tgt = _targets(filled, self.lags, self.weights)
        ok_row = np.zeros(frames, bool)
        # a row t is usable when its k samples and its target frames are all valid
        good = valid.astype(np.int64)
        csum = np.concatenate([[0], np.cumsum(good)])
        t = np.arange(k - 1, frames - top)
        past_ok = csum[t + 1] - csum[t + 1 - k] == k
        fut_ok = np.all([valid[t + lag] for lag in self.lags.tolist()], axis=0)
        ok_row[t] = past_ok & fut_ok
        train = np.flatnonzero(ok_row & (np.arange(frames) + top < split))
        test = np.flatnonzero(ok_row & (np.arange(frames) >= split))
        if len(train) < 2 * k or len(test) < k:
            raise ValueError("predictor: too few frames without skipped frames to fit and check")
        y_test = tgt[test]
        err_pers = np.sqrt(np.mean((y_test - filled[test]) ** 2, axis=0))
        test_mask = np.zeros(frames, bool)
        test_mask[split:] = True
        gains = np.asarray(cfg.integrator_gains, np.float64)
        int_err = _integrator_errors(np.where(valid[:, None], pol, np.nan), gains, self.lags, self.weights,
                                     test_mask & valid)
        gi = np.argmin(int_err, axis=0)
        err_int = int_err[gi, np.arange(n)]
        coef = np.zeros((n, k))
        ar2 = np.full((n, 2), np.nan)
        kg = np.full((n, 2), np.nan)
        stable_ls = np.zeros(n, bool)
        stable_kal = np.zeros(n, bool)
        err_ls = np.full(n, np.nan)
        err_kal = np.full(n, np.nan)
        kal_ok = np.zeros(n, bool)
        if cfg.method in ("ls", "best"):
            coef = _fit_ls(filled, tgt, train, k, cfg.ridge)
            err_ls = np.sqrt(np.mean((y_test - _apply_ls(filled, coef, test)) ** 2, axis=0))
            stable_ls = np.array([closed_loop_stable(coef[i], None, self.lags, self.weights, cfg.og_margin)
                                  for i in range(n)])
        if cfg.method in ("kalman", "best"):
            fit_part = filled[:split][valid[:split]]
            seg = min(cfg.noise_segment, max(16, len(fit_part) // 4))
            freqs, psd, _, _ = welch_psd(fit_part, seg)
            noise_var = noise_floor(freqs, psd)
            a, q, kal_ok = _fit_ar2(fit_part, noise_var, cfg.max_root)
            gain = _kalman_gain(a, q, noise_var)
            readout = _kalman_readout(a, self.lags, self.weights)
            run = _kalman_run(np.where(valid[:, None], pol, np.nan), a, gain, readout)
            err_kal = np.where(kal_ok, np.sqrt(np.mean((y_test - run[test]) ** 2, axis=0)), np.nan)
            ar2 = np.where(kal_ok[:, None], a, np.nan)
            kg = np.where(kal_ok[:, None], gain, np.nan)
            for i in np.flatnonzero(kal_ok):
                num, den = _kalman_poly(a[i], gain[i], readout[i])
                stable_kal[i] = closed_loop_stable(num, den, self.lags, self.weights, cfg.og_margin)
        method, reason = [], []
        active = np.zeros(n, bool)
        chosen_err = np.full(n, np.nan)
        stable = np.zeros(n, bool)
        for i in range(n):
            cands = []
            if cfg.method in ("ls", "best"):
                cands.append(("ls", err_ls[i], stable_ls[i]))
            if cfg.method in ("kalman", "best") and kal_ok[i]:
                cands.append(("kalman", err_kal[i], stable_kal[i]))
            if not cands:
                method.append("integrator")
                reason.append("no disturbance above the noise for an AR(2) model")
                continue
            ok = [c for c in cands if c[2] and np.isfinite(c[1])]
            name, e, st = min(ok or cands, key=lambda c: c[1] if np.isfinite(c[1]) else np.inf)
            chosen_err[i], stable[i] = e, st
            if not st:
                method.append("integrator")
                reason.append(f"{name} filter unstable for optical-gain errors of {100 * cfg.og_margin:.0f} %")
            elif not e < (1 - cfg.margin) * err_int[i]:
                method.append("integrator")
                reason.append(f"{name} no better than the integrator on held-out frames ({e:.3g} vs "
                              f"{err_int[i]:.3g} nm at gain {gains[gi[i]]:g}, margin {100 * cfg.margin:.0f} %)")
            else:
                method.append(name)
                reason.append("")
                active[i] = True
        report = FitReport(method=tuple(method), reason=tuple(reason), active=active, stable=stable,
                           coefficients=coef, ar2=ar2, kalman_gain=kg, err_ls_nm=err_ls, err_kalman_nm=err_kal,
                           err_predictor_nm=chosen_err, err_persistence_nm=err_pers, err_integrator_nm=err_int,
                           integrator_gain=gains[gi], frames_fit=int(split), frames_held_out=int(frames - split))
        if install:
            self.install(report)
        return report

    def install(self, report: FitReport) -> None:
        """Use ``report``'s filters from the next frame (a few copies: safe at a frame boundary)."""
        if len(report.method) != self.n_modes:
            raise ValueError(f"predictor: a fit of {len(report.method)} modes for {self.n_modes}")
        k = self.order
        np.copyto(self._coef_rev, report.coefficients[:, ::-1].T)
        self._use_ls[:] = [m == "ls" for m in report.method]
        self._use_kal[:] = [m == "kalman" for m in report.method]
        a = np.nan_to_num(report.ar2)
        self._a[:] = a.T
        self._kg[:] = np.nan_to_num(report.kalman_gain).T
        self._ro[:] = _kalman_readout(a, self.lags, self.weights).T
        # the Kalman state starts from the last two samples seen (its transient lasts a few frames)
        newest = self._hist[self._i + k - 1] if self._count else np.zeros(self.n_modes)
        older = self._hist[self._i + k - 2] if self._count > 1 else newest
        self._x[0], self._x[1] = newest, older
        self._any_ls, self._any_kal = bool(self._use_ls.any()), bool(self._use_kal.any())
        self.report = report
        np.copyto(self.active, report.active)

    def set_enabled(self, on: bool) -> None:
        """Drive the active modes (True) or none (False); the fit and the history are kept."""
        self.enabled = bool(on)

    def reset(self) -> None:
        """Forget the sample history and the Kalman state (the loop opened or was zeroed)."""
        self._hist[...] = 0.0
        self._x[...] = 0.0
        self._last[...] = 0.0
        self._count = 0
        self.command[...] = 0.0

    # ------------------------------------------------------------------ per frame (preallocated)
    def predict(self, pol_sample: np.ndarray) -> np.ndarray:
        """Push this frame's POL sample and return the command cancelling the predicted disturbance.

        Parameters
        ----------
        pol_sample : (n_modes,) array
            This frame's POL (:meth:`PseudoOpenLoop.measure`); NaN for a frame not reconstructed: the last
            sample stands in for it (the DM holds meanwhile).

        Returns
        -------
        :attr:`command`, float32 (n_modes,): ``-prediction`` on the active modes, 0 on the others (and
        everywhere while disabled). The same buffer every frame.
        """
        k = self.order
        s = self._last
        if math.isfinite(float(np.add.reduce(pol_sample))):
            np.copyto(s, pol_sample)
        self._hist[self._i] = s
        self._hist[self._i + k] = s
        self._i = (self._i + 1) % k
        self._count += 1
        cmd = self.command
        cmd[...] = 0.0
        if self._any_ls:
            window = self._hist[self._i:self._i + k]        # the last k samples, oldest first
            np.multiply(self._coef_rev, window, out=self._tmp)
            np.sum(self._tmp, axis=0, out=self._pred)
            if self.enabled:
                self._to_command(self._pred, self._use_ls)
        if self._any_kal:
            self._kalman_step(s)
            if self.enabled:
                self._to_command(self._kpred, self._use_kal)
        return cmd

    def _to_command(self, pred: np.ndarray, where: np.ndarray) -> None:
        """``command[where] = -pred[where]`` (a cast copy first: a masked cast would need a buffer)."""
        np.negative(pred, out=self._neg)
        np.copyto(self._neg32, self._neg)
        np.copyto(self.command, self._neg32, where=where)

    def _kalman_step(self, s: np.ndarray) -> None:
        """x_prior = A x; x = x_prior + K (s - x_prior[0]); prediction = readout . x (in place)."""
        x0, x1 = self._x
        a0, a1 = self._a
        k0, k1 = self._kg
        p0, innov = self._p0, self._innov
        np.multiply(a0, x0, out=p0)
        np.multiply(a1, x1, out=innov)
        np.add(p0, innov, out=p0)                 # prior of d_t
        np.subtract(s, p0, out=innov)             # innovation
        np.multiply(k1, innov, out=x1)
        np.add(x1, x0, out=x1)                    # d_{t-1} | t  (its prior is the old d_{t-1} | t-1, x0)
        np.multiply(k0, innov, out=x0)
        np.add(x0, p0, out=x0)                    # d_t | t
        r0, r1 = self._ro
        np.multiply(r0, x0, out=self._kpred)
        np.multiply(r1, x1, out=innov)
        np.add(self._kpred, innov, out=self._kpred)

    def merge(self, cmd: np.ndarray) -> np.ndarray:
        """Write the predictor's command into ``cmd`` (the controller's) on the active modes; returns ``cmd``."""
        if self.enabled:
            np.copyto(cmd, self.command, where=self.active, casting="same_kind")
        return cmd
