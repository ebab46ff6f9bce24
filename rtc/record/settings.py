"""Settings and live counters of a recording session (``rtc record``), apart from the threads that use them.

Where it sits: :class:`RecorderConfig` is validated by :func:`conftree.from_dict` from the command line and
drives :class:`rtc.record.recorder.Recorder`; :class:`StreamStatistics` is what the recorder reports while it
runs (progress lines, benchmarks).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from conftree import bounds

__all__ = ["RecorderConfig", "StreamStatistics"]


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
    frames_not_written: int
    """Frames received but lost to a write error (disk full)."""
    queue_peak: int
    """Most frames ever waiting in the ring."""
    bytes_written: int
    """Record bytes written to chunk files."""
    chunks: int
    """Chunk files opened so far."""
