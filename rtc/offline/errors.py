"""Errors of the training-data, calibration and evaluation orchestration (rtc/datagen*, calibrate, evaluate).

Kept beside those modules because rtc/errors.py belongs to the daemon; both subclass :class:`rtc.errors.RtcError`.
"""

from __future__ import annotations

from rtc.errors import RtcError

__all__ = ["DatagenError", "CalibrationError"]


class DatagenError(RtcError):
    """A training dataset cannot be generated, resumed or read (bad config, mismatched manifest, corrupt chunk).

    The message names the file or key and says how to fix it (delete, regenerate, use another directory).
    """


class CalibrationError(RtcError):
    """An interaction matrix could not be measured or inverted (no signal, shape mismatch, bad cutoff)."""
