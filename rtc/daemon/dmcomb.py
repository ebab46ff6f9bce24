"""DM channels: modal command -> loop channel, and the channel sum the DM hardware (or the simulator) applies.

Chain: controller ``modecmd`` (nm) -> M2C (µm surface per nm, :meth:`DmCombiner.set_loop_command`) ->
``dm00disp01`` -> :class:`DmCombiner` sums the channels (``00`` flat, ``01`` loop, ``02`` offsets, ...) ->
``dm00disp``.

The combiner reads the channels other than the loop's zero-copy from their streams, keeping a cached copy that
is refreshed only when the channel's ``cnt0`` changed (a seqlock-style check: ``write`` flag clear and ``cnt0``
unchanged across the copy), so operators' channels cost nothing per frame.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from rtc.daemon.fastpath import project, write_sum
from rtc.errors import DaemonConfigError

__all__ = ["load_m2c", "sum_channels", "DmCombiner"]

log = logging.getLogger(__name__)


def load_m2c(path: str | Path, n_modes: int | None = None, n_act: int | None = None,
             basis_id: str | None = None) -> np.ndarray:
    """Load the modes-to-command matrix, float32 C-order of shape ``(n_act * n_act, n_modes)``.

    Parameters
    ----------
    path : str or Path
        ``.npy`` holding the matrix, or ``.npz`` holding it under the key ``m2c`` (the simulator's
        ``bench.modes.m2c``: µm of DM surface per nm of modal coefficient).
    n_modes, n_act : int, optional
        Expected sizes; a mismatch raises.
    basis_id : str, optional
        The engine's modal basis; a ``.npz`` carrying another ``basis_id`` entry is refused.

    Raises
    ------
    DaemonConfigError
        Missing file, wrong key, non-2-D, non-square actuator count, size or basis mismatch, non-finite values.
    """
    path = Path(path)
    try:
        if path.suffix == ".npz":
            with np.load(path) as z:
                if "m2c" not in z:
                    raise DaemonConfigError(f"{path}: no 'm2c' array inside (keys: {', '.join(z.files)})")
                m2c = z["m2c"]
                file_basis = str(z["basis_id"]) if "basis_id" in z else None
            if basis_id and file_basis and file_basis != basis_id:
                raise DaemonConfigError(f"{path}: M2C is for basis {file_basis!r}, the engine reconstructs "
                                        f"{basis_id!r}; use the M2C of the engine's basis")
        else:
            m2c = np.load(path)
    except (OSError, ValueError) as exc:
        raise DaemonConfigError(f"{path}: cannot read the M2C matrix ({exc}); set dm.m2c to a .npy/.npz") from None
    if m2c.ndim != 2:
        raise DaemonConfigError(f"{path}: M2C must be 2-D (n_act*n_act, n_modes), got shape {m2c.shape}")
    side = int(round(np.sqrt(m2c.shape[0])))
    if side * side != m2c.shape[0]:
        raise DaemonConfigError(f"{path}: M2C has {m2c.shape[0]} rows, not a square number of actuators")
    if n_modes is not None and m2c.shape[1] != n_modes:
        raise DaemonConfigError(f"{path}: M2C has {m2c.shape[1]} modes but the engine outputs {n_modes}")
    if n_act is not None and side != n_act:
        raise DaemonConfigError(f"{path}: M2C is for {side}x{side} actuators, the DM has {n_act}x{n_act}")
    if not np.all(np.isfinite(m2c)):
        raise DaemonConfigError(f"{path}: M2C contains NaN or Inf")
    return np.ascontiguousarray(m2c, dtype=np.float32)


def sum_channels(channels: list[np.ndarray], out: np.ndarray) -> np.ndarray:
    """Sum equal-shape channel arrays into ``out`` (in place, no allocation)."""
    np.copyto(out, channels[0])
    for ch in channels[1:]:
        np.add(out, ch, out=out)
    return out


class DmCombiner:
    """The loop's DM channel plus the sum of every channel into the combined DM stream.

    Parameters
    ----------
    loop_channel : Stream
        The stream this loop writes (``dm00disp01``).
    other_channels : list of Stream
        Channels owned by others (flat, offsets), read as cached copies.
    combined : Stream
        ``dm00disp``, posted once per processed frame.
    """

    def __init__(self, loop_channel, other_channels: list, combined) -> None:
        self.loop_channel = loop_channel
        self.others = list(other_channels)
        self.combined = combined
        shape = tuple(combined.shape)
        self.loop_cmd = np.zeros(shape, np.float32)
        self._loop_flat = self.loop_cmd.reshape(-1)  # view made once: matmul writes straight into it
        self.total = np.zeros(shape, np.float32)
        self._cache = [np.zeros(shape, np.float32) for _ in self.others]
        self._cache_cnt0 = [-1 for _ in self.others]
        self._others_sum = np.zeros(shape, np.float32)
        self._abs = np.zeros(shape, np.float32)
        self._sat = np.zeros(shape, bool)
        self._total_ok = False  # saturated_sum() left this frame's sum in ``total`` for post_sum()
        self.refresh_others()

    def refresh_others(self) -> bool:
        """Re-read any operator channel whose ``cnt0`` moved; returns whether the cached sum changed."""
        changed = False
        for i, s in enumerate(self.others):
            cnt0 = s.cnt0
            if cnt0 == self._cache_cnt0[i]:
                continue
            if s.write_flag:
                continue  # being written: keep the old copy, retry next frame
            np.copyto(self._cache[i], s.array)
            if s.cnt0 == cnt0 and not s.write_flag:
                self._cache_cnt0[i] = cnt0
                changed = True
        if changed:
            if self._cache:
                sum_channels(self._cache, self._others_sum)
            log.info("DM offset channels changed: %s", ", ".join(s.name for s in self.others))
        return changed

    def set_loop_command(self, m2c: np.ndarray, modecmd: np.ndarray) -> None:
        """Project the modal command onto the loop channel buffer (not yet posted)."""
        project(m2c, modecmd, self._loop_flat)
        self._total_ok = False

    def zero_loop(self) -> None:
        """Loop channel to zero (the DM goes to flat + offsets at the next post)."""
        self.loop_cmd[:] = 0.0
        self._total_ok = False

    def post(self, atime_ns: int | None = None, trigger: tuple | None = None) -> None:
        """Write the channel sum (what the DM applies); it carries the input frame's atime and trigger.

        Call :meth:`post_loop_channel` after it: the loop channel is off the frame -> DM latency path.
        """
        self.refresh_others()
        np.add(self._others_sum, self.loop_cmd, out=self.total)
        _write(self.combined, self.total, atime_ns, trigger)

    def post_loop_channel(self, atime_ns: int | None = None, trigger: tuple | None = None) -> None:
        """Write the loop's own channel (the command summed by the last :meth:`post`)."""
        _write(self.loop_channel, self.loop_cmd, atime_ns, trigger)

    def post_all(self) -> None:
        """Post the channel sum and the loop channel now, outside a frame (after a trip or ``zero`` while no
        frame comes): what the DM shows and what the loop channel says agree at once."""
        self.post()
        self.post_loop_channel()

    def replace_stream(self, old, new) -> None:
        """Use ``new`` wherever ``old`` was (a stream re-created by another process and reopened)."""
        if self.loop_channel is old:
            self.loop_channel = new
        if self.combined is old:
            self.combined = new
        for i, s in enumerate(self.others):
            if s is old:
                self.others[i] = new
                self._cache_cnt0[i] = -1  # re-read it at the next post

    def saturated(self, stroke_um: float) -> int:
        """Actuators of the pending sum (operator channels + loop command) at or beyond ``±stroke_um``."""
        if stroke_um <= 0:
            return 0
        np.add(self._others_sum, self.loop_cmd, out=self._abs)
        np.abs(self._abs, out=self._abs)
        np.greater_equal(self._abs, stroke_um, out=self._sat)
        return int(np.count_nonzero(self._sat))


    # ------------------------------------------------------------------ the trimmed hot path (RtcLoop)
    def saturated_sum(self, stroke_um: float) -> int:
        """:meth:`saturated`, keeping the pending sum in ``total`` for :meth:`post_sum` (one addition, not two)."""
        np.add(self._others_sum, self.loop_cmd, out=self.total)
        self._total_ok = True
        if stroke_um <= 0:
            return 0
        np.abs(self.total, out=self._abs)
        np.greater_equal(self._abs, stroke_um, out=self._sat)
        return int(np.count_nonzero(self._sat))

    def post_sum(self, atime_ns: int | None = None, trigger: tuple | None = None) -> None:
        """:meth:`post`, the sum stored straight into the DM stream's mapping: the sum of :meth:`saturated_sum`
        earlier in this frame when nothing changed since, else computed there."""
        ok, self._total_ok = self._total_ok, False
        if self.refresh_others() or not ok:
            write_sum(self.combined, self._others_sum, self.loop_cmd, atime_ns, trigger)
        else:
            write_sum(self.combined, self.total, None, atime_ns, trigger)


def _write(stream, data: np.ndarray, atime_ns: int | None, trigger: tuple | None) -> None:
    if trigger is None:
        stream.write(data, atime=atime_ns)
    else:
        stream.write(data, atime=atime_ns, trigger=trigger)
