"""The simulator's end of the DM stream: opened (or created flat), read across restarts of whoever writes it.

Where it sits: under :class:`sim_hw.process.SimProcess`. The DM stream (``dm00disp``) usually belongs to the
daemon (it writes the channel sum) while the simulator only applies it, and either process may be killed and
restarted at any time. So nothing that happens to the stream ends the simulation:

- missing at start or removed later (looked for every :data:`RETRY_S` while no update comes): created flat
  (this process then writes it until someone else does; a daemon that kept the deleted file reopens the new one);
- its writer died in the middle of a write (``write`` flag left set), the file was truncated, or cannot be read:
  the last command stays applied, a warning is logged once per incident (rate-limited), and the stream is
  opened again every :data:`RETRY_S` until a writer is back;
- re-created by its writer: the reader follows the new file (same shape), as every ``StreamReader`` does;
- another shape (a leftover of another config): :class:`~sim_hw.errors.SimStreamError` at start; later (someone
  re-created it so) warned and ignored until it has the right shape again.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from streams import (
    Frame,
    Stream,
    StreamBrokenError,
    StreamError,
    StreamNotFoundError,
    StreamReader,
    WouldBlock,
    stream_path,
)

from .errors import SimStreamError

__all__ = ["DmLink", "RETRY_S", "WARN_EVERY_S"]

log = logging.getLogger(__name__)

RETRY_S = 0.1        # how often a broken or missing DM stream is looked at again
WARN_EVERY_S = 10.0  # the same DM problem is logged at most this often


class DmLink:
    """Reads DM commands (µm of surface) from the stream ``name`` of shape ``(n_act, n_act)``."""

    def __init__(self, name: str, n_act: int) -> None:
        self.name = name
        self.shape = (n_act, n_act)
        self._stream: Stream | None = None
        self._reader: StreamReader | None = None
        self._retry_at = 0.0
        self._problem = ""       # the current incident ('' when healthy)
        self._warned_at = -1e18
        self.incidents = 0       # DM problems seen (each logged once, then every WARN_EVERY_S)

    # ------------------------------------------------------------------ opening
    def open(self) -> np.ndarray:
        """Open (or create flat) the DM stream; returns a copy of the command it holds now.

        Raises
        ------
        SimStreamError
            The stream exists with another shape or type than the config's DM.
        """
        s = self._open_existing(strict=True)
        if s is None:
            s = self._create_flat()
        self._attach(s)
        return np.array(s.array, np.float32)

    def _open_existing(self, strict: bool) -> Stream | None:
        if not stream_path(self.name).exists():
            return None
        try:
            s = Stream.open(self.name)
        except StreamNotFoundError:
            return None
        except StreamError as exc:
            if strict:  # unreadable leftover at start: nobody can be using it, replace it
                log.warning("DM stream %s is not usable (%s); replacing it with a flat one", self.name, exc)
                return None
            raise
        if s.shape != self.shape or s.dtype != np.float32:
            got = f"{s.shape} {s.dtype}"
            s.close()
            msg = (f"DM stream {self.name!r} has shape {got}, the config's DM needs {self.shape} float32; "
                   f"remove it (rtc streams rm {self.name}) or use a matching config")
            if strict:
                raise SimStreamError(msg)
            raise StreamError(msg)
        return s

    def _create_flat(self) -> Stream:
        s = Stream.create(self.name, self.shape, np.float32, nb_keywords=4)
        s.write(np.zeros(self.shape, np.float32))
        log.info("created flat DM stream %s (%d x %d)", self.name, *self.shape)
        return s

    def _attach(self, s: Stream) -> None:
        self._stream = s
        self._reader = StreamReader(s)

    def _detach(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            except StreamError:
                pass
        if self._stream is not None:
            self._stream.close()
        self._reader = self._stream = None

    def _reattach(self) -> bool:
        """Try to get a working reader again (at most every RETRY_S); True when there is one."""
        if self._reader is not None:
            return True
        now = time.monotonic()
        if now < self._retry_at:
            return False
        self._retry_at = now + RETRY_S
        try:
            s = self._open_existing(strict=False)
            if s is None:
                s = self._create_flat()
                self._note("missing", "the DM stream was missing: created a flat one (its writer reopens it)")
            self._attach(s)
        except StreamError as exc:
            self._note(type(exc).__name__, str(exc))
            self._detach()
            return False
        return True

    # ------------------------------------------------------------------ reading
    def read(self, buf: np.ndarray, timeout: float) -> Frame | None:
        """The next DM update copied into ``buf``, waiting at most ``timeout`` s; None when none came."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return None
            if not self._reattach():
                time.sleep(min(left, RETRY_S))
                continue
            try:
                fr = self._reader.read(timeout=min(left, RETRY_S), out=buf)
            except TimeoutError:
                self._check_removed()
                continue
            except StreamError as exc:
                self._broken(exc)
                time.sleep(max(0.0, min(end - time.monotonic(), RETRY_S)))
                continue
            self._healthy()
            return fr

    def poll(self, buf: np.ndarray) -> bool:
        """Copy a new DM update into ``buf`` if there is one (never waits)."""
        if not self._reattach():
            return False
        try:
            self._reader.read_nowait(out=buf)
        except WouldBlock:
            self._check_removed()
            return False
        except StreamError as exc:
            self._broken(exc)
            return False
        self._healthy()
        return True

    def _check_removed(self) -> None:
        """No update: at most every RETRY_S, see whether the file is gone (then make a flat one)."""
        now = time.monotonic()
        if now < self._retry_at:
            return
        self._retry_at = now + RETRY_S
        if not stream_path(self.name).exists():
            self._detach()
            self._retry_at = 0.0  # _reattach creates it at once

    def _broken(self, exc: StreamError) -> None:
        self._note(type(exc).__name__, f"{exc}; the last command stays applied")
        if type(exc) is not StreamBrokenError:  # resized, closed, ...: this mapping is done with
            self._detach()
            self._retry_at = time.monotonic() + RETRY_S
        # a dead writer's write flag: keep the reader, whose next frame is the successor's first write

    def _note(self, kind: str, message: str) -> None:
        """Log a DM problem: once when it starts (or changes kind), then at most every WARN_EVERY_S."""
        now = time.monotonic()
        if kind != self._problem:
            self.incidents += 1
        if kind != self._problem or now - self._warned_at >= WARN_EVERY_S:
            log.warning("DM stream %s: %s", self.name, message)
            self._warned_at = now
        self._problem = kind

    def _healthy(self) -> None:
        if self._problem:
            log.info("DM stream %s: updates again", self.name)
            self._problem = ""

    @property
    def reader(self) -> StreamReader | None:
        """The current reader (None while the stream is broken or missing)."""
        return self._reader

    def close(self) -> None:
        """Release the reader's semaphore slot and unmap the stream."""
        self._detach()
