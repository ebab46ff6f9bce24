"""Smoke test of the core streams API (create, open, write, writing, read, keywords, close, unlink)."""

from __future__ import annotations

import numpy as np
import pytest

from streams import Stream, StreamReader, WouldBlock


def test_create_write_read_round_trip(shm, name):
    rng = np.random.default_rng(0)
    with Stream.create(name, (4, 8, 8), np.float32, nb_keywords=2) as s:
        s.set_keyword("GAIN", 0.25, "loop gain")
        with StreamReader(name) as r:
            with pytest.raises(WouldBlock):
                r.read_nowait()
            frame = rng.standard_normal((4, 8, 8)).astype(np.float32)
            assert s.write(frame) == 1
            f = r.read(timeout=1.0)
            np.testing.assert_array_equal(f.data, frame)
            assert (f.cnt0, f.missed) == (1, 0)
            with s.writing() as buf:
                buf[:] = 3.0
            out = np.empty((4, 8, 8), np.float32)
            f = r.read(timeout=1.0, out=out)
            assert f.data is out and f.cnt0 == 2 and np.all(out == 3.0)
            s.write(frame)
            assert r.wait(timeout=1.0) == 3
            np.testing.assert_array_equal(r.array, frame)
            with pytest.raises(TimeoutError):
                r.read(timeout=0.05)
        t = Stream.open(name)
        assert t.keywords == {"GAIN": 0.25} and t.cnt0 == 3 and t.shape == (4, 8, 8)
        t.close()
        s.unlink()
    assert not list(shm.iterdir())
