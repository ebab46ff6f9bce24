"""Chunk files of a recorded session: one ``.npy`` file of per-frame records, written append-only.

Where it sits: the recorder's writer thread appends batches of records from its ring (:class:`ChunkWriter`);
the session reader, ``rtc record info`` and the replayer read them back (:func:`read_chunk`).

Why ``.npy``: zero dependencies beyond numpy, readable everywhere (``np.load(path, mmap_mode="r")``), memory
mappable, and appendable: the header is written with room for any frame count and rewritten on close, so the
bytes of every frame go to disk once, in order. FITS or HDF5 would add a dependency for no gain here.

Each chunk is a 1-D structured array, one record per frame: the counters and times of the streams ``Frame``
plus the time the recorder received it, then the frame itself::

    cnt0 u8 | cnt1 u8 | atime_ns i8 | writetime_ns i8 | recv_ns i8 | trigger_cnt0 u8 | trigger_inode u8 |
    missed u8 | data <dtype>(shape)

``missed`` counts frames of the stream lost just before this one (the reader fell behind the writer or the
recorder's queue was full), so gaps are visible frame by frame as well as in the manifest totals.
The manifest keeps a CRC-32 of the data section (everything after the header) of every closed chunk.
"""

from __future__ import annotations

import ast
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtc.record.errors import ChunkCorruptError, ChunkTruncatedError, RecordWriteError

__all__ = ["META_FIELDS", "record_dtype", "ChunkInfo", "ChunkWriter", "read_chunk", "scan_chunk"]

# Per-frame metadata fields, all 8 bytes so the data field starts 64-byte aligned within the record.
META_FIELDS: tuple[tuple[str, str], ...] = (
    ("cnt0", "<u8"),
    ("cnt1", "<u8"),
    ("atime_ns", "<i8"),
    ("writetime_ns", "<i8"),
    ("recv_ns", "<i8"),
    ("trigger_cnt0", "<u8"),
    ("trigger_inode", "<u8"),
    ("missed", "<u8"),
)

_MAGIC = b"\x93NUMPY\x01\x00"
# Room for the frame count in the header: rewritten in place on close, so its length must never change.
_COUNT_WIDTH = 20


def record_dtype(shape: tuple[int, ...], dtype: np.dtype | str) -> np.dtype:
    """The structured dtype of one chunk record for frames of ``shape`` and ``dtype``.

    Parameters
    ----------
    shape : tuple of int
        Numpy shape of one frame (the stream's shape).
    dtype : numpy dtype or str
        Element type of the frame; stored little-endian as streams are.
    """
    dt = np.dtype(dtype).newbyteorder("<") if np.dtype(dtype).itemsize > 1 else np.dtype(dtype)
    return np.dtype([*META_FIELDS, ("data", dt, tuple(int(n) for n in shape))])


def _header_bytes(dtype: np.dtype, n_frames: int) -> bytes:
    """A v1.0 npy header for ``(n_frames,)`` records, of a length that does not depend on ``n_frames``."""
    descr = np.lib.format.dtype_to_descr(dtype)
    count = f"{n_frames}".ljust(_COUNT_WIDTH)  # spaces inside the tuple are valid Python literal syntax
    text = "{'descr': %r, 'fortran_order': False, 'shape': (%s,), }" % (descr, count)
    total = len(_MAGIC) + 2 + len(text) + 1
    pad = (-total) % 64
    text = text + " " * pad + "\n"
    return _MAGIC + len(text).to_bytes(2, "little") + text.encode("latin1")


@dataclass(frozen=True)
class ChunkInfo:
    """What the manifest records about one chunk file.

    Attributes
    ----------
    file : str
        File name relative to the session directory (``<stream>/<stream>_000000.npy``).
    n_frames : int
        Frames (records) in the chunk.
    nbytes : int
        Size of the data section in bytes (file size minus header).
    crc32 : int
        CRC-32 of the data section; ``-1`` for a chunk that was never closed (recorder killed).
    first_cnt0, last_cnt0 : int
        Stream counters of the first and last frame (0 when empty).
    first_atime_ns, last_atime_ns : int
        Acquisition times of the first and last frame (ns, stream clock).
    """

    file: str
    n_frames: int
    nbytes: int
    crc32: int
    first_cnt0: int = 0
    last_cnt0: int = 0
    first_atime_ns: int = 0
    last_atime_ns: int = 0

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict) -> ChunkInfo:
        return cls(**{k: int(v) if k != "file" else str(v) for k, v in d.items()})


