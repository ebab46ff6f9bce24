"""Progress lines of ``rtc record`` and ``rtc replay`` that read well on a terminal and in a pipe or log.

Where it sits: the two command lines call :meth:`ProgressLine.due` often (a few times a second) and
:meth:`ProgressLine.show` when it says so. On a terminal the line is redrawn in place (``\\r``) at every call;
anywhere else (a pipe, a log file, systemd's journal) a whole line is printed at most every ``interval_s``
seconds or each time another ``step`` of the job is done, so the output never runs together.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["ProgressLine"]


class ProgressLine:
    """One progress line on ``stream`` (stderr by default).

    Parameters
    ----------
    stream : file, optional
        Where to write; its ``isatty()`` chooses the mode unless ``tty`` is given.
    tty : bool, optional
        Force the mode (tests).
    interval_s : float
        Off a terminal: the longest time between two lines (s).
    step : float
        Off a terminal: also print each time the done fraction passes another multiple of this (0.1 = every 10 %).
    """

    def __init__(self, stream: TextIO | None = None, *, tty: bool | None = None, interval_s: float = 5.0,
                 step: float = 0.1) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) if tty is None else tty
        self.interval_s = interval_s
        self.step = step
        self.lines = 0
        self._last_t = time.monotonic()
        self._last_step = 0
        self._width = 0
        self._open = False  # a terminal line is drawn without its newline

    def due(self, fraction: float | None = None) -> bool:
        """Whether a line should be shown now (always on a terminal)."""
        if self.tty:
            return True
        if time.monotonic() - self._last_t >= self.interval_s:
            return True
        return fraction is not None and self.step > 0 and int(fraction / self.step + 1e-9) > self._last_step

    def show(self, text: str, fraction: float | None = None) -> None:
        """Print ``text``: redrawn in place on a terminal, else as a line of its own."""
        self._last_t = time.monotonic()
        if fraction is not None and self.step > 0:
            self._last_step = int(fraction / self.step + 1e-9)  # 0.3 / 0.1 is 2.999...
        if self.tty:
            pad = " " * max(0, self._width - len(text))  # wipe the end of a longer previous line
            self.stream.write("\r" + text + pad)
            self._width = len(text)
            self._open = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self.lines += 1

    def update(self, text: str, fraction: float | None = None) -> None:
        """:meth:`show` when :meth:`due`."""
        if self.due(fraction):
            self.show(text, fraction)

    def close(self) -> None:
        """End a terminal line (so what follows starts on a line of its own)."""
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False
