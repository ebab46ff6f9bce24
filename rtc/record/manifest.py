"""The manifest of a recorded session: ``DIR/manifest.json``, rewritten atomically after every chunk.

Where it sits: the recorder owns one :class:`Manifest` and saves it (temp file + rename) whenever a chunk closes,
so a recorder killed at any point leaves a manifest listing every closed chunk plus the one it was writing
(with ``crc32 == -1``). The session reader, ``rtc record info`` and the replayer load it.

Layout of a session directory::

    DIR/manifest.json                  this file
    DIR/events.jsonl                   control changes and daemon events, one JSON object a line (optional)
    DIR/<stream>/<stream>_000000.npy   chunk files (see rtc.record.chunks)
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from rtc.record.chunks import ChunkInfo
from rtc.record.errors import RecordWriteError, SessionFormatError

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "StreamEntry", "Manifest", "MANIFEST_NAME", "EVENTS_NAME",
           "check_chunk_path"]

FORMAT_NAME = "rtc-record"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
EVENTS_NAME = "events.jsonl"


def check_chunk_path(file: str) -> str:
    """``file`` if it is a relative path that stays inside the session directory, else SessionFormatError.

    A manifest is data from wherever the session came from: ``../../etc/passwd`` or ``/etc/passwd`` as a chunk
    name must never be opened (nor, by an import, written).
    """
    p = PurePosixPath(file)
    if not file or p.is_absolute() or ".." in p.parts or "\\" in file or "\x00" in file:
        raise SessionFormatError(f"chunk path {file!r} leaves the session directory; refused (chunk paths are "
                                 f"relative, like '<stream>/<stream>_000000.npy')")
    return file


@dataclass
class StreamEntry:
    """One recorded stream in the manifest.

    Attributes
    ----------
    name : str
        Stream name as recorded.
    shape : list of int
        Numpy shape of one frame.
    dtype : str
        Numpy dtype string of the frame (``"<f4"``).
    inode : int
        Inode of the stream file when recording started (a re-created stream gets a new one).
    frames_written : int
        Frames in the chunks.
    drops_queue_full : int
        Frames the recorder saw but dropped because its queue was full (its writer fell behind).
    missed_by_reader : int
        Frames the stream writer produced that the recorder's reader never saw (it fell behind the stream).
    frames_not_written : int
        Frames the recorder received but could not write (disk full or I/O error ended the session).
    chunks : list of ChunkInfo
        Chunk files in order.
    """

    name: str
    shape: list[int]
    dtype: str
    inode: int = 0
    frames_written: int = 0
    drops_queue_full: int = 0
    missed_by_reader: int = 0
    frames_not_written: int = 0
    chunks: list[ChunkInfo] = field(default_factory=list)

    @property
    def drops(self) -> int:
        """Frames the recorder dropped while recording: queue drops plus reader misses."""
        return self.drops_queue_full + self.missed_by_reader

    @property
    def lost(self) -> int:
        """Every frame of the stream that is not in the recording: drops plus frames not written."""
        return self.drops + self.frames_not_written

    def to_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "chunks"}
        d["drops"] = self.drops
        d["lost"] = self.lost
        d["chunks"] = [c.to_dict() for c in self.chunks]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> StreamEntry:
        return cls(
            name=str(d["name"]),
            shape=[int(n) for n in d["shape"]],
            dtype=str(d["dtype"]),
            inode=int(d.get("inode", 0)),
            frames_written=int(d.get("frames_written", 0)),
            drops_queue_full=int(d.get("drops_queue_full", 0)),
            missed_by_reader=int(d.get("missed_by_reader", 0)),
            frames_not_written=int(d.get("frames_not_written", 0)),
            chunks=[ChunkInfo.from_dict(c) for c in d.get("chunks", [])
                    if check_chunk_path(str(c.get("file", "")) if isinstance(c, dict) else "")],
        )


@dataclass
class Manifest:
    """The whole session description; ``complete`` is set only by a clean stop with nothing lost to an error
    (``errors`` says what went wrong otherwise: a write error, a failed thread)."""

    created_utc: str
    host: str = ""
    pid: int = 0
    complete: bool = False
    stopped_utc: str = ""
    stop_reason: str = ""
    settings: dict = field(default_factory=dict)
    streams: dict[str, StreamEntry] = field(default_factory=dict)
    events: dict = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    daemon: dict = field(default_factory=dict)
    """The daemon's state at the start (``rtc record --control``: endpoint, status, parameter values); {} if
    none was taken (see :mod:`rtc.record.state`)."""

    def to_dict(self) -> dict:
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "created_utc": self.created_utc,
            "stopped_utc": self.stopped_utc,
            "stop_reason": self.stop_reason,
            "complete": self.complete,
            "errors": self.errors,
            "host": self.host,
            "pid": self.pid,
            "settings": self.settings,
            "streams": {n: s.to_dict() for n, s in self.streams.items()},
            "events": self.events,
            "daemon": self.daemon,
        }

    def save(self, directory: Path) -> int:
        """Write ``directory/manifest.json`` atomically (a reader never sees half a manifest); returns its size.

        Raises
        ------
        RecordWriteError
            The file system refused it (disk full, I/O error): the temporary file is removed and the previous
            manifest, if any, is left as it was.
        """
        directory = Path(directory)
        tmp = directory / f".{MANIFEST_NAME}.{os.getpid()}.tmp"
        text = json.dumps(self.to_dict(), indent=1) + "\n"
        try:
            with open(tmp, "w") as f:
                f.write(text)
            os.replace(tmp, directory / MANIFEST_NAME)
        except OSError as exc:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
            raise RecordWriteError(f"{directory / MANIFEST_NAME}: cannot write ({exc.strerror}); the previous "
                                   f"manifest is kept", 0, exc.errno) from None
        return len(text)

    @classmethod
    def load(cls, directory: Path) -> Manifest:
        """Read ``directory/manifest.json``.

        Raises
        ------
        SessionFormatError
            No manifest, not JSON, another format or a newer version.
        """
        path = Path(directory) / MANIFEST_NAME
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise SessionFormatError(
                f"{directory}: no {MANIFEST_NAME}; not a recorded session (record one with 'rtc record')"
            ) from None
        except json.JSONDecodeError as exc:
            raise SessionFormatError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT_NAME:
            raise SessionFormatError(f"{path}: not an {FORMAT_NAME} manifest")
        if int(d.get("version", 0)) > FORMAT_VERSION:
            raise SessionFormatError(
                f"{path}: format version {d.get('version')} is newer than this reader ({FORMAT_VERSION}); upgrade"
            )
        try:
            return cls(
                created_utc=str(d.get("created_utc", "")),
                host=str(d.get("host", "")),
                pid=int(d.get("pid", 0)),
                complete=bool(d.get("complete", False)),
                stopped_utc=str(d.get("stopped_utc", "")),
                stop_reason=str(d.get("stop_reason", "")),
                settings=dict(d.get("settings", {})),
                streams={n: StreamEntry.from_dict(s) for n, s in d.get("streams", {}).items()},
                events=dict(d.get("events", {})),
                errors=[str(e) for e in d.get("errors", [])],
                daemon=dict(d.get("daemon", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise SessionFormatError(f"{path}: malformed entry ({exc!r})") from None
