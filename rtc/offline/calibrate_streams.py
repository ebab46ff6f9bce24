"""Calibration through streams: poke the DM stream, read the camera stream (a real bench, or ``rtc sim``).

Where it sits: the bench-side :class:`rtc.offline.calibrate.SensorBackend`. A modal shape becomes a DM command with the
mode-to-command matrix (µm surface per nm, docs/architecture.md) on top of a flat, written to the DM stream; after
``settle_frames`` camera frames (the loop delay and DM settling) the next ``average_frames`` frames are averaged,
which beats the camera noise down by sqrt(average_frames). The flat is written back on :meth:`close`.

Only stream I/O lives here; the push-pull arithmetic and the SVD are in :mod:`rtc.offline.calibrate`.
"""

from __future__ import annotations

import numpy as np

from rtc.offline.errors import CalibrationError
from streams import Stream, StreamError, StreamReader

__all__ = ["StreamsBackend"]


class StreamsBackend:
    """:class:`rtc.offline.calibrate.SensorBackend` over a DM stream and a camera stream.

    Parameters
    ----------
    dm_stream : str
        DM stream to write, float32 (n_act, n_act) µm surface (e.g. ``dm00disp`` without a channel combiner,
        or a free combiner channel such as ``dm00disp02``).
    camera_stream : str
        Camera stream, (2P, 2P).
    m2c : ndarray, shape (n_act*n_act, n_modes)
        µm of surface per nm of modal coefficient.
    flat : ndarray, shape (n_act, n_act), optional
        Command under every poke (default zeros), µm.
    wavelength_nm : float
        WFS wavelength (for the default push-pull amplitude).
    settle_frames, average_frames : int
        Camera frames skipped after each DM write, then averaged.
    timeout_s : float
        Per camera frame.
    modulated : bool, optional
        Recorded in the calibration's metadata.

    Raises
    ------
    CalibrationError
        The DM stream's shape does not match ``m2c``.
    """

    def __init__(self, dm_stream: str, camera_stream: str, m2c: np.ndarray, *, flat: np.ndarray | None = None,
                 wavelength_nm: float = 875.0, settle_frames: int = 2, average_frames: int = 4,
                 timeout_s: float = 2.0, modulated: bool | None = None, border: int = 2) -> None:
        self.border = int(border)  # zero frame inside each engine crop (the default preprocessing of calibrate)
        self.m2c = np.asarray(m2c, dtype=np.float64)
        self.n_modes = int(self.m2c.shape[1])
        self.wavelength_nm = float(wavelength_nm)
        self.modulated = modulated
        self.settle_frames = int(settle_frames)
        self.average_frames = max(int(average_frames), 1)
        self.timeout_s = float(timeout_s)
        try:
            self.dm = Stream.open(dm_stream, timeout=timeout_s)
            self.camera = StreamReader(camera_stream, open_timeout=timeout_s)
        except (StreamError, TimeoutError) as exc:
            raise CalibrationError(f"streams backend: {exc}") from None
        n_act2 = int(np.prod(self.dm.shape))
        if n_act2 != self.m2c.shape[0]:
            raise CalibrationError(f"DM stream {dm_stream} has {n_act2} actuators but m2c has {self.m2c.shape[0]} "
                                   "rows; use the M2C of this DM")
        self.flat = np.zeros(self.dm.shape, np.float32) if flat is None else np.asarray(flat, np.float32)
        self._acc = np.zeros(self.camera.shape, np.float64)

    def reference_frame(self) -> np.ndarray:
        """Average frame with the flat applied."""
        return self.measure(np.zeros(self.n_modes))

    def measure(self, coeffs_nm: np.ndarray) -> np.ndarray:
        """Apply flat + m2c @ coeffs_nm, wait ``settle_frames``, return the mean of ``average_frames`` frames.

        Raises
        ------
        TimeoutError
            No camera frame within ``timeout_s`` (camera or simulator stopped).
        """
        cmd = self.flat + (self.m2c @ np.asarray(coeffs_nm, np.float64)).reshape(self.dm.shape).astype(np.float32)
        self.dm.write(cmd)
        for _ in range(self.settle_frames):
            self.camera.read(timeout=self.timeout_s)
        self._acc[...] = 0.0
        for _ in range(self.average_frames):
            self._acc += self.camera.read(timeout=self.timeout_s).data
        return (self._acc / self.average_frames).astype(np.float32)

    def close(self) -> None:
        """Write the flat back and release the streams."""
        try:
            self.dm.write(self.flat)
        finally:
            self.camera.close()
            self.dm.close()
