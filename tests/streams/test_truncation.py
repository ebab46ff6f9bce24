"""A stream file truncated (or grown) under a running reader or writer raises StreamResizedError, never a SIGBUS.

The truncations happen for real, in subprocesses: a SIGBUS would kill the child (returncode -7), not the tests.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from streams import Stream, StreamReader, StreamResizedError

READER = """
    import sys
    from streams import StreamReader
    r = StreamReader(sys.argv[1])
    print("ready", flush=True)
    try:
        r.{call}
    except Exception as exc:
        print(type(exc).__name__, exc, flush=True)
    r.close()
    print("closed", flush=True)
"""

# The writer writes, then waits for the test's go between two frames: a truncation that lands inside a write's
# copy of the pixels cannot be caught from Python (streams._mapped, "Limits"), so the test does not race it.
WRITER = """
    import sys
    import numpy as np
    from streams import Stream
    s = Stream.open(sys.argv[1])
    frame = np.zeros(s.shape, s.dtype)
    s.write(frame)
    print("ready", flush=True)
    sys.stdin.readline()
    try:
        s.write(frame)
    except Exception as exc:
        print(type(exc).__name__, exc, flush=True)
    s.close()
    print("closed", flush=True)
"""


def _child(body: str, name: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(body), name], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ.copy())


def _truncate_under(child: subprocess.Popen, path, size: int) -> list[str]:
    assert child.stdout.readline().strip() == "ready"
    os.truncate(path, size)
    out, _ = child.communicate("go\n", timeout=60)
    assert child.returncode == 0, f"child died by signal {-child.returncode}: {out}"  # -7 would be SIGBUS
    return out.splitlines()


# poll() reads the header page between its size checks: only a truncation to 0 bytes removes that page, and
# one landing in the instant between a check and a read is not caught, so poll is tested at 1000 bytes
@pytest.mark.parametrize("size, call", [(1000, "read(timeout=20.0)"), (0, "read(timeout=20.0)"),
                                        (1000, "wait(timeout=20.0)"), (0, "wait(timeout=20.0)"),
                                        (1000, "poll(20.0)")])
def test_reader_waiting_when_the_file_is_truncated_gets_an_error(shm, name, size, call):
    with Stream.create(name, (4, 64, 64), np.float32) as s:
        lines = _truncate_under(_child(READER.format(call=call), name), s.path, size)
        total = s.layout.total
    assert lines[0].startswith("StreamResizedError") and f"truncated to {size} bytes" in lines[0], lines
    assert name in lines[0] and str(total) in lines[0] and lines[-1] == "closed"


@pytest.mark.parametrize("size", [1000, 0])
def test_writer_gets_an_error_when_the_file_is_truncated(shm, name, size):
    with Stream.create(name, (4, 64, 64), np.float32) as s:
        lines = _truncate_under(_child(WRITER, name), s.path, size)
    assert lines[0].startswith("StreamResizedError") and name in lines[0], lines
    assert lines[-1] == "closed"


def test_grown_file_is_reported_and_nothing_crashes(shm, name):
    # growing never faults, so this one runs in-process: every entry point checks the size first
    s = Stream.create(name, (8,), np.float32, nb_keywords=1)
    r = s.reader()
    os.truncate(s.path, s.layout.total + 4096)
    for call in (lambda: s.write(np.zeros(8)), s.post, lambda: s.cnt0, lambda: s.keywords, s.state,
                 lambda: s.set_keyword("A", 1), lambda: r.read(timeout=0.01), r.read_nowait, s.snapshot):
        with pytest.raises(StreamResizedError, match="grown to"):
            call()
    assert "resized" in repr(s)
    with pytest.raises(StreamResizedError):
        with s.writing():
            pass
    r.close()
    s.close()


def test_resized_error_is_a_broken_stream(shm, name):
    from streams import StreamBrokenError

    assert issubclass(StreamResizedError, StreamBrokenError)
    with Stream.create(name, (8,), np.float32) as s, StreamReader(name) as r:
        s.write(np.ones(8))
        assert r.read(timeout=1.0).cnt0 == 1
        s.check_size()  # unchanged: no error
