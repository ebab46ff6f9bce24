"""The C library's reference files open with exactly the README's values, and our files match theirs byte for byte
(apart from names, times, PIDs and inode)."""

from __future__ import annotations

import hashlib
import re

import numpy as np
import pytest

from streams import Stream
from streams._layout import METADATA_SIZE, Metadata

from .conftest import REFERENCE_DIR

K_WFS = np.arange(64 * 64 * 4)
K_CAM = np.arange(33 * 17)
K_MODES = np.arange(1563)


def _dm_frame() -> np.ndarray:
    y, x = np.mgrid[0:50, 0:50].astype(np.float32)
    return x * np.float32(0.01) - y * np.float32(0.02) + np.float32(3)


def _cam_frame(f: int) -> np.ndarray:
    return (K_CAM * 3 - 200 + f * 1000).astype(np.int16).reshape(17, 33)


# name -> (numpy shape, dtype, nb_kw, cbsize, cnt0, last frame, keywords, comments)
EXPECTED = {
    "golden_wfs": ((4, 64, 64), np.float32, 4, 0, 7,
                   ((K_WFS % 1000) * 0.5 + 7).astype(np.float32).reshape(4, 64, 64),
                   {"NFRAMES": 7, "GAIN": 0.375, "MODEL": "unet-f16", "NEG": -42},
                   {"NFRAMES": "frames written", "GAIN": "loop gain", "MODEL": "engine name",
                    "NEG": "a negative integer"}),
    "golden_dm": ((50, 50), np.float32, 0, 0, 3, _dm_frame(), {}, {}),
    "golden_modes": ((1563,), np.float16, 2, 0, 5, (K_MODES * 0.125 - 97 + 5).astype(np.float16),
                     {"NMODES": 1563, "UNIT": "nm"}, {"NMODES": "modes", "UNIT": "coefficient unit"}),
    "golden_cam": ((17, 33), np.int16, 1, 4, 6, _cam_frame(6), {"EMGAIN": 300}, {"EMGAIN": "EM gain"}),
}


@pytest.mark.parametrize("ref", sorted(EXPECTED))
def test_reference_file_opens_with_the_readme_values(reference, ref):
    shape, dtype, nb_kw, cbsize, cnt0, frame, kws, comments = EXPECTED[ref]
    before = (reference / f"{ref}.im.shm").read_bytes()
    with Stream.open(ref) as s:
        assert s.name == ref and s.shape == shape and s.dtype == np.dtype(dtype)
        assert (s.layout.nb_kw, s.cbsize, s.nb_sem, s.cnt0, s.cnt1, s.write_flag) == (nb_kw, cbsize, 10, cnt0, 0,
                                                                                         False)
        np.testing.assert_array_equal(s.array, frame, strict=True)
        assert s.keywords == kws and s.keyword_comments() == comments
        assert all(type(s.keywords[k]) is type(v) for k, v in kws.items())
        atime, wtime = s.times()
        assert atime == wtime > 0
    assert (reference / f"{ref}.im.shm").read_bytes() == before  # opening writes nothing


def test_reference_circular_buffer_slots(reference):
    with Stream.open("golden_cam") as s:
        assert (s.cb_index, s.cb_cycle) == (2, 1)
        raw = s.cb_frames(ordered=False)
        for slot, update in enumerate((4, 5, 6, 3)):
            np.testing.assert_array_equal(raw[slot], _cam_frame(update), strict=True)
        ordered = s.cb_frames()
        np.testing.assert_array_equal(ordered, np.stack([_cam_frame(f) for f in (3, 4, 5, 6)]))


def _masked_metadata(b: bytes) -> bytearray:
    """Metadata bytes with the name, times, PIDs and inode zeroed."""
    m = bytearray(b[:METADATA_SIZE])
    for field in ("name", "creationtime", "lastaccesstime", "atime", "writetime", "creatorPID", "ownerPID", "inode"):
        off, size = getattr(Metadata, field).offset, getattr(Metadata, field).size
        m[off:off + size] = bytes(size)
    return m


@pytest.mark.parametrize("ref", sorted(EXPECTED))
def test_our_file_matches_the_c_file(reference, name, ref):
    shape, dtype, nb_kw, cbsize, cnt0, frame, kws, comments = EXPECTED[ref]
    theirs = (reference / f"{ref}.im.shm").read_bytes()
    with Stream.create(name, shape, dtype, nb_keywords=nb_kw, cbsize=cbsize) as s:
        for k, v in kws.items():
            s.set_keyword(k, v, comments[k])
        for f in range(1, cnt0 + 1):
            s.write(_cam_frame(f) if ref == "golden_cam" else frame)
        lay = s.layout
        assert s.write_flag is False
    ours = (reference / f"{name}.im.shm").read_bytes()
    assert len(ours) == len(theirs)
    md = Metadata.from_buffer_copy(theirs[:METADATA_SIZE])
    from streams._layout import validate

    assert validate(md, len(theirs), ref).offsets() == lay.offsets()
    assert _masked_metadata(ours) == _masked_metadata(theirs)
    # every section after the metadata, except the PID arrays (semReadPID/semWritePID) and the CB metadata
    # (we fill it, the C library leaves it zero), is byte-identical
    skip = [(lay.sem_read_pid, lay.semctrl)]
    if cbsize:
        skip.append((lay.cb_md, lay.cb_data))
    keep = bytearray(len(ours))
    keep[METADATA_SIZE:] = b"\1" * (len(ours) - METADATA_SIZE)
    for a, b in skip:
        keep[a:b] = bytes(b - a)
    idx = np.flatnonzero(np.frombuffer(bytes(keep), np.uint8))
    o, t = np.frombuffer(ours, np.uint8)[idx], np.frombuffer(theirs, np.uint8)[idx]
    assert np.array_equal(o, t), f"first difference at file offset {idx[np.argmax(o != t)]}"


def test_repo_copies_are_the_reference_files():
    # the sums recorded in the copy's README when it was made from shared/isio_reference/
    sums = dict((f, h) for h, f in re.findall(r"^([0-9a-f]{64})  (\S+\.im\.shm)$",
                                              (REFERENCE_DIR / "README.md").read_text(), re.M))
    files = sorted(p.name for p in REFERENCE_DIR.glob("*.im.shm"))
    assert files == sorted(sums) == sorted(f"{n}.im.shm" for n in EXPECTED)
    for f in files:
        assert hashlib.sha256((REFERENCE_DIR / f).read_bytes()).hexdigest() == sums[f], f
