"""Writers notice a re-created stream: ``replaced()`` (one stat and an inode compare) and ``reopen()``."""

from __future__ import annotations

import os

import numpy as np
import pytest

from streams import Stream, StreamBrokenError, StreamNotFoundError, StreamReader


def test_writer_sees_the_replacement_and_follows_it(shm, name):
    s = Stream.create(name, (4,), np.float32)
    s.write(np.ones(4))
    assert not s.replaced()
    other = Stream.create(name, (4,), np.float32)  # another process's re-creation: a new inode at the path
    assert s.replaced()
    with StreamReader(name) as r:  # a reader of the new file
        s2 = s.reopen()
        assert s.closed and not s2.replaced() and s2.inode == other.inode and isinstance(s2, Stream)
        s2.write(np.full(4, 5.0))
        f = r.read(timeout=1.0)
        assert f.cnt0 == 1 and np.all(f.data == 5.0)
    s2.close()
    other.unlink()


def test_removed_stream_is_replaced_and_reopen_says_not_found(shm, name):
    s = Stream.create(name, (4,), np.float32)
    (shm / f"{name}.im.shm").unlink()
    assert s.replaced()
    with pytest.raises(StreamNotFoundError, match=name):
        s.reopen()
    assert not s.closed  # left usable: the caller decides (re-create, wait, give up)
    s.write(np.zeros(4))
    s.close()


def test_reopen_refuses_another_shape_or_dtype_and_keeps_the_old_one(shm, name):
    s = Stream.create(name, (4,), np.float32)
    for shape, dtype in (((5,), np.float32), ((4,), np.float64)):
        Stream.create(name, shape, dtype).close()
        with pytest.raises(StreamBrokenError, match=r"re-created as"):
            s.reopen()
        assert not s.closed
    Stream.create(name, (4,), np.float32).close()
    s2 = s.reopen(close=False)
    assert not s.closed and s2.inode != s.inode
    s.close()
    s2.unlink()


def test_dropped_streams_give_their_file_descriptor_back(shm, name):
    import gc

    Stream.create(name, (4,), np.float32).close()
    fds = len(os.listdir("/proc/self/fd"))
    for _ in range(50):
        Stream.open(name)  # never closed
    gc.collect()
    assert len(os.listdir("/proc/self/fd")) <= fds + 1
