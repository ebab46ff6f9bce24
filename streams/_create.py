"""Atomic creation of a stream file, filled exactly as ``ImageStreamIO_createIm`` fills it.

Used by :meth:`streams.Stream.create`. The file is built under a hidden temporary name in the stream directory
(so readers never see a half-made stream, and ``list`` skips it), given to its group with ``fchown`` if asked,
set to its mode with ``fchmod`` (the process umask is never changed, unlike the C library's ``umask(0)``),
sized, filled with the version string last, and ``rename()``d over the final name: an existing stream is
replaced in one step, and its readers detect the new inode.
"""

from __future__ import annotations

import ctypes
import mmap
import os
import secrets
from pathlib import Path

import numpy as np

from . import _sem
from ._env import now_ns
from ._layout import NB_PROCTRACE, SEM_T_SIZE, VERSION, Keyword, Layout, Metadata, ProcTrace
from .errors import StreamError


def create_file(final: Path, name: str, lay: Layout, mode: int,
                gid: int | None = None) -> tuple[mmap.mmap, int, os.stat_result]:
    """Create ``final`` atomically for stream ``name`` with layout ``lay``; return its mapping, fd and stat.

    Parameters
    ----------
    final : pathlib.Path
        ``<dir>/<name>.im.shm``.
    name : str
        Stream name (already validated).
    lay : Layout
        The file layout (already validated).
    mode : int
        Permission bits, applied with ``fchmod``.
    gid : int, optional
        Group to give the file to (``fchown``), before it gets its final name.

    Raises
    ------
    StreamError
        The group cannot be set (not root, not a member of it).
    """
    tmp = final.with_name(f".{final.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, mode)
    try:
        if gid is not None:
            try:
                os.fchown(fd, -1, gid)
            except PermissionError:
                raise StreamError(f"stream {name!r}: cannot give {final} to group {gid} (this process is "
                                  "neither root nor a member of it); check MILK_SHM_GROUP / group=") from None
        os.fchmod(fd, mode)  # after fchown, which may clear the setgid bit
        os.ftruncate(fd, lay.total)  # zero-filled, like the C library's lseek + 1-byte write
        st = os.fstat(fd)
        mm = mmap.mmap(fd, lay.total)
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    try:
        _init_file(mm, name, lay, st.st_ino)
        os.rename(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        mm.close()
        os.close(fd)
        raise
    return mm, fd, st


def _init_file(mm: mmap.mmap, name: str, lay: Layout, inode: int) -> None:
    """Fill a zeroed, correctly sized mapping as ``ImageStreamIO_createIm`` does; the version string last."""
    md = Metadata.from_buffer(mm)
    t = now_ns()
    md.name = name.encode("ascii")
    md.naxis = len(lay.size)
    for i, n in enumerate(lay.size):
        md.size[i] = n
    md.nelement = lay.nelement
    md.datatype = lay.datatype
    md.imagetype = lay.imagetype
    md.creationtime.set_ns(t)
    md.lastaccesstime.set_ns(t)
    md.creatorPID = md.ownerPID = os.getpid()
    md.shared = 1
    md.inode = inode
    md.location = -1
    md.sem = lay.nb_sem
    md.NBproctrace = NB_PROCTRACE
    md.NBkw = lay.nb_kw
    md.CBsize = lay.cbsize
    md.imdatamemsize = lay.data_bytes
    for kw in (Keyword * lay.nb_kw).from_buffer(mm, lay.kw):
        kw.type = b"N"
    base_obj = ctypes.c_char.from_buffer(mm)
    base = ctypes.addressof(base_obj)
    for i in range(lay.nb_sem):
        _sem.sem_init(base + lay.sem + SEM_T_SIZE * i, 0)
    # semlog stays all-zero, as in ImageStreamIO 2.00 (never initialised there either)
    np.frombuffer(mm, np.int32, lay.nb_sem, lay.sem_read_pid)[:] = -1
    np.frombuffer(mm, np.int32, lay.nb_sem, lay.sem_write_pid)[:] = -1  # as the C library: nobody posted yet
    for tr in (ProcTrace * NB_PROCTRACE).from_buffer(mm, lay.proctrace):
        tr.trigsemindex = -1
    md.version = VERSION
