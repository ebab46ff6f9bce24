"""MagAO-X xrif streamwriter archives import into a session bit-exact (skipped without the optional fixr)."""

from __future__ import annotations

import numpy as np
import pytest

from rtc.cli import record as cli
from rtc.record.session import Session

pytest.importorskip("fixr")

from ._xrif_write import streamwriter_file  # noqa: E402  (needs fixr, checked just above)


def test_xrif_archives_import_bit_exact_in_time_order(tmp_path, capsys):
    rng = np.random.default_rng(0)
    data = rng.integers(0, 4000, (30, 12, 10)).astype(np.uint16)
    cnt0 = np.arange(500, 530, dtype=np.uint64)
    cnt0[20:] += 2  # two frames the streamwriter never got
    atime = 1_710_543_470_994_842_000 + np.arange(30, dtype=np.int64) * 500_000
    wtime = atime + 40_000
    # two archives, given newest first: the importer orders them by time
    streamwriter_file(tmp_path / "camwfs_20240315225751000000000.xrif", data[16:], cnt0[16:], atime[16:], wtime[16:])
    streamwriter_file(tmp_path / "camwfs_20240315225750994842000.xrif", data[:16], cnt0[:16], atime[:16], wtime[:16])
    files = sorted(str(p) for p in tmp_path.glob("*.xrif"))[::-1]
    assert cli.main(["import-xrif", *files, "--out", str(tmp_path / "sess")]) == 0
    assert "camwfs: 30 frames 12x10 <u2 in 2 chunk(s), 2 missing" in capsys.readouterr().out
    s = Session(tmp_path / "sess")
    got = s.read("camwfs")
    assert got["data"].tobytes() == data.tobytes()
    assert np.array_equal(got["cnt0"], cnt0)
    assert np.array_equal(got["atime_ns"], atime) and np.array_equal(got["writetime_ns"], wtime)
    assert got["missed"][20] == 2
    summary = s.summary("camwfs")
    assert (summary.cnt0_gaps, summary.cnt0_gap_frames, summary.drops) == (1, 2, 2)
    assert summary.rate_hz == pytest.approx(2000.0)


def test_not_an_xrif_file_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "camwfs_20240101000000000000000.xrif"
    bad.write_bytes(b"\0" * 100)
    assert cli.main(["import-xrif", str(bad), "--out", str(tmp_path / "sess")]) == 1
    assert "not a readable xrif streamwriter archive" in capsys.readouterr().err
