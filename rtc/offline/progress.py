"""A dependency-free progress bar for the long orchestration jobs (datagen, calibration, evaluation).

Where it sits: used by :mod:`rtc.offline.datagen`, :mod:`rtc.offline.calibrate` and :mod:`rtc.offline.evaluate`; writes to stderr only.
On a terminal it redraws one line; otherwise (CI, logs) it prints a line at every 10 % so logs stay short.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress"]


class Progress:
    """Counts ``done`` of ``total`` units and shows rate and ETA.

    Parameters
    ----------
    total : int
        Number of units (samples, modes, ...).
    label : str
        Shown in front of the bar.
    unit : str
        Unit name for the rate (``samples`` -> ``samples/s``).
    enabled : bool
        False silences it (tests, ``--quiet``).
    stream : file, optional
        Defaults to ``sys.stderr``.
    """

    def __init__(
        self, total: int, label: str, unit: str = "it", *, enabled: bool = True, stream: TextIO | None = None
    ) -> None:
        self.total = max(int(total), 0)
        self.label = label
        self.unit = unit
        self.enabled = enabled
        self.done = 0
        self._resumed = 0  # units done before this run (a resumed job): not part of the rate
        self._stream = stream if stream is not None else sys.stderr
        self._tty = bool(getattr(self._stream, "isatty", lambda: False)())
        self._t0 = time.monotonic()
        self._last_decile = -1

    def resume(self, n: int) -> None:
        """Count ``n`` units already done by an earlier run (they do not count in the rate) and redraw."""
        self._resumed += n
        self.update(n)

    def update(self, n: int = 1) -> None:
        """Add ``n`` finished units and redraw."""
        self.done += n
        if not self.enabled:
            return
        frac = self.done / self.total if self.total else 1.0
        decile = int(frac * 10)
        if not self._tty and decile == self._last_decile and self.done < self.total:
            return
        self._last_decile = decile
        elapsed = time.monotonic() - self._t0
        new = self.done - self._resumed
        rate = new / elapsed if elapsed > 0 and new > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        bar = "#" * int(frac * 30)
        line = (
            f"{self.label} [{bar:<30}] {self.done}/{self.total} {self.unit} "
            f"{rate:.3g} {self.unit}/s, elapsed {elapsed:.0f} s, eta {eta:.0f} s"
        )
        self._stream.write(("\r" + line) if self._tty else (line + "\n"))
        self._stream.flush()

    def close(self) -> None:
        """Finish the line on a terminal."""
        if self.enabled and self._tty:
            self._stream.write("\n")
            self._stream.flush()
