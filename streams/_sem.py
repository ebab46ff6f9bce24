"""glibc ``sem_*`` calls, through :mod:`ctypes`, on the unnamed process-shared semaphores inside a stream file.

ImageStreamIO 2.00 keeps its ``sem_t`` objects in the mapped file (no named semaphores), so ``posix_ipc`` cannot
reach them; ctypes can, and a ctypes foreign call releases the GIL while it blocks. All functions take the
absolute address of a ``sem_t`` inside a live mapping; the callers keep the mapping alive.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import time

from ._layout import Timespec

_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
# The same library without GIL release, for the two calls that never block (post, trywait): releasing and
# re-taking the GIL is most of a ctypes call's cost (~0.8 us -> ~0.5 us), and on the writer every post sits
# between the frame being complete and the reader waking. Errors are read back through the checked wrappers.
_libc_nogil = ctypes.PyDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)

_sem_init = _libc.sem_init
_sem_init.argtypes = (ctypes.c_void_p, ctypes.c_int, ctypes.c_uint)
_sem_init.restype = ctypes.c_int
_sem_post = _libc.sem_post
_sem_post.argtypes = (ctypes.c_void_p,)
_sem_post.restype = ctypes.c_int
raw_sem_post = _libc_nogil.sem_post  # unchecked (returns 0 or -1), GIL held (never blocks): the writer's hot loop
raw_sem_post.argtypes = (ctypes.c_void_p,)
raw_sem_post.restype = ctypes.c_int
_sem_trywait = _libc_nogil.sem_trywait
_sem_trywait.argtypes = (ctypes.c_void_p,)
_sem_trywait.restype = ctypes.c_int
_sem_timedwait = _libc.sem_timedwait
_sem_timedwait.argtypes = (ctypes.c_void_p, ctypes.POINTER(Timespec))
_sem_timedwait.restype = ctypes.c_int
_sem_getvalue = _libc.sem_getvalue
_sem_getvalue.argtypes = (ctypes.c_void_p, ctypes.POINTER(ctypes.c_int))
_sem_getvalue.restype = ctypes.c_int


def _raise(what: str) -> None:
    err = ctypes.get_errno()
    raise OSError(err, f"{what}: {os.strerror(err)}")


def sem_init(addr: int, value: int = 0) -> None:
    """Initialise a process-shared semaphore at ``addr`` (``sem_init(addr, pshared=1, value)``)."""
    if _sem_init(addr, 1, value) != 0:
        _raise("sem_init")


def sem_post(addr: int) -> None:
    """Post (increment) the semaphore at ``addr``."""
    if _sem_post(addr) != 0:
        _raise("sem_post")


def sem_trywait(addr: int) -> bool:
    """Decrement the semaphore if it is positive; return False (EAGAIN) if it is zero."""
    if _sem_trywait(addr) == 0:
        return True
    if ctypes.get_errno() in (errno.EAGAIN, errno.EINTR):
        return False
    _raise("sem_trywait")
    return False  # not reached


class SemValue:
    """Reusable ``int`` out-parameter for :func:`sem_getvalue` (no allocation per call)."""

    def __init__(self) -> None:
        self.c = ctypes.c_int(0)
        self.ref = ctypes.byref(self.c)


def sem_getvalue(addr: int, out: SemValue | None = None) -> int:
    """Return the current value of the semaphore at ``addr``."""
    out = out or SemValue()
    if _sem_getvalue(addr, out.ref) != 0:
        _raise("sem_getvalue")
    return out.c.value


def sem_flush(addr: int) -> int:
    """Drain stale posts (value × ``sem_trywait``, like ``ImageStreamIO_semflush``); return how many."""
    n = 0
    while sem_trywait(addr):
        n += 1
    return n


class Waiter:
    """Timed waits on one semaphore, with a preallocated absolute-deadline ``timespec``.

    ``sem_timedwait`` compares its deadline with CLOCK_REALTIME (POSIX), whatever clock the stream's
    timestamps use, so the deadline is built from :func:`time.time_ns`.
    """

    def __init__(self, addr: int) -> None:
        self.addr = addr
        self._ts = Timespec()
        self._ref = ctypes.byref(self._ts)

    def wait(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` seconds (GIL released); True if a post was taken, False on timeout.

        EINTR is retried with the same absolute deadline (Python signal handlers run in between, so Ctrl-C
        still interrupts).
        """
        if _sem_trywait(self.addr) == 0:  # fast path: a post is already there, no syscall
            return True
        self._ts.set_ns(time.time_ns() + max(0, int(timeout_s * 1e9)))
        while True:
            if _sem_timedwait(self.addr, self._ref) == 0:
                return True
            err = ctypes.get_errno()
            if err == errno.ETIMEDOUT:
                return False
            if err != errno.EINTR:
                raise OSError(err, f"sem_timedwait: {os.strerror(err)}")
