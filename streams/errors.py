"""Typed errors of the ``streams`` package (ImageStreamIO 2.00 shared-memory streams).

Every error a caller can meet when creating, opening, writing or reading a stream derives from
:class:`StreamError`. Waits that run out raise the built-in :class:`TimeoutError`, as everywhere in the project.
"""

from __future__ import annotations

__all__ = [
    "StreamError",
    "StreamFormatError",
    "StreamNotFoundError",
    "StreamBusyError",
    "StreamBrokenError",
    "StreamResizedError",
    "StreamClosedError",
    "StreamValueError",
    "WouldBlock",
]


class StreamError(Exception):
    """Base of every error raised by :mod:`streams`."""


class StreamFormatError(StreamError):
    """The file is not an ImageStreamIO 2.00 stream this library understands (version, sizes, counts, type).

    Nothing is ever written into such a file.
    """


class StreamNotFoundError(StreamError, FileNotFoundError):
    """No stream file of that name in the stream directory (or it never became ready)."""


class StreamBusyError(StreamError):
    """A shared resource is taken: every semaphore slot has a live reader, or the name exists already."""


class StreamBrokenError(StreamError):
    """The stream cannot deliver frames: its writer died mid-write (``write == 1``), or it was re-created
    with a shape/type that an open reader cannot follow."""


class StreamResizedError(StreamBrokenError):
    """The stream file's size changed under an open mapping (``truncate`` or another tool): touching the pages
    past the new end would kill the process with SIGBUS, so nothing is touched; re-create the stream."""


class StreamClosedError(StreamError):
    """The stream or reader object was closed; open a new one."""


class StreamValueError(StreamError, ValueError):
    """A bad argument: stream name, shape, dtype, frame shape, keyword name or value."""


class WouldBlock(StreamError):
    """``read_nowait()`` found no new frame."""
