"""Modes project through M2C onto the loop channel; channels sum into the combined DM."""

from __future__ import annotations

import numpy as np
import pytest

from rtc.daemon.dmcomb import DmCombiner, load_m2c, sum_channels
from rtc.errors import DaemonConfigError


class FakeStream:
    def __init__(self, name, shape):
        self.name, self.shape = name, shape
        self.array = np.zeros(shape, np.float32)
        self.cnt0 = 0
        self.write_flag = 0
        self.writes = []

    def write(self, data, atime=None, trigger=None):
        self.array[...] = data
        self.cnt0 += 1
        self.writes.append((atime, trigger))


def test_sum_channels():
    chans = [np.full((2, 2), v, np.float32) for v in (1.0, 2.0, 0.5)]
    out = np.empty((2, 2), np.float32)
    np.testing.assert_allclose(sum_channels(chans, out), 3.5)


def test_combiner_sums_flat_loop_and_offsets_and_tracks_changes():
    flat, loop, offs, comb = (FakeStream(n, (2, 2)) for n in ("c00", "c01", "c02", "c"))
    flat.array[:] = 1.0
    flat.cnt0 = 1
    d = DmCombiner(loop, [flat, offs], comb)
    m2c = np.eye(4, 2, dtype=np.float32)
    d.set_loop_command(m2c, np.array([0.5, -0.5], np.float32))
    d.post(atime_ns=123, trigger=(1, 2, 3, 4))
    d.post_loop_channel(atime_ns=123, trigger=(1, 2, 3, 4))
    np.testing.assert_allclose(comb.array, [[1.5, 0.5], [1.0, 1.0]])
    assert comb.writes[-1] == (123, (1, 2, 3, 4)) and loop.writes[-1][0] == 123
    offs.array[:] = 0.25
    offs.cnt0 += 1
    d.post()
    np.testing.assert_allclose(comb.array, [[1.75, 0.75], [1.25, 1.25]])
    assert d.saturated(1.5) == 1 and d.saturated(0.0) == 0
    d.set_loop_command(m2c, np.array([5.0, 0.0], np.float32))  # counted before it is posted
    assert d.saturated(6.0) == 1 and d.saturated(1.2) == 4 and d.saturated(7.0) == 0
    d.set_loop_command(m2c, np.array([0.5, -0.5], np.float32))
    d.zero_loop()
    d.post()
    np.testing.assert_allclose(comb.array, 1.25)


def test_load_m2c_checks(tmp_path):
    p = tmp_path / "m2c.npy"
    np.save(p, np.ones((9, 4)))
    assert load_m2c(p, n_modes=4, n_act=3).dtype == np.float32
    with pytest.raises(DaemonConfigError, match="4 modes but the engine outputs 5"):
        load_m2c(p, n_modes=5)
    np.save(p, np.ones((8, 4)))
    with pytest.raises(DaemonConfigError, match="not a square"):
        load_m2c(p)
    z = tmp_path / "b.npz"
    np.savez(z, other=np.ones(3))
    with pytest.raises(DaemonConfigError, match="no 'm2c'"):
        load_m2c(z)
    np.savez(z, m2c=np.ones((9, 4)), basis_id="fourier-v1")
    assert load_m2c(z, basis_id="fourier-v1").shape == (9, 4)
    with pytest.raises(DaemonConfigError, match="for basis 'fourier-v1'"):
        load_m2c(z, basis_id="zernike")
    with pytest.raises(DaemonConfigError, match="cannot read"):
        load_m2c(tmp_path / "missing.npy")


def test_trimmed_sum_and_post_equal_saturated_and_post(shm):
    """saturated_sum + post_sum (the trimmed hot path) against saturated + post, with operator channels."""
    from streams import Stream

    rng = np.random.default_rng(2)
    made = []

    def combiner(tag):
        s = [Stream.create(f"{tag}{i}", (5, 5), np.float32) for i in range(4)]
        made.extend(s)
        return DmCombiner(s[1], [s[0], s[2]], s[3]), s

    (ref, rs), (trim, ts) = combiner("r"), combiner("t")
    m2c = rng.normal(0, 0.1, (25, 6)).astype(np.float32)
    for k in range(12):
        if k in (3, 7):  # an operator channel changes, once between the sum and the post
            off = rng.normal(0, 0.3, (5, 5)).astype(np.float32)
            rs[2].write(off)
            if k == 3:
                ts[2].write(off)
        cmd = rng.normal(0, 3, 6).astype(np.float32)
        for d in (ref, trim):
            d.set_loop_command(m2c, cmd)
        n_ref = ref.saturated(0.5)
        assert trim.saturated_sum(0.5) == n_ref
        if k == 7:
            ts[2].write(off)
        if k == 9:  # a trip zeroes the loop channel after the check
            ref.zero_loop()
            trim.zero_loop()
        ref.post(atime_ns=k, trigger=(1, k, 0, 5))
        trim.post_sum(atime_ns=k, trigger=(1, k, 0, 5))
        assert rs[3].array.tobytes() == ts[3].array.tobytes(), k
        assert rs[3].cnt0 == ts[3].cnt0 and rs[3].times()[0] == ts[3].times()[0]
    assert n_ref >= 0
    for s in made:
        s.close()
