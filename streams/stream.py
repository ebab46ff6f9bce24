"""``Stream``: one ImageStreamIO 2.00 stream file mapped into this process (writer side, and the base of readers).

Every process of the RTC (camera, simulator, daemon, DM, recorder) talks through these files. Creation is
atomic (a hidden temporary file, filled, then ``rename()``d over the name), at mode 0660 by default set with
``fchmod`` (the process umask is never touched). Writes follow the C library's order exactly: ``write = 1`` ->
pixels -> circular buffer -> times -> ``cnt0 += 1`` -> ``write = 0`` -> post every semaphore whose value is below
10, recording our PID in ``semWritePID``. Stores are plain x86-64 stores (TSO keeps them in program order, which
is all ImageStreamIO's newer atomic macros compile to there).
"""

from __future__ import annotations

import ctypes
import logging
import mmap
import os
import struct
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from . import _create, _keywords, _sem
from ._env import CLOCK_ISIO, pid_alive, shm_dir, stream_path
from ._layout import (DATATYPES, METADATA_SIZE, NB_PROCTRACE, SEM_T_SIZE, SEMAPHORE_MAXVAL, CBFrameMD, Keyword,
                      Layout, Metadata, NotReadyError, ProcTrace, layout_for, validate)
from .errors import (StreamBrokenError, StreamBusyError, StreamClosedError, StreamError, StreamNotFoundError,
                     StreamValueError)

if TYPE_CHECKING:
    from .reader import StreamReader

log = logging.getLogger(__name__)

Trigger = tuple[int, int, int, int]  # (trigger_inode, trigger_cnt0, sem_index, procstart_ns)

# Word indices of the header fields the hot path touches, in the uint64 view ``Stream._mdq`` (byte 288 = write in
# ``Stream._mdb``); streamproctrace[0] is read through ``_trq`` (uint64). Stores go through these memoryviews
# (~40 ns each) or one precompiled struct pack for adjacent fields, instead of ctypes fields (~300 ns, nested
# Timespec ~700 ns); values are masked to the field width, which is exactly what a ctypes store does.
_ATIME, _INODE, _CNT0, _CNT1, _WRITE = 23, 29, 33, 34, 288
_M64, _M32, _NS = (1 << 64) - 1, (1 << 32) - 1, 1_000_000_000
_ATIME_OFF = 8 * _ATIME
_TIMES = struct.Struct("<QQQQ")  # atime, writetime; tv_sec masked to 64 bits as a ctypes store would
_TRACE = struct.Struct("<iIQQQQQIiQ")  # STREAM_PROC_TRACE, 64 bytes (mode, pid, inode, 2 timespecs, semindex, ...)
assert _TRACE.size == 64
_clock_ns = time.clock_gettime_ns
# A process writes several streams per input frame with the same atime and trigger objects (the daemon: DM,
# modes, commands, timing): their conversion to header words is kept for the last object seen (one tuple
# swap: atomic under the GIL, and holding the key keeps its identity unique).
_atime_memo: tuple = (None, (0, 0))
_trigger_memo: tuple = (None, (0, 0, 0, 0, 0))


