"""Chunk files and session reading, pure (no streams): round trip, truncation, corruption, unclosed chunks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rtc.record.chunks import ChunkWriter, read_chunk, record_dtype, scan_chunk
from rtc.record.errors import ChunkCorruptError, ChunkTruncatedError, SessionFormatError
from rtc.record.manifest import Manifest, StreamEntry
from rtc.record.session import Session


def _records(dt: np.dtype, start: int, n: int, rng: np.random.Generator) -> np.ndarray:
    r = np.zeros(n, dt)
    r["cnt0"] = np.arange(start, start + n)
    r["atime_ns"] = 1_000_000_000 + r["cnt0"].astype(np.int64) * 500_000  # 2 kHz
    r["writetime_ns"] = r["atime_ns"] + 1000
    r["trigger_cnt0"] = r["cnt0"] + 7
    r["data"] = rng.standard_normal((n, *dt["data"].shape)).astype(dt["data"].base)
    return r


def _make_session(tmp_path, n_chunks=3, per_chunk=10, seed=0):
    rng = np.random.default_rng(seed)
    dt = record_dtype((2, 3, 4), "float32")
    (tmp_path / "wfs").mkdir()
    entry = StreamEntry(name="wfs", shape=[2, 3, 4], dtype="<f4")
    all_recs = []
    for k in range(n_chunks):
        rel = f"wfs/wfs_{k:06d}.npy"
        w = ChunkWriter(tmp_path / rel, dt, rel)
        recs = _records(dt, 1 + k * per_chunk, per_chunk, rng)
        w.append(recs[:4])
        w.append(recs[4:])
        entry.chunks.append(w.close())
        all_recs.append(recs)
    entry.frames_written = n_chunks * per_chunk
    Manifest(created_utc="now", streams={"wfs": entry}, complete=True).save(tmp_path)
    return np.concatenate(all_recs)


def test_chunk_round_trip_is_bit_exact_and_numpy_loadable(tmp_path):
    expected = _make_session(tmp_path)
    s = Session(tmp_path)
    got = s.read("wfs")
    assert got.dtype == expected.dtype
    assert got.tobytes() == expected.tobytes()
    plain = np.load(tmp_path / "wfs" / "wfs_000001.npy", mmap_mode="r")  # any numpy reads a chunk
    assert np.array_equal(plain["data"], expected["data"][10:20])


def test_truncated_chunk_names_the_file_and_rest_still_reads(tmp_path):
    expected = _make_session(tmp_path)
    bad = tmp_path / "wfs" / "wfs_000001.npy"
    size = bad.stat().st_size
    with open(bad, "r+b") as f:
        f.truncate(size - 50)
    s = Session(tmp_path)
    with pytest.raises(ChunkTruncatedError, match="wfs_000001.npy"):
        s.read("wfs")
    got = s.read("wfs", on_error="skip")
    assert [str(e.path) for e in s.errors] == [str(bad)]
    keep = np.r_[0:10, 20:30]
    assert got.tobytes() == expected[keep].tobytes()


def test_corrupted_chunk_fails_its_checksum_and_rest_still_reads(tmp_path):
    expected = _make_session(tmp_path)
    bad = tmp_path / "wfs" / "wfs_000002.npy"
    with open(bad, "r+b") as f:
        f.seek(-3, 2)
        b = f.read(1)
        f.seek(-3, 2)
        f.write(bytes([b[0] ^ 0x40]))
    s = Session(tmp_path)
    with pytest.raises(ChunkCorruptError, match="wfs_000002.npy.*checksum"):
        s.read("wfs")
    got = s.read("wfs", on_error="skip")
    assert got.tobytes() == expected[:20].tobytes()
    summary = s.summary("wfs", verify=True)
    assert summary.bad_chunks == (str(bad),)
    assert summary.frames == 20


def test_garbage_header_is_a_corrupt_chunk(tmp_path):
    _make_session(tmp_path)
    (tmp_path / "wfs" / "wfs_000000.npy").write_bytes(b"not a chunk at all" * 10)
    with pytest.raises(ChunkCorruptError, match="wfs_000000.npy.*magic"):
        Session(tmp_path).read("wfs")


def test_unclosed_chunk_recovers_whole_records(tmp_path):
    rng = np.random.default_rng(1)
    dt = record_dtype((5,), "float32")
    w = ChunkWriter(tmp_path / "c.npy", dt, "c.npy")
    recs = _records(dt, 1, 6, rng)
    w.append(recs)
    open_info = w.info(closed=False)  # what the manifest holds while the chunk is being written
    with open(tmp_path / "c.npy", "ab") as f:  # the recorder died mid-record
        f.write(b"\0" * 7)
    assert scan_chunk(tmp_path / "c.npy")[1] == 6
    got = read_chunk(tmp_path / "c.npy", open_info)
    assert got.tobytes() == recs.tobytes()


def test_summary_counts_cnt0_gaps_and_rate(tmp_path):
    rng = np.random.default_rng(2)
    dt = record_dtype((3,), "int16")
    (tmp_path / "x").mkdir()
    recs = _records(dt, 1, 20, rng)
    recs = np.delete(recs, [5, 6, 12])  # two gaps, three frames missing
    w = ChunkWriter(tmp_path / "x" / "x_000000.npy", dt, "x/x_000000.npy")
    w.append(np.ascontiguousarray(recs))
    entry = StreamEntry(name="x", shape=[3], dtype="<i2", drops_queue_full=2, missed_by_reader=1,
                        chunks=[w.close()])
    Manifest(created_utc="now", streams={"x": entry}).save(tmp_path)
    s = Session(tmp_path).summary("x")
    assert (s.frames, s.cnt0_gaps, s.cnt0_gap_frames, s.drops) == (17, 2, 3, 3)
    assert s.rate_hz == pytest.approx(2000.0)


def test_not_a_session_and_unknown_stream_are_clear_errors(tmp_path):
    with pytest.raises(SessionFormatError, match="no manifest.json"):
        Session(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "rtc-record", "version": 99}))
    with pytest.raises(SessionFormatError, match="newer"):
        Session(tmp_path)
    (tmp_path / "ok").mkdir()
    _make_session(tmp_path / "ok")
    with pytest.raises(SessionFormatError, match="no stream 'dm'.*wfs"):
        Session(tmp_path / "ok").entry("dm")


def test_record_dtype_keeps_data_aligned_and_writer_refuses_other_dtypes(tmp_path):
    dt = record_dtype((4, 64, 64), np.float32)
    assert dt.fields["data"][1] == 64  # metadata is 8 x 8 bytes
    assert dt["data"].shape == (4, 64, 64)
    w = ChunkWriter(tmp_path / "c.npy", dt, "c.npy")
    with pytest.raises(ValueError, match="c.npy"):
        w.append(np.zeros(3))
    assert w.close().n_frames == 0


def test_xrif_import_without_fixr_says_how_to_install(tmp_path, monkeypatch, capsys):
    import sys

    from rtc.cli import record as cli

    monkeypatch.setitem(sys.modules, "fixr", None)  # import fixr -> ImportError, installed or not
    (tmp_path / "camwfs_20240101.xrif").write_bytes(b"x")
    assert cli.main(["import-xrif", str(tmp_path / "camwfs_20240101.xrif"), "--out", str(tmp_path / "s")]) == 1
    assert "pip install fixr" in capsys.readouterr().err
