"""Helpers shared by the tests."""

from __future__ import annotations

import threading
import time


def wait_until(pred, timeout: float = 5.0) -> bool:
    """Poll ``pred()`` every 5 ms until it is true (True) or ``timeout`` seconds pass (False)."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            return False
        time.sleep(0.005)
    return True


def produce_frames(stream, frame, stop: threading.Event, period_s: float = 0.005) -> threading.Thread:
    """Start a daemon thread writing ``frame`` to ``stream`` every ``period_s`` until ``stop`` is set (a camera)."""

    def produce():
        while not stop.is_set():
            stream.write(frame)
            time.sleep(period_s)

    th = threading.Thread(target=produce, daemon=True)
    th.start()
    return th