class ChunkWriter:
    """Append records to one chunk file; :meth:`close` fixes the header and returns its :class:`ChunkInfo`.

    Parameters
    ----------
    path : Path
        The ``.npy`` file to create (its parent must exist).
    dtype : numpy dtype
        The record dtype from :func:`record_dtype`.
    rel_name : str
        The name recorded in the manifest (relative to the session directory).
    """

    def __init__(self, path: Path, dtype: np.dtype, rel_name: str) -> None:
        self.path = Path(path)
        self.dtype = dtype
        self.rel_name = rel_name
        self.n_frames = 0
        self.nbytes = 0
        self._crc = 0
        self._first: np.void | None = None
        self._last: np.void | None = None
        self._header = _header_bytes(dtype, 0)
        try:
            self._f = open(self.path, "wb", buffering=0)  # we write big batches ourselves; no extra copy
        except OSError as exc:
            raise RecordWriteError(f"chunk {rel_name}: cannot create ({exc.strerror})", 0, exc.errno) from None
        try:
            self._write_all(memoryview(self._header))
        except OSError as exc:
            self._f.close()
            self.path.unlink(missing_ok=True)  # no header-less file left behind
            raise RecordWriteError(f"chunk {rel_name}: cannot write its header ({exc.strerror})", 0,
                                   exc.errno) from None

    def _write_all(self, mv: memoryview) -> int:
        """Write every byte of ``mv`` (a raw file may take only part of it, e.g. just before the disk is full)."""
        done = 0
        try:
            while done < mv.nbytes:
                n = self._f.write(mv[done:])
                done += n or 0
        except OSError as exc:
            exc.bytes_done = done  # how far it got, for the caller's accounting
            raise
        return done

    def append(self, records: np.ndarray) -> None:
        """Write a contiguous batch of records (``records.dtype == self.dtype``).

        Raises
        ------
        RecordWriteError
            The file system refused the bytes (disk full, I/O error). The records that reached the file whole
            stay in the chunk (counted and in its CRC); a partial record is cut off again, so the chunk stays
            valid. ``written`` says how many of the batch were kept.
        """
        if records.dtype != self.dtype or not records.flags.c_contiguous:
            raise ValueError(f"chunk {self.rel_name}: records must be contiguous {self.dtype}")
        if len(records) == 0:
            return
        mv = memoryview(records).cast("B")
        try:
            self._write_all(mv)
        except OSError as exc:
            whole = getattr(exc, "bytes_done", 0) // self.dtype.itemsize
            self._account(records[:whole])
            try:  # drop the partial record: the file ends on a record boundary again
                os.ftruncate(self._f.fileno(), len(self._header) + self.nbytes)
                self._f.seek(len(self._header) + self.nbytes)
            except OSError:
                pass  # the reader keeps whole records only, whatever the size
            raise RecordWriteError(f"chunk {self.rel_name}: write failed ({exc.strerror}); kept {whole} of "
                                   f"{len(records)} frames of the batch", whole, exc.errno) from None
        self._account(records)

    def _account(self, records: np.ndarray) -> None:
        if len(records) == 0:
            return
        self._crc = zlib.crc32(memoryview(records).cast("B"), self._crc)
        if self._first is None:
            self._first = records[0][["cnt0", "atime_ns"]].copy()
        self._last = records[-1][["cnt0", "atime_ns"]].copy()
        self.n_frames += len(records)
        self.nbytes += records.nbytes

    def info(self, closed: bool = True) -> ChunkInfo:
        """The chunk's manifest entry; ``closed=False`` gives the entry of a chunk still being written."""
        f, last = self._first, self._last
        return ChunkInfo(
            file=self.rel_name,
            n_frames=self.n_frames,
            nbytes=self.nbytes,
            crc32=self._crc if closed else -1,
            first_cnt0=int(f["cnt0"]) if f is not None else 0,
            last_cnt0=int(last["cnt0"]) if last is not None else 0,
            first_atime_ns=int(f["atime_ns"]) if f is not None else 0,
            last_atime_ns=int(last["atime_ns"]) if last is not None else 0,
        )

    def close(self) -> ChunkInfo:
        """Rewrite the header with the final frame count, close the file and return its entry.

        If the header cannot be rewritten (I/O error), the entry is that of an unclosed chunk (``crc32 == -1``):
        its whole records are still recovered from the file size.
        """
        closed = True
        if not self._f.closed:
            try:
                self._f.seek(0)
                self._write_all(memoryview(_header_bytes(self.dtype, self.n_frames)))
            except OSError:
                closed = False
            finally:
                try:
                    self._f.close()
                except OSError:
                    closed = False
        return self.info(closed=closed)


