"""The telemetry recorder: follow streams and write every frame to chunk files, never slowing their writers.

Where it sits: a process of its own (``rtc record``) beside the daemon and the camera. Per stream, a reader
thread wakes on its own semaphore (GIL released while it waits) and copies each frame with its counters and
times straight into the next slot of a preallocated ring of chunk records; a writer thread drains the ring to
the current chunk file in contiguous batches. The stream writer never waits for us (ImageStreamIO semantics:
it posts and moves on). When the ring is full the reader still consumes the frame, into a scratch slot, and
counts it in ``drops_queue_full``; frames the reader never saw (it fell behind the stream) are counted from the
``cnt0`` gaps in ``missed_by_reader``. Both totals go in the manifest, and each record's ``missed`` field says
how many frames were lost just before it.

Chunks rotate by size (``rotate_mb``) or age (``rotate_s``); the manifest is rewritten atomically at each
rotation, so a recorder killed at any time leaves a readable session.

A write error (disk full, I/O error) ends the session cleanly: the chunk keeps every record that reached it
whole, frames received after that are counted per stream in ``frames_not_written``, and the final manifest
(``complete: false``, the error in ``errors``) is written into space reserved for it at the start (the
``.reserve`` file, released at stop), so a full disk cannot take the manifest with it.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

from rtc.record.errors import RecordError, RecordWriteError
from rtc.record.events import EventLog, EventTap
from rtc.record.manifest import EVENTS_NAME, Manifest
from rtc.record.reserve import RESERVE_MIN, RESERVE_NAME, SpaceReserve
from rtc.record.settings import RecorderConfig, StreamStatistics
from rtc.record.stream_recorder import StreamRecorder

__all__ = ["RecorderConfig", "StreamStatistics", "Recorder", "StreamRecorder", "RESERVE_NAME"]

log = logging.getLogger(__name__)


class Recorder:
    """One recording session: a :class:`StreamRecorder` per stream, the event log, the manifest.

    Parameters
    ----------
    config : RecorderConfig
        What to record and how.
    writer_gate : threading.Event, optional
        Test hook passed to every stream's writer thread (see :class:`StreamRecorder`).

    Raises
    ------
    RecordError
        The output directory exists and is not empty.
    StreamNotFoundError, TimeoutError
        A stream did not appear within ``open_timeout_s``.
    """

    def __init__(self, config: RecorderConfig, *, writer_gate: threading.Event | None = None) -> None:
        self.config = config
        if not config.streams:
            raise RecordError("no stream to record: name at least one (e.g. 'rtc record camwfs --out DIR')")
        self.directory = Path(config.out)
        if self.directory.exists() and any(self.directory.iterdir()):
            raise RecordError(f"{self.directory}: exists and is not empty; choose a new --out directory")
        created = not self.directory.exists()
        self.directory.mkdir(parents=True, exist_ok=True)
        self.first_stream = config.streams[0]
        self.stop_event = threading.Event()
        self.stop_reason = ""
        self.manifest_lock = threading.Lock()
        self.manifest = Manifest(
            created_utc=datetime.now(timezone.utc).isoformat(),
            host=socket.gethostname(),
            pid=os.getpid(),
            settings={k: (list(v) if isinstance(v, tuple) else v) for k, v in config.__dict__.items()},
        )
        self.reserve = SpaceReserve(self.directory / RESERVE_NAME)
        self.events = EventLog(self.directory / EVENTS_NAME)
        self.manifest.events = {"file": EVENTS_NAME, "endpoint": config.events_endpoint}
        self._tap = EventTap(config.events_endpoint, self.events, config.events_topics) \
            if config.events_endpoint else None
        self.recorders: list[StreamRecorder] = []
        try:
            self.reserve.grow(RESERVE_MIN, strict=True)
            for name in dict.fromkeys(config.streams):
                self.recorders.append(StreamRecorder(name, self, writer_gate))
        except BaseException:
            self._close_readers()
            self.events.close()
            self._remove_partial(created)
            raise
        self.t_start = 0.0

    def start(self) -> Recorder:
        """Start every thread; returns self."""
        if self._tap is not None:
            self._tap.start()
        self.events.add("record", {"action": "start", "streams": list(self.config.streams)})
        self.t_start = time.monotonic()
        for r in self.recorders:
            r.start()
        self.save_manifest()
        return self

    def request_stop(self, reason: str) -> None:
        """Ask every reader to stop (thread-safe; the first reason given is kept)."""
        if not self.stop_event.is_set():
            self.stop_reason = reason
            self.stop_event.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a stop condition (frames, duration, error, :meth:`request_stop`); True if stopped."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.stop_event.is_set():
            if self.config.duration_s and time.monotonic() - self.t_start >= self.config.duration_s:
                self.request_stop(f"duration {self.config.duration_s:g} s")
                break
            if deadline is not None and time.monotonic() >= deadline:
                return False
            self.stop_event.wait(0.05)
        return True

    def stop(self, reason: str = "stopped") -> Manifest:
        """Stop, drain every ring to disk, close chunks and write the final manifest; returns it.

        Never raises for a write error: ``manifest.complete`` is False and ``manifest.errors`` says what failed
        (and, when even the final manifest could not be written, that the one on disk is the last good one).
        """
        self.request_stop(reason)
        for r in self.recorders:
            r.join()
        if self._tap is not None:
            self._tap.stop()
        self.reserve.release()  # the room for what follows, on a full disk
        self.events.add("record", {"action": "stop", "reason": self.stop_reason})
        self.events.close()
        self._close_readers()
        errors = [f"{r.name}: {r.error}" for r in self.recorders if r.error is not None]
        errors += [f"{r.name}: {r.write_error}" for r in self.recorders if r.write_error and r.error is None]
        if self.events.error:
            errors.append(f"events: {self.events.error} ({self.events.lost} event(s) not written)")
        self.manifest.errors = errors
        self.manifest.complete = not self.manifest.errors
        self.manifest.stopped_utc = datetime.now(timezone.utc).isoformat()
        self.manifest.stop_reason = self.stop_reason
        self.save_manifest(final=True)
        return self.manifest

    def save_manifest(self, final: bool = False) -> None:
        """Rewrite the manifest with every closed chunk and the chunks being written (atomic).

        A write error ends the session (:meth:`request_stop`) instead of raising; the last good manifest stays.
        """
        with self.manifest_lock:
            self.manifest.streams = {r.name: r.open_chunk_entry() for r in self.recorders}
            self.manifest.events["count"] = self.events.count
            self.manifest.events["lost"] = self.events.lost
            try:
                size = self.manifest.save(self.directory)
            except RecordWriteError as exc:
                self.manifest.complete = False
                self.request_stop(f"write error: {exc}")
                if final:  # the one on disk is the last good one: say so in what stop() returns
                    msg = f"manifest: {exc} (final manifest NOT written)"
                    self.manifest.errors = [*self.manifest.errors, msg]
                    log.error("%s", msg)
                else:  # the final save, into the released reserve, will tell
                    log.warning("manifest not updated: %s", exc)
                return
            if not final:
                self.reserve.grow(max(RESERVE_MIN, 2 * size + 16 * 1024))

    def summary_lines(self) -> list[str]:
        """What was recorded and what was lost, per stream (the recorder's last words)."""
        m = self.manifest
        lines = []
        for name, e in m.streams.items():
            lines.append(f"{name}: {e.frames_written} frames recorded in {len(e.chunks)} chunk(s); dropped "
                         f"{e.drops} (queue full {e.drops_queue_full}, missed by the reader {e.missed_by_reader})"
                         f"; not written {e.frames_not_written}")
        lines.append(f"stopped: {m.stop_reason}")
        if m.complete:
            lines.append(f"session {self.directory}: complete")
        else:
            lines.append(f"session {self.directory}: INCOMPLETE")
            lines += [f"  error: {e}" for e in m.errors]
        return lines

    def statistics(self) -> list[StreamStatistics]:
        """Live counters, one entry per stream."""
        return [r.statistics() for r in self.recorders]

    def _remove_partial(self, created: bool) -> None:
        """Nothing was recorded (a stream failed to open): leave no half-made session behind."""
        if created:
            shutil.rmtree(self.directory, ignore_errors=True)
            return
        for p in self.directory.iterdir():  # the directory was the user's, empty: empty it again
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)

    def _close_readers(self) -> None:
        for r in self.recorders:
            r.close()

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        if not self.manifest.stopped_utc:
            self.stop("context exit")
