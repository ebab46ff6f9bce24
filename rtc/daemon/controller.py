"""Modal controller with CACAO ``mfilt`` semantics: the step between the engine and the DM.

Chain: WFS frame -> preprocess -> engine -> ``modeval`` (nm) -> **this filter** -> ``modecmd`` (nm) -> M2C -> DM.

Per frame and per mode ``i`` (all arrays preallocated, no allocation in :meth:`ModalController.update`)::

    c_i <- (1 - leak_i) * c_i - gain_i * mult_i * (modeval_i - zeropoint_i)
    c_i <- clip(c_i, -limit_i, +limit_i)          # and limit_hits_i += 1 when the clip acted

where each of gain, leak, mult and limit is a global scalar times a per-mode factor array (the MagAO-X way of
driving mode blocks). Leak is independent of gain (CACAO issue #26). Loop state: closed (update), open (hold the
command), ``zero`` (command to 0) and ``run N steps`` (closed for N frames, then open).
"""

from __future__ import annotations

import numpy as np

__all__ = ["mfilt_update", "ModalController"]


def mfilt_update(
    cmd: np.ndarray,
    modeval: np.ndarray,
    zeropoint: np.ndarray | None,
    gain_mult: np.ndarray,
    one_minus_leak: np.ndarray | None,
    limit: np.ndarray,
    neg_limit: np.ndarray,
    hits: np.ndarray,
    tmp: np.ndarray,
    hit_mask: np.ndarray,
    no_clip_below: float = -1.0,
) -> int:
    """One leaky-integrator step in place; returns the number of modes clipped this frame.

    Parameters
    ----------
    cmd : float32 (n_modes,)
        Integrator state = modal command, nm; updated in place.
    modeval : float32 (n_modes,)
        Reconstructed modal coefficients of this frame, nm.
    zeropoint : float32 (n_modes,) or None
        Per-mode target, nm (the controller drives ``modeval`` towards it); None: all zero (one ufunc less).
    gain_mult, one_minus_leak : float32 (n_modes,)
        Effective ``gain * mult`` and ``1 - leak`` per mode (dimensionless); ``one_minus_leak`` None: no leak.
        Skipping ``- 0`` and ``* 1`` gives the same bits.
    limit, neg_limit : float32 (n_modes,)
        Effective clip level per mode, nm, and its negative (precomputed to avoid allocation).
    hits : int64 (n_modes,)
        Per-mode limit-hit counters, incremented in place.
    tmp : float32 (n_modes,), hit_mask : bool (n_modes,)
        Scratch buffers.
    no_clip_below : float, optional
        A bound, nm^2, below which ``sum(cmd**2)`` proves that no mode reached its limit (e.g. a little under
        ``min(limit)**2``): then one dot product replaces the three-ufunc clip test. Negative (default): always
        run the full test. :class:`ModalController` passes ``(0.999 * min(limit))**2``.

    Returns
    -------
    int
        Modes whose command was clipped this frame.
    """
    if zeropoint is None:
        np.multiply(modeval, gain_mult, out=tmp)
    else:
        np.subtract(modeval, zeropoint, out=tmp)
        np.multiply(tmp, gain_mult, out=tmp)
    if one_minus_leak is not None:
        np.multiply(cmd, one_minus_leak, out=cmd)
    np.subtract(cmd, tmp, out=cmd)
    # |cmd_i| <= ||cmd|| < min(limit) when the squared norm is below the bound (the 0.1 % margin covers the
    # float32 rounding of a 10^4-term dot many times over); NaN/Inf fail the comparison and take the full test
    if no_clip_below >= 0.0 and float(np.dot(cmd, cmd)) < no_clip_below:
        return 0
    np.abs(cmd, out=tmp)
    np.greater(tmp, limit, out=hit_mask)
    n = int(np.count_nonzero(hit_mask))
    if n:  # clipping is rare in a healthy loop: skip its ufuncs (np.clip itself costs ~5 ufunc calls)
        np.add(hits, hit_mask, out=hits)
        np.minimum(cmd, limit, out=cmd)
        np.maximum(cmd, neg_limit, out=cmd)
    return n


