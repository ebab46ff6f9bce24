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
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from conftree import bounds
from rtc.record.chunks import ChunkWriter, record_dtype
from rtc.record.clock import now_ns
from rtc.record.errors import RecordError
from rtc.record.events import EventLog, EventTap
from rtc.record.manifest import EVENTS_NAME, Manifest, StreamEntry

__all__ = ["RecorderConfig", "StreamStatistics", "Recorder", "StreamRecorder"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecorderConfig:
    """Settings of one recording session (validated with :func:`conftree.from_dict`)."""

    streams: tuple[str, ...]
    """Stream names to record."""
    out: str
    """Session directory (created; must be empty or absent)."""
    queue: int = field(default=512, metadata=bounds(2, 1_000_000))
    """Ring size per stream, frames (4x64x64 float32: 512 frames = 32 MiB, 0.25 s at 2 kHz)."""
    rotate_mb: float = field(default=1024.0, metadata=bounds(0.0, None, lo_open=True))
    """Start a new chunk once the current one holds this many MB (1e6 bytes)."""
    rotate_s: float = field(default=0.0, metadata=bounds(0.0, None))
    """Start a new chunk once the current one is this old (s); 0 = by size only."""
    frames: int = field(default=0, metadata=bounds(0, None))
    """Stop after this many frames of the first stream; 0 = no limit."""
    duration_s: float = field(default=0.0, metadata=bounds(0.0, None))
    """Stop after this long (s); 0 = no limit (stop with Ctrl-C / SIGTERM)."""
    open_timeout_s: float = field(default=10.0, metadata=bounds(0.0, None))
    """How long to wait for each stream to appear (s)."""
    events_endpoint: str = ""
    """ZeroMQ PUB endpoint of the daemon's telemetry to copy into ``events.jsonl``; empty = none."""
    events_topics: tuple[str, ...] = ("param", "event")
    """Topic prefixes taken from the telemetry endpoint."""


@dataclass(frozen=True)
class StreamStatistics:
    """Live counters of one stream's recorder."""

    name: str
    """Stream name."""
    frames_seen: int
    """Frames the reader received (written + dropped for a full queue)."""
    frames_written: int
    """Frames handed to chunk files."""
    drops_queue_full: int
    """Frames received but dropped because the ring was full."""
    missed_by_reader: int
    """Frames of the stream the reader never received (``cnt0`` gaps)."""
    queue_peak: int
    """Most frames ever waiting in the ring."""
    bytes_written: int
    """Record bytes written to chunk files."""
    chunks: int
    """Chunk files opened so far."""


class StreamRecorder:
    """Reader thread + ring + writer thread for one stream. Built and driven by :class:`Recorder`.

    Parameters
    ----------
    name : str
        Stream to follow.
    session : Recorder
        Owner (directory, config, manifest lock, stop event).
    writer_gate : threading.Event, optional
        Test hook: the writer thread waits for it before writing anything (forces back-pressure).
    """

    def __init__(self, name: str, session: Recorder, writer_gate: threading.Event | None = None) -> None:
        from streams import Stream  # the recorder alone needs streams; `info` does not

        cfg = session.config
        self.name = name
        self.session = session
        stream = Stream.open(name, timeout=cfg.open_timeout_s or None)
        self.shape = tuple(stream.shape)
        self.dtype = np.dtype(stream.dtype)
        inode = int(stream.inode)
        stream.close()
        # The reader attaches in its own thread, at start(): a frame posted between attaching and the first
        # read would be lost (only the newest is in the stream), so nothing may run in between.
        self.reader = None
        self._attached = threading.Event()
        self.rec_dtype = record_dtype(self.shape, self.dtype)
        self.ring = np.zeros(cfg.queue, self.rec_dtype)  # zeros touches the pages: no faults while recording
        self._scratch = np.zeros(self.shape, self.dtype)
        # Per-field views of the ring, made once: filling a slot is then plain element stores.
        self._data = self.ring["data"]
        self._meta = {f: self.ring[f] for f in self.rec_dtype.names if f != "data"}
        self.entry = StreamEntry(name=name, shape=list(self.shape), dtype=self.dtype.str, inode=inode)
        (session.directory / name).mkdir(exist_ok=True)
        self.head = 0  # frames put in the ring (reader thread only)
        self.tail = 0  # frames taken out (writer thread only)
        self.seen = 0
        self.queue_peak = 0
        self._last_cnt0: int | None = None  # gaps count from where we attached
        self._pending_missed = 0
        self._wake = threading.Event()
        self._reader_done = threading.Event()
        self._gate = writer_gate
        self._chunk: ChunkWriter | None = None
        self._chunk_t0 = 0.0
        self._chunk_index = 0
        self.error: BaseException | None = None
        self._threads = [
            threading.Thread(target=self._guard(self._read_loop), name=f"record-read-{name}", daemon=True),
            threading.Thread(target=self._guard(self._write_loop), name=f"record-write-{name}", daemon=True),
        ]

    # -- threads ---------------------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the threads; returns once the reader is attached (so callers can order attachments)."""
        self._open_chunk()
        for t in self._threads:
            t.start()
        self._attached.wait(max(self.session.config.open_timeout_s, 1.0))

    def join(self, timeout: float | None = None) -> None:
        for t in self._threads:
            t.join(timeout)

    def _guard(self, fn):
        def run() -> None:
            try:
                fn()
            except BaseException as exc:  # a dead recorder thread must stop the session, not vanish
                log.exception("recorder thread for %s failed", self.name)
                self.error = exc
                self.session.request_stop(f"error in {self.name}: {exc}")
                self._reader_done.set()
                self._wake.set()

        return run

    def _read_loop(self) -> None:
        from streams import StreamReader

        try:
            # every_frame: when we fall behind a stream with a circular buffer, catch up from it in order
            self.reader = StreamReader(self.name, every_frame=True)
            self._last_cnt0 = int(self.reader.last_cnt0)
        finally:
            self._attached.set()
        q = len(self.ring)
        limit = self.session.config.frames if self.session.first_stream == self.name else 0
        stop = self.session.stop_event
        while not stop.is_set():
            full = self.head - self.tail >= q
            i = self.head % q
            try:
                frame = self.reader.read(out=self._scratch if full else self._data[i], timeout=0.1)
            except TimeoutError:
                continue
            cnt0 = int(frame.cnt0)
            if self._last_cnt0 is not None and cnt0 > self._last_cnt0 + 1:
                gap = cnt0 - self._last_cnt0 - 1
                self.entry.missed_by_reader += gap
                self._pending_missed += gap
            self._last_cnt0 = cnt0
            self.seen += 1
            if full and self.head - self.tail < q:  # the writer freed a slot while we waited: keep the frame
                self._data[i][...] = self._scratch
                full = False
            if full:
                self.entry.drops_queue_full += 1
                self._pending_missed += 1
                continue
            m = self._meta
            m["cnt0"][i] = cnt0
            m["cnt1"][i] = frame.cnt1
            m["atime_ns"][i] = frame.atime_ns
            m["writetime_ns"][i] = frame.writetime_ns
            m["recv_ns"][i] = now_ns()
            m["trigger_cnt0"][i] = frame.trigger_cnt0 or 0
            m["trigger_inode"][i] = frame.trigger_inode or 0
            m["missed"][i] = self._pending_missed
            self._pending_missed = 0
            self.head += 1  # publish the slot only once it is complete (writer reads slots below head)
            self.queue_peak = max(self.queue_peak, self.head - self.tail)
            self._wake.set()
            if limit and self.head >= limit:
                self.session.request_stop(f"{limit} frames of {self.name}")
                break
        self._reader_done.set()
        self._wake.set()

    def _write_loop(self) -> None:
        q = len(self.ring)
        if self._gate is not None:
            self._gate.wait()
        while True:
            self._wake.wait(0.1)
            self._wake.clear()
            done = self._reader_done.is_set()  # read before draining, so nothing published after is lost
            while self.tail < self.head:
                start = self.tail % q
                end = min(start + (self.head - self.tail), q)  # a contiguous run of the ring
                self._chunk.append(self.ring[start:end])
                self.tail += end - start
                self._maybe_rotate()
            if not self._chunk_fresh() and self.session.config.rotate_s and \
                    time.monotonic() - self._chunk_t0 >= self.session.config.rotate_s:
                self._rotate()
            if done and self.tail >= self.head:
                break
        self._close_chunk()
        self.session.save_manifest()

    # -- chunks ----------------------------------------------------------------------------------------------
    def _chunk_fresh(self) -> bool:
        return self._chunk is None or self._chunk.n_frames == 0

    def _open_chunk(self) -> None:
        rel = f"{self.name}/{self.name}_{self._chunk_index:06d}.npy"
        self._chunk_index += 1
        self._chunk = ChunkWriter(self.session.directory / rel, self.rec_dtype, rel)
        self._chunk_t0 = time.monotonic()

    def _close_chunk(self) -> None:
        if self._chunk is None:
            return
        with self.session.manifest_lock:  # a concurrent manifest save sees the chunk either open or closed
            info = self._chunk.close()
            self._chunk = None
            if info.n_frames == 0:
                os.unlink(self.session.directory / info.file)  # no empty chunk files in a session
            else:
                self.entry.chunks.append(info)
                self.entry.frames_written += info.n_frames

    def _maybe_rotate(self) -> None:
        cfg = self.session.config
        if self._chunk.nbytes >= cfg.rotate_mb * 1e6 or (
            cfg.rotate_s and time.monotonic() - self._chunk_t0 >= cfg.rotate_s
        ):
            self._rotate()

    def _rotate(self) -> None:
        self._close_chunk()
        self._open_chunk()
        self.session.save_manifest()  # lists the new open chunk: a crash from here on still finds its frames

    def open_chunk_entry(self) -> StreamEntry:
        """The manifest entry including the chunk being written (``crc32 == -1``), for crash recovery."""
        e = StreamEntry(**{**self.entry.__dict__, "chunks": list(self.entry.chunks)})
        ch = self._chunk
        if ch is not None:
            e.chunks.append(ch.info(closed=False))
            e.frames_written += ch.n_frames
        return e

    def statistics(self) -> StreamStatistics:
        ch = self._chunk
        return StreamStatistics(
            name=self.name,
            frames_seen=self.seen,
            frames_written=self.tail,
            drops_queue_full=self.entry.drops_queue_full,
            missed_by_reader=self.entry.missed_by_reader,
            queue_peak=self.queue_peak,
            bytes_written=sum(c.nbytes for c in self.entry.chunks) + (ch.nbytes if ch else 0),
            chunks=self._chunk_index,
        )

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()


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
        self.events = EventLog(self.directory / EVENTS_NAME)
        self.manifest.events = {"file": EVENTS_NAME, "endpoint": config.events_endpoint}
        self._tap = EventTap(config.events_endpoint, self.events, config.events_topics) \
            if config.events_endpoint else None
        self.recorders: list[StreamRecorder] = []
        try:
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
        """Stop, drain every ring to disk, close chunks and mark the manifest complete; returns it."""
        self.request_stop(reason)
        for r in self.recorders:
            r.join()
        if self._tap is not None:
            self._tap.stop()
        self.events.add("record", {"action": "stop", "reason": self.stop_reason})
        self.events.close()
        self._close_readers()
        errors = [f"{r.name}: {r.error}" for r in self.recorders if r.error is not None]
        self.manifest.complete = not errors
        self.manifest.stopped_utc = datetime.now(timezone.utc).isoformat()
        self.manifest.stop_reason = "; ".join(errors) or self.stop_reason
        self.save_manifest()
        return self.manifest

    def save_manifest(self) -> None:
        """Rewrite the manifest with every closed chunk and the chunks being written (atomic)."""
        with self.manifest_lock:
            self.manifest.streams = {r.name: r.open_chunk_entry() for r in self.recorders}
            self.manifest.events["count"] = self.events.count
            self.manifest.save(self.directory)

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
