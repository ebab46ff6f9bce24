"""Helpers shared by the tests."""

from __future__ import annotations

import time


def wait_until(pred, timeout: float = 5.0) -> bool:
    """Poll ``pred()`` every 5 ms until it is true (True) or ``timeout`` seconds pass (False)."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            return False
        time.sleep(0.005)
    return True