class ModalController:
    """State and parameters of the modal filter for ``n_modes`` modes.

    Parameters are set through :meth:`set` (values already validated by :mod:`rtc.daemon.params`) and take effect
    at the next :meth:`update`; the loop calls both from its own thread, at frame boundaries.

    Parameters
    ----------
    n_modes : int
        Number of controlled modes.
    gain, leak, mult : float
        Global scalars (dimensionless).
    limit : float
        Global clip level, nm.
    """

    SCALARS = ("gain", "leak", "mult", "limit")
    ARRAYS = ("gain_factors", "leak_factors", "mult_factors", "limit_factors", "zeropoint")

    def __init__(self, n_modes: int, gain: float = 0.3, leak: float = 0.0, mult: float = 1.0,
                 limit: float = 1000.0) -> None:
        self.n_modes = int(n_modes)
        n = self.n_modes
        self.gain, self.leak, self.mult, self.limit = float(gain), float(leak), float(mult), float(limit)
        self.gain_factors = np.ones(n, np.float32)
        self.leak_factors = np.ones(n, np.float32)
        self.mult_factors = np.ones(n, np.float32)
        self.limit_factors = np.ones(n, np.float32)
        self.zeropoint = np.zeros(n, np.float32)
        self.cmd = np.zeros(n, np.float32)
        self._spare = np.zeros(n, np.float32)  # update_checked's other integrator buffer (ping-pong)
        self.limit_hits = np.zeros(n, np.int64)
        self.closed = False
        self.steps_left = -1  # -1: no step count; >0: close for that many frames then open
        self.frames_closed = 0
        self.last_clipped = 0
        self._gm = np.empty(n, np.float32)
        self._oml = np.empty(n, np.float32)
        self._lim = np.empty(n, np.float32)
        self._nlim = np.empty(n, np.float32)
        self._tmp = np.empty(n, np.float32)
        self._mask = np.empty(n, bool)
        self._refresh()

    def _refresh(self) -> None:
        """Recompute the effective per-mode arrays from scalars x factors (in place)."""
        np.multiply(self.gain_factors, self.gain * self.mult, out=self._gm)
        np.multiply(self._gm, self.mult_factors, out=self._gm)
        np.multiply(self.leak_factors, -self.leak, out=self._oml)
        np.add(self._oml, 1.0, out=self._oml)
        np.multiply(self.limit_factors, self.limit, out=self._lim)
        np.negative(self._lim, out=self._nlim)
        low = float(self._lim.min()) if self.n_modes else 0.0
        self._no_clip_below = (0.999 * low) ** 2 if low > 0 else -1.0  # see mfilt_update
        self._zp_arg = self.zeropoint if self.zeropoint.any() else None  # None: skip the "- 0" ufunc
        self._oml_arg = None if bool(np.all(self._oml == 1.0)) else self._oml  # None: skip the "* 1" ufunc

    def set(self, name: str, value: float | np.ndarray) -> None:
        """Apply one validated parameter (scalar or per-mode array), copying into the preallocated buffers."""
        if name in self.SCALARS:
            setattr(self, name, float(value))
        elif name in self.ARRAYS:
            np.copyto(getattr(self, name), value, casting="same_kind")
        else:
            raise KeyError(name)
        self._refresh()

    def effective(self, name: str) -> np.ndarray:
        """Copy of an effective per-mode array: 'gain_mult', 'one_minus_leak' or 'limit'."""
        return {"gain_mult": self._gm, "one_minus_leak": self._oml, "limit": self._lim}[name].copy()

    def loop_on(self) -> None:
        """Close the loop (no step count)."""
        self.closed, self.steps_left = True, -1

    def loop_off(self) -> None:
        """Open the loop: the command is held at its last value."""
        self.closed, self.steps_left = False, -1

    def zero(self) -> None:
        """Set the modal command (integrator state) to zero."""
        self.cmd[:] = 0.0

    def step(self, n: int) -> None:
        """Close the loop for the next ``n`` frames, then open it."""
        if n <= 0:
            raise ValueError(f"step count must be >= 1, got {n}")
        self.closed, self.steps_left = True, int(n)

    def reset_counters(self) -> None:
        """Zero the per-mode limit-hit counters."""
        self.limit_hits[:] = 0

    def update(self, modeval: np.ndarray) -> bool:
        """Run one filter step if the loop is closed; returns whether the command changed.

        Parameters
        ----------
        modeval : float32 (n_modes,)
            Modal coefficients of this frame, nm (finite: the loop checks before calling).
        """
        if not self.closed:
            self.last_clipped = 0
            return False
        self.last_clipped = mfilt_update(self.cmd, modeval, self._zp_arg, self._gm, self._oml_arg, self._lim,
                                         self._nlim, self.limit_hits, self._tmp, self._mask, self._no_clip_below)
        self._count_step()
        return True

    def _count_step(self) -> None:
        """One closed-loop step done: count it, and open the loop after the last of ``step N``."""
        self.frames_closed += 1
        if self.steps_left > 0:
            self.steps_left -= 1
            if self.steps_left == 0:
                self.closed, self.steps_left = False, -1

    def update_checked(self, modeval: np.ndarray) -> bool | None:
        """:meth:`update` with the engine output's NaN/Inf test folded into the clip test (loop closed only).

        The step is computed into the spare buffer, so a non-finite ``modeval`` leaves the command untouched:
        returns None then (refuse the frame), else True; the same bits as ``sq_norm`` check + :meth:`update`.
        One difference, for absurd outputs only: the reference refuses ``modeval`` whose squared norm
        overflows float32 (~1.8e19 nm^2); here it is the new command's (``gain`` times smaller modes pass).
        """
        new, tmp = self._spare, self._tmp
        if self._zp_arg is None:
            np.multiply(modeval, self._gm, out=tmp)
        else:
            np.subtract(modeval, self._zp_arg, out=tmp)
            np.multiply(tmp, self._gm, out=tmp)
        if self._oml_arg is None:
            np.subtract(self.cmd, tmp, out=new)
        else:
            np.multiply(self.cmd, self._oml_arg, out=new)
            np.subtract(new, tmp, out=new)
        sq = float(np.dot(new, new))
        if sq < self._no_clip_below:  # finite, and no mode at its limit (see mfilt_update)
            n = 0
        elif sq != sq or sq == float("inf"):
            return None
        else:  # the clip test of mfilt_update
            np.abs(new, out=tmp)
            np.greater(tmp, self._lim, out=self._mask)
            n = int(np.count_nonzero(self._mask))
            if n:
                np.add(self.limit_hits, self._mask, out=self.limit_hits)
                np.minimum(new, self._lim, out=new)
                np.maximum(new, self._nlim, out=new)
        self._spare, self.cmd = self.cmd, new
        self.last_clipped = n
        self._count_step()
        return True
