"""``Frame``: one consistent frame as a reader returns it (its own module so that the fast path can build it)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One consistent frame.

    Attributes
    ----------
    data : numpy.ndarray
        The pixels (the ``out`` array when one was given).
    cnt0 : int
        Frame counter of this frame.
    cnt1 : int
        ``cnt1`` at the time of the frame.
    atime_ns, writetime_ns : int
        Acquisition and write times, CLOCK_ISIO (TAI where defined) nanoseconds.
    missed : int
        Frames written since the previous frame this reader returned, and skipped.
    trigger_cnt0, trigger_inode : int
        From ``streamproctrace[0]``: ``cnt0`` and inode of the input frame that triggered this write (0 if the
        writer did not record one).
    """

    data: np.ndarray
    cnt0: int
    cnt1: int
    atime_ns: int
    writetime_ns: int
    missed: int
    trigger_cnt0: int
    trigger_inode: int