def _read_header(path: Path) -> tuple[np.dtype, int, int]:
    """(record dtype, frame count in the header, data offset) of a chunk file."""
    try:
        with open(path, "rb") as fp:
            magic = fp.read(8)
            if magic != _MAGIC:
                raise ChunkCorruptError(f"chunk {path}: not an npy v1.0 chunk file (bad magic {magic!r})", path)
            hlen = int.from_bytes(fp.read(2), "little")
            text = fp.read(hlen).decode("latin1")
            if len(text) != hlen:
                raise ChunkTruncatedError(f"chunk {path}: file ends inside its header", path)
    except FileNotFoundError:
        raise ChunkTruncatedError(f"chunk {path}: file is missing", path) from None
    try:
        header = ast.literal_eval(text.strip())
        dtype = np.lib.format.descr_to_dtype(header["descr"])
        (n_frames,) = header["shape"]
    except (ValueError, SyntaxError, KeyError, TypeError) as exc:
        raise ChunkCorruptError(f"chunk {path}: unreadable header ({exc})", path) from None
    if "data" not in (dtype.names or ()):
        raise ChunkCorruptError(f"chunk {path}: header is not a recorder chunk (no 'data' field)", path)
    return dtype, int(n_frames), 10 + hlen


def scan_chunk(path: Path) -> tuple[np.dtype, int]:
    """(record dtype, whole records present) of a chunk, from its header and its size on disk.

    Used to recover a chunk that was never closed (header count 0): its complete records are still good.
    """
    dtype, _, offset = _read_header(path)
    size = os.path.getsize(path)
    return dtype, max(0, size - offset) // dtype.itemsize


def read_chunk(path: Path, info: ChunkInfo | None = None, *, verify: bool = True, mmap: bool = True) -> np.ndarray:
    """Read one chunk as a 1-D structured array (``arr["data"]`` is the frame cube, ``arr["cnt0"]``...).

    Parameters
    ----------
    path : Path
        The chunk file.
    info : ChunkInfo, optional
        Its manifest entry: the frame count and CRC-32 are checked against it. Without it (or for a chunk that
        was never closed, ``crc32 == -1``) the whole records on disk are returned.
    verify : bool
        Compute the CRC-32 of the data section and compare (about 1 GB/s).
    mmap : bool
        Memory-map the file (read-only) instead of reading it into memory.

    Raises
    ------
    ChunkTruncatedError
        The file is shorter than its frame count says.
    ChunkCorruptError
        The header is not a chunk header, or the checksum does not match.
    """
    path = Path(path)
    dtype, n_header, offset = _read_header(path)
    size = os.path.getsize(path)
    n_disk = max(0, size - offset) // dtype.itemsize
    closed = info is not None and info.crc32 >= 0
    if closed:
        n = info.n_frames
        if n_header != n:
            raise ChunkCorruptError(f"chunk {path}: header says {n_header} frames, manifest {n}", path)
    else:
        n = n_header if n_header else n_disk  # an unclosed chunk: keep the whole records that reached disk
    if n_disk < n:
        raise ChunkTruncatedError(
            f"chunk {path}: truncated, holds {n_disk} of {n} frames ({size} bytes); "
            f"skip it with on_error='skip' to read the rest of the session",
            path,
        )
    if n == 0:
        return np.empty(0, dtype=dtype)
    if mmap:
        arr = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=(n,))
    else:
        arr = np.fromfile(path, dtype=dtype, count=n, offset=offset)
    if verify and closed:
        crc = zlib.crc32(memoryview(np.ascontiguousarray(arr)).cast("B"))
        if crc != info.crc32:
            raise ChunkCorruptError(
                f"chunk {path}: checksum mismatch (crc32 {crc:#010x}, manifest {info.crc32:#010x}); "
                f"the file was altered after recording",
                path,
            )
    return arr
