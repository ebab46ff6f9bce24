"""Bodies of the processes spawned by the cross-process tests (importable, as ``spawn`` requires)."""

from __future__ import annotations

import os

import numpy as np


def expected_frame(cnt0: int, shape: tuple[int, ...]) -> np.ndarray:
    """The frame the test writer writes as update ``cnt0`` (deterministic, seeded by cnt0)."""
    return np.random.default_rng(cnt0).standard_normal(shape).astype(np.float32)


def reader_body(name: str, n: int, barrier, results) -> None:  # noqa: ANN001 - multiprocessing proxies
    """Claim a slot (all readers racing at the barrier), then read ``n`` frames and report what was seen."""
    from streams import StreamBusyError, StreamReader

    barrier.wait()
    try:
        r = StreamReader(name, every_frame=True)
    except StreamBusyError as exc:
        results.put(("busy", os.getpid(), str(exc)))
        return
    results.put(("ready", os.getpid(), r.sem_index))
    seen, frames = [], np.empty((n,) + r.shape, r.dtype)
    try:
        while not seen or seen[-1] < n:
            f = r.read(timeout=5.0, out=frames[len(seen)])
            seen.append(f.cnt0)
        # verified after the run, so that checking costs no time between frames
        bad = sum(not np.array_equal(frames[i], expected_frame(c, r.shape)) for i, c in enumerate(seen))
        results.put(("done", os.getpid(), seen, bad, r.missed_frames, r.caught_up))
    finally:
        r.close()


def busy_body(name: str, results) -> None:  # noqa: ANN001
    """Try to open one more reader and report the error."""
    from streams import StreamBusyError, StreamReader

    try:
        StreamReader(name).close()
        results.put(("opened", os.getpid(), ""))
    except StreamBusyError as exc:
        results.put(("busy", os.getpid(), str(exc)))


def dying_writer_body(name: str, mid_write: bool) -> None:
    """Create a stream, write one frame, then die (inside a write when ``mid_write``)."""
    from streams import Stream

    s = Stream.create(name, (8,), np.float32)
    s.write(np.ones(8))
    if mid_write:
        with s.writing() as buf:
            buf[:] = 2.0
            os._exit(0)  # a crash: no cleanup, write stays 1
    os._exit(0)


def pymilk_order_writer_body(name: str, n: int, delay_s: float) -> None:
    """Write ``n`` frames in pyMilk's order: write=1, data, post, (delay), write=0, cnt0 += 1."""
    import time

    from streams import Stream

    s = Stream.open(name)
    for k in range(1, n + 1):
        time.sleep(0.02)
        md = s._md
        md.write = 1
        s.array[:] = expected_frame(s.cnt0 + 1, s.shape)
        s.post()
        time.sleep(delay_s)
        md.write = 0
        md.cnt0 += 1
    s.close()


def holding_writer_body(name: str, holding, release) -> None:  # noqa: ANN001 - multiprocessing events
    """Open an existing stream, write one frame (taking it over), then hold ``write == 1`` until ``release``."""
    from streams import Stream

    s = Stream.open(name)
    s.write(np.full(8, 2.0, np.float32))
    with s.writing() as buf:
        buf[:] = 3.0
        holding.set()
        release.wait(30)
    s.close()
