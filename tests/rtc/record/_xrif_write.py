"""Test helper: write xrif archives like MagAO-X's streamwriter (data + uint64 timings) through fixr's libxrif.

Imported only by tests that have already skipped when ``fixr`` is absent.
"""

from __future__ import annotations

import ctypes

import numpy as np
from fixr import _xrif as x

TYPECODES = {np.dtype(np.uint16): x.XRIF_TYPECODE_UINT16, np.dtype(np.int16): x.XRIF_TYPECODE_INT16,
             np.dtype(np.float32): x.XRIF_TYPECODE_FLOAT, np.dtype(np.uint64): x.XRIF_TYPECODE_UINT64}

def encode(arr: np.ndarray, compress: bool = True) -> bytes:
    """One xrif section (header + payload) of ``arr`` shaped (frames, depth, height, width)."""
    arr = np.ascontiguousarray(arr)
    f, d, h, w = arr.shape
    hdl = x.xrif_t()
    assert x.xrif_new(ctypes.byref(hdl)) == x.XRIF_NOERROR
    assert x.xrif_set_size(hdl, w, h, d, f, TYPECODES[arr.dtype]) == x.XRIF_NOERROR
    assert x.xrif_configure(hdl, x.XRIF_DIFFERENCE_PREVIOUS if compress else x.XRIF_DIFFERENCE_NONE,
                            x.XRIF_REORDER_BYTEPACK if compress else x.XRIF_REORDER_NONE,
                            x.XRIF_COMPRESS_LZ4 if compress else x.XRIF_COMPRESS_NONE) == x.XRIF_NOERROR
    assert x.xrif_allocate(hdl) == x.XRIF_NOERROR
    ctypes.memmove(hdl.contents.raw_buffer, arr.ctypes.data, arr.nbytes)
    rv = x.xrif_encode(hdl)
    assert rv == x.XRIF_NOERROR, rv
    header = ctypes.create_string_buffer(x.XRIF_HEADER_SIZE)
    assert x.xrif_write_header(header, hdl) == x.XRIF_NOERROR
    n = hdl.contents.compressed_size
    payload = ctypes.string_at(hdl.contents.raw_buffer, n)
    x.xrif_delete(hdl)
    return header.raw + payload


def streamwriter_file(path, data: np.ndarray, cnt0: np.ndarray, atime_ns: np.ndarray, writetime_ns: np.ndarray):
    """Write ``data`` (frames, h, w) and its timings as a streamwriter archive at ``path``."""
    t = np.zeros((len(data), 1, 1, 5), np.uint64)
    t[:, 0, 0, 0] = cnt0
    t[:, 0, 0, 1], t[:, 0, 0, 2] = np.divmod(atime_ns, 10**9)
    t[:, 0, 0, 3], t[:, 0, 0, 4] = np.divmod(writetime_ns, 10**9)
    with open(path, "wb") as f:
        f.write(encode(data[:, None]) + encode(t, compress=False))
