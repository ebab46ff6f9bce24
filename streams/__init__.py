"""Shared-memory image streams, byte-compatible with milk/CACAO ImageStreamIO 2.00, in pure Python.

Layout of the package (lowest first):

- ``_layout``   the C structs, datatype codes, section offsets, open-time validation
- ``_env``      stream directory (``$MILK_SHM_DIR`` -> ``/milk/shm`` -> ``/tmp``), CLOCK_ISIO, PID liveness
- ``_sem``      glibc ``sem_*`` on the semaphores inside the file (ctypes, GIL released while waiting)
- ``_keywords`` keyword slots L/D/S
- ``_slots``    reader semaphore-slot claiming under a host-wide lock
- ``stream``    :class:`Stream`: create/open/write/keywords/circular buffer
- ``reader``    :class:`StreamReader`, :class:`Frame`: waits, seqlock copies, missed frames, reopen
- ``cli``       ``rtc streams list|show|save|monitor|rm|purge``;  ``bench``: ``rtc bench streams``
"""

from ._env import CLOCK_ISIO, CLOCK_ISIO_NAME, now_ns, shm_dir, stream_path
from .errors import (StreamBrokenError, StreamBusyError, StreamClosedError, StreamError, StreamFormatError,
                     StreamNotFoundError, StreamValueError, WouldBlock)
from .reader import Frame, StreamReader
from .stream import Stream, list_streams

__all__ = [
    "CLOCK_ISIO",
    "CLOCK_ISIO_NAME",
    "Frame",
    "Stream",
    "StreamBrokenError",
    "StreamBusyError",
    "StreamClosedError",
    "StreamError",
    "StreamFormatError",
    "StreamNotFoundError",
    "StreamReader",
    "StreamValueError",
    "WouldBlock",
    "list_streams",
    "now_ns",
    "shm_dir",
    "stream_path",
]
