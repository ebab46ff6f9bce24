"""A deterministic stand-in for the daemon, run as its own process by the lockstep tests.

It reads the input stream and, per frame, updates a leaky integrator of per-channel sums and writes it to the
output stream, stamped with the input's atime and trigger (as ``rtc.daemon.loop`` does). Its output depends on every
frame in order, so only a lockstep replay can reproduce a lockstep recording exactly.

usage: python _echo.py INPUT OUTPUT GAIN
"""

from __future__ import annotations

import signal
import sys

import numpy as np

from streams import Stream, StreamReader, now_ns


def main(argv: list[str]) -> int:
    src_name, out_name, gain = argv[0], argv[1], np.float32(argv[2])
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    reader = StreamReader(src_name, open_timeout=10.0)  # attached before the output exists: no frame lost
    n = reader.shape[0]
    out = Stream.create(out_name, (n,), np.float32, exist_ok="reuse")
    state = np.zeros(n, np.float32)
    frame = np.zeros(reader.shape, reader.dtype)
    while not stop:
        try:
            f = reader.read(timeout=0.1, out=frame)
        except TimeoutError:
            continue
        t = now_ns()
        state = gain * state + frame.reshape(n, -1).sum(axis=1, dtype=np.float32)
        out.write(state, atime=f.atime_ns, trigger=(reader.stream.inode, f.cnt0, reader.sem_index, t))
    reader.close()
    out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
