"""The simulator's end of the DM stream survives whatever its writer does: dies in the middle of a write, re-creates
the stream, removes it, truncates it; a wrong shape at start is refused with the fix."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os

import numpy as np
import pytest

from sim_hw.dmlink import DmLink
from sim_hw.errors import SimStreamError

streams = pytest.importorskip("streams")

N = 14


def _die_mid_write(shm_dir: str) -> None:
    """Child: take the DM stream over as its writer and die with the write flag set."""
    os.environ["MILK_SHM_DIR"] = shm_dir
    s = streams.Stream.open("dm00disp")
    s.write(np.full((N, N), 0.1, np.float32))
    with s.writing() as buf:
        buf[...] = 0.2
        os._exit(0)


def _update(value: float) -> None:
    s = streams.Stream.open("dm00disp")
    s.write(np.full((N, N), value, np.float32))
    s.close()


def test_missing_dm_stream_is_created_flat(shm):
    link = DmLink("dm00disp", N)
    cmd = link.open()
    assert cmd.shape == (N, N) and not cmd.any()
    assert (shm / "dm00disp.im.shm").exists()
    link.close()


def test_an_existing_dm_of_another_shape_is_refused_with_the_fix(shm):
    streams.Stream.create("dm00disp", (5, 5), np.float32).close()
    with pytest.raises(SimStreamError, match=r"\(14, 14\).*rtc streams rm dm00disp"):
        DmLink("dm00disp", N).open()


def test_an_unreadable_leftover_is_replaced_by_a_flat_dm(shm, caplog):
    (shm / "dm00disp.im.shm").write_bytes(b"not a stream" * 100)
    link = DmLink("dm00disp", N)
    with caplog.at_level(logging.WARNING, logger="sim_hw.dmlink"):
        assert not link.open().any()
    assert "not usable" in caplog.text
    assert streams.Stream.open("dm00disp").shape == (N, N)
    link.close()


def test_updates_from_another_live_writer_are_read(shm):
    link = DmLink("dm00disp", N)
    link.open()
    buf = np.empty((N, N), np.float32)
    assert link.read(buf, 0.05) is None  # nothing new yet
    _update(0.3)
    assert link.read(buf, 1.0) is not None and np.all(buf == np.float32(0.3))
    link.close()


def test_a_writer_that_died_mid_write_is_survived_and_its_successor_is_read(shm, caplog):
    link = DmLink("dm00disp", N)
    link.open()
    ctx = mp.get_context("spawn")
    child = ctx.Process(target=_die_mid_write, args=(str(shm),))
    child.start()
    child.join(30)
    buf = np.empty((N, N), np.float32)
    with caplog.at_level(logging.WARNING, logger="sim_hw.dmlink"):
        for _ in range(5):  # the broken stream is looked at again and again: one incident, one warning
            link.read(buf, 0.3)
    assert link.incidents == 1
    assert caplog.text.count("died in the middle of a write") == 1, caplog.text
    _update(0.5)  # the daemon restarted: it takes the stream over (clears the flag) and writes
    got = None
    for _ in range(20):
        got = link.read(buf, 0.5)
        if got is not None and buf[0, 0] == np.float32(0.5):
            break
    assert got is not None and np.all(buf == np.float32(0.5))
    link.close()


def test_a_re_created_dm_stream_is_followed(shm):
    link = DmLink("dm00disp", N)
    link.open()
    s = streams.Stream.create("dm00disp", (N, N), np.float32)  # replaced: a new inode
    buf = np.empty((N, N), np.float32)
    for k in range(20):
        s.write(np.full((N, N), 0.7, np.float32))
        if link.read(buf, 0.3) is not None and buf[0, 0] == np.float32(0.7):
            break
    assert np.all(buf == np.float32(0.7))
    s.close()
    link.close()


def test_a_removed_dm_stream_is_made_again_and_a_truncated_one_never_crashes(shm):
    link = DmLink("dm00disp", N)
    link.open()
    buf = np.empty((N, N), np.float32)
    os.unlink(shm / "dm00disp.im.shm")
    for _ in range(10):
        link.read(buf, 0.1)
        link.poll(buf)
    assert (shm / "dm00disp.im.shm").exists() and link.incidents == 1
    os.truncate(shm / "dm00disp.im.shm", 1000)
    for _ in range(5):  # raises nothing, returns no update, keeps the last command
        assert link.read(buf, 0.1) is None
        assert link.poll(buf) is False
    assert link.incidents >= 1
    link.close()
