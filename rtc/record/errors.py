"""Typed errors of the telemetry recorder and the replayer (``rtc.record``).

Where it sits: every failure of reading or writing a recorded session, or of replaying one, derives from
:class:`RecordError`. A damaged chunk raises a :class:`ChunkError` subclass that names the file, so a caller can
skip that chunk and read the rest of the session.
"""

from __future__ import annotations

from rtc.errors import RtcError

__all__ = [
    "RecordError",
    "SessionFormatError",
    "ChunkError",
    "ChunkTruncatedError",
    "ChunkCorruptError",
    "ReplayError",
    "RecordWriteError",
]


class RecordError(RtcError):
    """Base of every error raised by :mod:`rtc.record`."""


class SessionFormatError(RecordError):
    """The directory is not a readable recorded session (no or bad ``manifest.json``, unknown version, or a
    stream name that the manifest does not hold)."""


class ChunkError(RecordError):
    """One chunk file of a session cannot be read; ``path`` names it. Other chunks may still read."""

    def __init__(self, message: str, path: object = None) -> None:
        super().__init__(message)
        self.path = path


class ChunkTruncatedError(ChunkError):
    """A chunk file holds fewer bytes than its header or the manifest says (disk full, copy cut short)."""


class ChunkCorruptError(ChunkError):
    """A chunk file's bytes do not match the checksum in the manifest, or its header is not a chunk header."""


class RecordWriteError(RecordError):
    """Writing the session failed (disk full, I/O error). ``written`` counts the records of the failed batch that
    did reach the file whole; the recorder ends the session with what was lost in the manifest."""

    def __init__(self, message: str, written: int = 0, errno: int | None = None) -> None:
        super().__init__(message)
        self.written = written
        self.errno = errno


class ReplayError(RecordError):
    """A replay cannot run: bad stream mapping, timing mode, or a stream that exists with another shape."""