class Stream:
    """A mapped ImageStreamIO 2.00 stream. Use :meth:`create` (writer) or :meth:`open`; not the constructor.

    Attributes
    ----------
    name : str
        Stream name (``md->name``).
    path : pathlib.Path
        The file (as opened; may be a symlink).
    shape : tuple of int
        numpy C-order shape, ``reversed(size[:naxis])``.
    dtype : numpy.dtype
        Pixel type.
    array : numpy.ndarray
        Zero-copy view of the data area. Write it only inside :meth:`writing` (or follow with :meth:`post`).
    layout : Layout
        Section offsets of the file.
    """

    def __init__(self, path: Path, mm: mmap.mmap, lay: Layout, file_id: tuple[int, int]) -> None:
        self.path = path
        self.layout = lay
        self._mm: mmap.mmap | None = mm
        self._file_id = file_id
        self._pid = os.getpid()
        self._md = Metadata.from_buffer(mm)
        self.name: str = self._md.name.decode("ascii", "replace")
        self.dtype: np.dtype = DATATYPES[lay.datatype]
        self.shape: tuple[int, ...] = tuple(reversed(lay.size))
        self.array: np.ndarray = np.frombuffer(mm, self.dtype, lay.nelement, lay.data).reshape(self.shape)
        # flat views of the metadata for the readers' hot path (a memoryview index costs ~40 ns, a ctypes
        # nested-struct access ~300 ns): uint64 words (cnt0 = [33], cnt1 = [34], atime = [23:25],
        # writetime = [25:27]) and bytes (write = [288])
        self._mdq = memoryview(mm)[:METADATA_SIZE].cast("Q")
        self._mdb = memoryview(mm)[:METADATA_SIZE]
        self._trq = memoryview(mm)[lay.proctrace: lay.proctrace + 64].cast("Q")
        self._trace_off = lay.proctrace
        self._kw = (Keyword * lay.nb_kw).from_buffer(mm, lay.kw)
        self._read_pids = np.frombuffer(mm, np.int32, lay.nb_sem, lay.sem_read_pid)
        self._write_pids = np.frombuffer(mm, np.int32, lay.nb_sem, lay.sem_write_pid)
        self._wpid_mv = memoryview(mm)[lay.sem_write_pid: lay.sem_write_pid + 4 * lay.nb_sem].cast("i")
        self._trace = (ProcTrace * NB_PROCTRACE).from_buffer(mm, lay.proctrace)
        self._cb_md = (CBFrameMD * lay.cbsize).from_buffer(mm, lay.cb_md) if lay.cbsize else None
        self._cb = (np.frombuffer(mm, self.dtype, lay.nelement * lay.cbsize, lay.cb_data)
                    .reshape((lay.cbsize,) + self.shape) if lay.cbsize else None)
        self._base = ctypes.c_char.from_buffer(mm)
        base = ctypes.addressof(self._base)
        self._sem_addrs = [base + lay.sem + SEM_T_SIZE * i for i in range(lay.nb_sem)]
        self._semlog_addr = base + lay.semlog
        # sem_t value words as uint32 (value of semaphore i at [8 * i]; semlog right after), for post()
        self._semvals = memoryview(mm)[lay.sem: lay.semlog + SEM_T_SIZE].cast("I")
        self._post_list = [(8 * i, i, a) for i, a in enumerate(self._sem_addrs)]
        self._semlog_k = 8 * lay.nb_sem

    # ------------------------------------------------------------------ creation / opening
    @classmethod
    def create(cls, name: str, shape: tuple[int, ...], dtype: np.dtype | type | str = np.float32, *,
               nb_keywords: int = 0, nb_sem: int = 10, cbsize: int = 0, mode: int = 0o660,
               imagetype: int = 0x2, exist_ok: Literal["replace", "reuse", "error"] = "replace") -> Stream:
        """Create (or replace) stream ``name`` and return it, mapped, with this process as owner.

        Parameters
        ----------
        name : str
            Stream name (file ``<shm_dir()>/<name>.im.shm``).
        shape : tuple of int
            numpy shape, 1 to 3 axes; ``(z, y, x)`` is stored as ISIO ``size = [x, y, z]``.
        dtype : numpy dtype
            One of the 13 ISIO types (uint8 ... complex128, float16 = code 13).
        nb_keywords, nb_sem, cbsize : int
            Keyword slots, semaphores (= maximum concurrent readers), fast circular-buffer depth.
        mode : int
            File permission bits, applied with ``fchmod`` (umask-independent). Readers need write access.
        imagetype : int
            ISIO imagetype flags (default MATH_DATA).
        exist_ok : {'replace', 'reuse', 'error'}
            If the name exists: replace it atomically (open readers detect the new inode and reopen); reuse it
            when it is a valid stream with the same shape, dtype and counts (readers stay attached), else
            replace; or raise :class:`StreamBusyError`.

        Raises
        ------
        StreamValueError
            Bad name, shape, dtype or counts.
        StreamBusyError
            ``exist_ok='error'`` and the stream exists.
        """
        lay = layout_for(shape, dtype, nb_keywords, nb_sem, cbsize, imagetype)
        if exist_ok not in ("replace", "reuse", "error"):
            raise StreamValueError(f"exist_ok={exist_ok!r} must be 'replace', 'reuse' or 'error'")
        final = stream_path(name)
        if final.exists():
            if exist_ok == "error":
                raise StreamBusyError(f"stream {name!r} already exists at {final}; remove it (rtc streams rm "
                                      f"{name}) or pass exist_ok='replace'")
            if exist_ok == "reuse":
                reused = cls._try_reuse(name, lay)
                if reused is not None:
                    return reused
        mm, st = _create.create_file(final, name, lay, mode)
        return cls(final, mm, lay, (st.st_dev, st.st_ino))

    @classmethod
    def _try_reuse(cls, name: str, lay: Layout) -> Stream | None:
        try:
            s = cls.open(name)
        except StreamError as exc:
            log.info("stream %s: existing file not reusable (%s); replacing it", name, exc)
            return None
        old = s.layout
        if (old.size, old.datatype, old.nb_kw, old.nb_sem, old.cbsize) != (
                lay.size, lay.datatype, lay.nb_kw, lay.nb_sem, lay.cbsize):
            s.close()
            return None
        s._md.ownerPID = os.getpid()
        return s

    @classmethod
    def open(cls, name: str, *, timeout: float | None = None) -> Stream:
        """Open and validate an existing stream.

        Parameters
        ----------
        name : str
            Stream name.
        timeout : float or None
            Seconds to wait for the file to appear and become ready; None = do not wait.

        Raises
        ------
        StreamNotFoundError
            No such stream (after ``timeout``).
        StreamFormatError
            The file is not an ImageStreamIO 2.00 stream we understand (nothing is written into it).
        StreamError
            No write permission on the file (readers need it, as in ImageStreamIO).
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                return cls._open_once(name)
            except (StreamNotFoundError, NotReadyError):
                if deadline is None or time.monotonic() >= deadline:
                    raise
                time.sleep(0.01)

    @classmethod
    def _open_once(cls, name: str) -> Stream:
        path = stream_path(name)
        try:
            fd = os.open(path, os.O_RDWR)
        except FileNotFoundError:
            raise StreamNotFoundError(f"stream {name!r} not found: no {path} (is its writer running? "
                                      f"MILK_SHM_DIR={os.environ.get('MILK_SHM_DIR', '')!r})") from None
        except PermissionError:
            raise StreamError(f"stream {name!r}: no read-write permission on {path}; readers need it "
                              "(ImageStreamIO semantics): fix the file mode or group") from None
        try:
            st = os.fstat(fd)
            head = os.pread(fd, METADATA_SIZE, 0)
            md = Metadata.from_buffer_copy(head.ljust(METADATA_SIZE, b"\0"))
            lay = validate(md, st.st_size, str(path))  # before mapping: never touch a file we do not understand
            mm = mmap.mmap(fd, st.st_size)
        finally:
            os.close(fd)
        return cls(path, mm, lay, (st.st_dev, st.st_ino))

    # ------------------------------------------------------------------ header fields
    def _live(self) -> Metadata:
        if self._mm is None:
            raise StreamClosedError(f"stream {self.name!r} is closed; open it again")
        return self._md

    @property
    def nbytes(self) -> int:
        """Bytes of one frame (``imdatamemsize``)."""
        return self.layout.data_bytes

    @property
    def cnt0(self) -> int:
        """Frame counter (+1 per write)."""
        if self._mm is None:
            self._live()  # raises StreamClosedError
        return self._mdq[_CNT0]

    @property
    def cnt1(self) -> int:
        """Last slice written in a 3-D rolling buffer (writer-managed)."""
        if self._mm is None:
            self._live()
        return self._mdq[_CNT1]

    @property
    def write_flag(self) -> bool:
        """True while a writer is modifying the data."""
        if self._mm is None:
            self._live()
        return bool(self._mdb[_WRITE])

    @property
    def inode(self) -> int:
        """Inode recorded in the header at creation (``md->inode``)."""
        if self._mm is None:
            self._live()
        return self._mdq[_INODE]

    @property
    def creator_pid(self) -> int:
        return self._live().creatorPID

    @property
    def owner_pid(self) -> int:
        """PID of the process that owns (writes) the stream; 0 = unset (C ``createIm`` leaves it 0)."""
        return self._live().ownerPID

    @property
    def cbsize(self) -> int:
        return self.layout.cbsize

    @property
    def cb_index(self) -> int:
        return self._live().CBindex

    @property
    def cb_cycle(self) -> int:
        return self._live().CBcycle

    @property
    def nb_sem(self) -> int:
        return self.layout.nb_sem

    @property
    def closed(self) -> bool:
        return self._mm is None

    def times(self) -> tuple[int, int]:
        """Return ``(atime_ns, writetime_ns)`` of the last write, CLOCK_ISIO (TAI where defined) nanoseconds."""
        md = self._live()
        return md.atime.ns(), md.writetime.ns()

    def writer_pid(self) -> int:
        """Best guess of the writing process: ownerPID, else the last poster (semWritePID), else creatorPID."""
        md = self._live()
        if md.ownerPID > 0:
            return md.ownerPID
        posted = [int(p) for p in self._write_pids if p > 0]
        return posted[0] if posted else md.creatorPID

    def state(self) -> str:
        """``'ok'``; ``'broken'`` (writer dead with ``write == 1``); ``'stale'`` (writer process is gone)."""
        md = self._live()
        alive = pid_alive(self.writer_pid())
        if md.write and not alive:
            return "broken"
        return "ok" if alive else "stale"

    def reader_pids(self) -> list[int]:
        """PIDs registered in ``semReadPID`` that are alive."""
        self._live()
        return [int(p) for p in self._read_pids if p > 0 and pid_alive(int(p))]

    def trace(self, index: int = 0) -> ProcTrace:
        """A copy of ``streamproctrace[index]`` (what triggered the last write, if the writer recorded it)."""
        self._live()
        return ProcTrace.from_buffer_copy(self._trace[index])

    # ------------------------------------------------------------------ keywords
    @property
    def keywords(self) -> dict[str, int | float | str]:
        """Used keyword slots as ``{name: value}`` ('L' int, 'D' float, 'S' str)."""
        self._live()
        return _keywords.read_all(self._kw)

    def keyword_comments(self) -> dict[str, str]:
        """``{name: comment}`` of the used keyword slots."""
        self._live()
        return _keywords.read_comments(self._kw)

    def set_keyword(self, name: str, value: int | float | str, comment: str = "") -> None:
        """Set a keyword (existing slot of that name, else the first free one). See :func:`_keywords.write`."""
        self._live()
        _keywords.write(self._kw, self.name, name, value, comment)

    # ------------------------------------------------------------------ writing
    def write(self, frame: np.ndarray, *, atime: int | None = None, cnt1: int | None = None,
              trigger: Trigger | None = None) -> int:
        """Write one frame in the C library's order and wake every reader.

        Parameters
        ----------
        frame : array_like
            Exactly :attr:`shape`; cast to :attr:`dtype` under numpy's 'same_kind' rule.
        atime : int, optional
            Acquisition time to propagate (ns, CLOCK_ISIO); default = the write time.
        cnt1 : int, optional
            New ``cnt1`` (slice index of a rolling buffer); default: unchanged.
        trigger : (trigger_inode, trigger_cnt0, sem_index, procstart_ns), optional
            Recorded in ``streamproctrace[0]`` so readers can trace this frame to its input.

        Returns
        -------
        int
            The new ``cnt0``.

        Raises
        ------
        StreamValueError
            Wrong shape or an unsafe cast; the stream is left untouched.
        """
        if self._mm is None:
            self._live()  # raises StreamClosedError
        if frame.__class__ is not np.ndarray:
            frame = np.asarray(frame)
        if frame.shape != self.shape:
            raise StreamValueError(f"stream {self.name!r}: frame shape {frame.shape} != stream shape {self.shape}")
        dt = frame.dtype
        if dt is not self.dtype and not np.can_cast(dt, self.dtype, "same_kind"):  # identity: the usual case
            raise StreamValueError(f"stream {self.name!r}: cannot write {frame.dtype} into {self.dtype} "
                                   "(cast it explicitly)")
        self._mdb[_WRITE] = 1
        self.array[...] = frame  # the cast was checked above ('same_kind'): same result as np.copyto, cheaper
        return self._finish(self._md, atime, cnt1, trigger)

    @contextmanager
    def writing(self, *, atime: int | None = None, cnt1: int | None = None,
                trigger: Trigger | None = None) -> Iterator[np.ndarray]:
        """Zero-copy write: ``with s.writing() as buf: buf[...] = ...``; on exit times, cnt0, write=0, post.

        If the body raises, ``write`` is cleared and nothing is posted (the data area may hold a partial frame).
        """
        md = self._live()
        md.write = 1
        try:
            yield self.array
        except BaseException:
            md.write = 0
            raise
        self._finish(md, atime, cnt1, trigger)

    def _finish(self, md: Metadata, atime: int | None, cnt1: int | None, trigger: Trigger | None) -> int:
        global _atime_memo, _trigger_memo
        t = _clock_ns(CLOCK_ISIO)
        if self._cb is not None:
            self._write_cb(md, t, atime, cnt1)
        mm = self._mm
        sec, nsec = divmod(t, _NS)
        # atime and writetime are adjacent timespecs: one pack (a memoryview store per word costs ~4x more)
        if atime is None:
            _TIMES.pack_into(mm, _ATIME_OFF, sec & _M64, nsec, sec & _M64, nsec)
        else:
            key, a = _atime_memo
            if key is not atime:
                a = divmod(int(atime), _NS)
                _atime_memo = (atime, a)
            _TIMES.pack_into(mm, _ATIME_OFF, a[0] & _M64, a[1], sec & _M64, nsec)
        if cnt1 is not None:
            md.cnt1 = cnt1
        if trigger is not None:
            key, v = _trigger_memo
            if key is not trigger:
                p_sec, p_nsec = divmod(int(trigger[3]), _NS)
                v = (int(trigger[0]) & _M64, p_sec & _M64, p_nsec, int(trigger[2]) & _M32, int(trigger[1]) & _M64)
                _trigger_memo = (trigger, v)
            # the whole streamproctrace[0] in one store; triggermode SEMAPHORE (3), triggerstatus RECEIVED (2)
            _TRACE.pack_into(mm, self._trace_off, 3, self._pid & _M32, v[0], v[1], v[2], sec & _M64, nsec, v[3], 2,
                             v[4])
        q = self._mdq
        cnt0 = q[_CNT0] + 1
        q[_CNT0] = cnt0
        self._mdb[_WRITE] = 0
        self.post()
        return cnt0

    def _write_cb(self, md: Metadata, t: int, atime: int | None, cnt1: int | None) -> None:
        lay = self.layout
        slot = md.CBindex + 1
        if slot >= lay.cbsize:
            slot = 0
            md.CBcycle += 1
        # The C library leaves CircBuff_md zero; we fill it so readers can date each slot and catch up on
        # missed frames. cnt0 is cleared before the data is overwritten and set after: a reader that sees
        # the same cnt0 before and after its copy got an untouched slot.
        cmd = self._cb_md[slot]
        cmd.cnt0 = 0
        self._cb[slot] = self.array
        cmd.cnt0 = md.cnt0 + 1
        cmd.cnt1 = md.cnt1 if cnt1 is None else cnt1
        cmd.atime.set_ns(t if atime is None else atime)
        cmd.writetime.set_ns(t)
        md.CBindex = slot

    def post(self) -> None:
        """Post every semaphore whose value is below 10 (recording our PID in semWritePID), then semlog.

        Values are read straight from the mapping (the low 32 bits of glibc's 64-bit ``sem_t`` word, exactly what
        ``sem_getvalue`` returns on x86-64): several times cheaper than 10 ``sem_getvalue`` calls, and only
        semaphores below 10 cost a ``sem_post``.
        """
        if self._mm is None:
            raise StreamClosedError(f"stream {self.name!r} is closed; open it again")
        pid, post, vals, wpids = self._pid, _sem.raw_sem_post, self._semvals, self._wpid_mv
        for k, i, addr in self._post_list:
            if vals[k] < SEMAPHORE_MAXVAL:
                if post(addr):
                    _sem.sem_post(addr)  # failed: let the checked wrapper raise the OSError
                wpids[i] = pid
        if vals[self._semlog_k] < SEMAPHORE_MAXVAL:
            post(self._semlog_addr)

    # ------------------------------------------------------------------ circular buffer
    def cb_frames(self, *, ordered: bool = True) -> np.ndarray:
        """Copy of the fast circular buffer.

        Parameters
        ----------
        ordered : bool
            True: only the filled slots, oldest first (the newest is the current frame). False: all
            ``cbsize`` slots in slot order.

        Returns
        -------
        numpy.ndarray
            ``(n, *shape)``; empty if the stream has no circular buffer.
        """
        md = self._live()
        if self._cb is None:
            return np.empty((0,) + self.shape, self.dtype)
        raw = self._cb.copy()
        if not ordered:
            return raw
        n, idx = self.layout.cbsize, md.CBindex
        order = list(range(1, idx + 1)) if md.CBcycle == 0 else [(idx + 1 + k) % n for k in range(n)]
        return raw[order]

    def snapshot(self, max_tries: int = 1000) -> tuple[np.ndarray, int]:
        """Consistent copy of the current frame without claiming a reader slot (for tools).

        Returns
        -------
        (numpy.ndarray, int)
            The frame and its ``cnt0``.

        Raises
        ------
        StreamBrokenError
            No consistent copy after ``max_tries`` (a writer holding ``write == 1``, alive or dead).
        """
        md = self._live()
        for _ in range(max_tries):
            if md.write:
                time.sleep(0.0005)
                continue
            c = md.cnt0
            data = self.array.copy()
            if not md.write and md.cnt0 == c:
                return data, c
        raise StreamBrokenError(f"stream {self.name!r}: no consistent copy (write=1 held by PID "
                                f"{self.writer_pid()}, {'alive' if pid_alive(self.writer_pid()) else 'dead'})")

    # ------------------------------------------------------------------ readers and lifetime
    def reader(self, **kwargs: object) -> StreamReader:
        """A :class:`~streams.reader.StreamReader` on this mapping (claims its own semaphore slot)."""
        from .reader import StreamReader

        return StreamReader(self, **kwargs)  # type: ignore[arg-type]

    def close(self) -> None:
        """Unmap. Views of :attr:`array` held elsewhere keep the mapping alive until they are dropped."""
        mm, self._mm = self._mm, None
        if mm is None:
            return
        for attr in ("_md", "_kw", "_trace", "_cb_md", "_base"):
            setattr(self, attr, None)
        self._read_pids = self._write_pids = self._cb = None  # type: ignore[assignment]
        for view in (self._semvals, self._mdq, self._mdb, self._trq, self._wpid_mv):
            view.release()
        self._post_list = []
        self._sem_addrs = []
        self.array = np.empty((0,), self.dtype)
        try:
            mm.close()
        except BufferError:  # a caller still holds a view: the mapping is released with it
            pass

    def unlink(self) -> None:
        """Remove the file (if it is still ours: same inode) and close."""
        try:
            st = os.stat(self.path)
            if (st.st_dev, st.st_ino) == self._file_id:
                os.unlink(self.path)
        except FileNotFoundError:
            pass
        self.close()

    def __enter__(self) -> Stream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._mm is None else f"cnt0={self._md.cnt0}"
        return f"Stream({self.name!r}, shape={self.shape}, dtype={self.dtype}, {state})"


def list_streams(directory: Path | None = None) -> list[str]:
    """Names of the ``*.im.shm`` files in the stream directory, sorted (hidden temporaries excluded)."""
    d = directory or shm_dir()
    return sorted(p.name[: -len(".im.shm")] for p in d.glob("*.im.shm") if not p.name.startswith("."))
