"""Disk space held back for a session's last words: the final manifest and event lines on a full disk.

Where it sits: the recorder (:mod:`rtc.record.recorder`) reserves it when a session starts, grows it with the
manifest at each rotation, and releases it at stop, just before the final manifest is written. The space is
allocated (``posix_fallocate``, or real zeros where a file system has no fallocate), so a full disk cannot take
it: a recording that fills the disk still ends with a whole manifest saying what was lost.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from rtc.record.errors import RecordError

__all__ = ["RESERVE_NAME", "RESERVE_MIN", "SpaceReserve"]

RESERVE_NAME = ".reserve"
# At least this much, and twice the manifest's size (the recorder asks for that at each rotation).
RESERVE_MIN = 128 * 1024


class SpaceReserve:
    """One reserve file; :meth:`grow` to hold more, :meth:`release` to give it all back."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.nbytes = 0

    def grow(self, nbytes: int, strict: bool = False) -> None:
        """Hold ``nbytes`` in the file (no-op when it holds that much already).

        Raises
        ------
        RecordError
            Only with ``strict`` (the session's start): the disk has not even that much free. Otherwise a failure
            is silent: the next chunk write meets the same full disk and ends the session with its summary.
        """
        if nbytes <= self.nbytes:
            return
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o644)
            try:
                try:
                    os.posix_fallocate(fd, 0, nbytes)
                except OSError as exc:
                    if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                        raise
                    os.pwrite(fd, bytes(nbytes - self.nbytes), self.nbytes)  # no fallocate here: real zeros
            finally:
                os.close(fd)
            self.nbytes = nbytes
        except OSError as exc:
            if strict:
                raise RecordError(f"{self.path.parent}: cannot reserve {nbytes // 1024} KiB for the session's "
                                  f"manifest ({exc.strerror}); free some space or record elsewhere") from None

    def release(self) -> None:
        """Delete the file (its space is what the final manifest is written into)."""
        try:
            self.path.unlink(missing_ok=True)
        except OSError:
            pass
        self.nbytes = 0
