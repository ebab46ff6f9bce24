"""glibc ``sem_*`` calls, through :mod:`ctypes`, on the unnamed process-shared semaphores inside a stream file.

ImageStreamIO 2.00 keeps its ``sem_t`` objects in the mapped file (no named semaphores), so ``posix_ipc`` cannot
reach them; ctypes can, and a ctypes foreign call releases the GIL while it blocks. All functions take the
absolute address of a ``sem_t`` inside a live mapping; the callers keep the mapping alive.

Blocking waits do not call ``sem_timedwait``: glibc touches the semaphore again after its futex sleep ends, and if
the file was truncated meanwhile that touch is a SIGBUS that kills the process. :class:`Waiter` sleeps with the
``futex`` system call itself, which answers EFAULT instead, and follows glibc's protocol for the 64-bit
``sem_t`` of x86-64 (value in the low 32 bits, number of waiters in the high 32 bits; ``sem_post`` wakes the
value word only when waiters are registered), so C and Python posters wake it exactly as they wake a
``sem_timedwait``.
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
# re-taking the GIL is most of a ctypes call's cost, and on the writer every post sits between the frame being
# complete and the reader waking. Errors are read back through the checked wrappers.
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


# futex(2) on x86-64 (the only layout this package reads): shared futexes, as glibc uses for pshared semaphores
_SYS_FUTEX = 202
_FUTEX_WAKE_OP, _FUTEX_WAIT_BITSET, _FUTEX_CLOCK_REALTIME = 5, 9, 256
_BITSET_ANY = 0xFFFFFFFF
_syscall = _libc.syscall
_syscall.restype = ctypes.c_long
_syscall.argtypes = (ctypes.c_long, ctypes.c_void_p, ctypes.c_int, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p,
                     ctypes.c_uint)


def _add_op(n: int) -> int:
    """FUTEX_WAKE_OP operation 'add n to the second word' (12-bit signed operand, compare never true)."""
    return (1 << 28) | ((n & 0xFFF) << 12)


_REGISTER, _UNREGISTER = _add_op(1), _add_op(-1)


class Waiter:
    """Timed waits on one semaphore (one reader's own slot), safe against a file truncated while we sleep.

    The reader registers itself once as a waiter (glibc's waiter count, the high word of the ``sem_t``, atomically
    incremented by the kernel through ``FUTEX_WAKE_OP``) and stays registered until :meth:`release`; each wait is
    then a ``sem_trywait`` or one ``FUTEX_WAIT_BITSET`` on the value word with an absolute CLOCK_REALTIME deadline
    (as ``sem_timedwait`` uses). A post while the reader is busy costs the poster one futex wake that finds
    nobody, as with any registered glibc waiter. If the page is gone (file truncated) the kernel returns EFAULT,
    reported as a timeout: the caller's size check then names the problem. The caller checks the file size
    before calling :meth:`wait` (the ``sem_trywait`` touches the mapping).
    """

    def __init__(self, addr: int) -> None:
        self.addr = addr
        self.registered = False
        self._ts = Timespec()
        self._ref = ctypes.byref(self._ts)

    def wait(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` seconds (GIL released); True if a post was taken, False on timeout.

        EINTR is retried with the same absolute deadline (Python signal handlers run in between, so Ctrl-C
        still interrupts).
        """
        addr = self.addr
        if _sem_trywait(addr) == 0:  # fast path: a post is already there, no syscall
            return True
        if not self.registered:
            if _syscall(_SYS_FUTEX, addr, _FUTEX_WAKE_OP, 0, None, addr + 4, _REGISTER) < 0:
                return False  # EFAULT: the page is gone
            self.registered = True
        self._ts.set_ns(time.time_ns() + max(0, int(timeout_s * 1e9)))
        while True:
            if _syscall(_SYS_FUTEX, addr, _FUTEX_WAIT_BITSET | _FUTEX_CLOCK_REALTIME, 0, self._ref, None,
                        _BITSET_ANY) == 0:
                err = 0
            else:
                err = ctypes.get_errno()
            if err in (0, errno.EAGAIN):  # woken, or the value was not 0: the page was there a moment ago
                if _sem_trywait(addr) == 0:
                    return True
                continue  # spurious wake or the post was taken: sleep again until the same deadline
            if err in (errno.ETIMEDOUT, errno.EFAULT):
                return False
            if err != errno.EINTR:
                raise OSError(err, f"futex wait: {os.strerror(err)}")

    def release(self) -> None:
        """Unregister as a waiter. Call only while the mapping is still open (the address must be ours)."""
        if self.registered:
            self.registered = False
            _syscall(_SYS_FUTEX, self.addr, _FUTEX_WAKE_OP, 0, None, self.addr + 4, _UNREGISTER)  # EFAULT: gone
