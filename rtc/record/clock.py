"""The clock of recording and replay: the streams' ``CLOCK_ISIO`` (TAI where defined, else REALTIME).

Where it sits: every time the recorder stamps (``recv_ns``) or the replayer schedules against is on the same
clock as the ``atime``/``writetime`` the stream writers put in the frames, so they can be subtracted.
"""

from __future__ import annotations

import time

__all__ = ["CLOCK_ISIO", "now_ns", "sleep_until_ns"]

CLOCK_ISIO: int = getattr(time, "CLOCK_TAI", time.CLOCK_REALTIME)

# Below this much time left, spin instead of sleeping: a sleep can overshoot by the scheduler's slack (~60 µs).
_SPIN_NS = 100_000


def now_ns() -> int:
    """Current time on the stream clock, ns."""
    return time.clock_gettime_ns(CLOCK_ISIO)


def sleep_until_ns(deadline_ns: int, spin_ns: int = _SPIN_NS) -> int:
    """Sleep until ``spin_ns`` before ``deadline_ns``, then busy-wait to it; return the time reached (ns).

    Parameters
    ----------
    deadline_ns : int
        Target time on the stream clock (ns). A deadline already past returns at once.
    spin_ns : int
        Busy-wait window before the deadline (ns); trades one core for timing precision.
    """
    t = now_ns()
    left = deadline_ns - t
    if left > spin_ns:
        time.sleep((left - spin_ns) * 1e-9)
    while True:
        t = now_ns()
        # No sleep(0) here: it yields to the scheduler and costs ~30 µs. Other threads of this process get the
        # GIL during the sleep above; the spin holds it for at most spin_ns.
        if t >= deadline_ns:
            return t
