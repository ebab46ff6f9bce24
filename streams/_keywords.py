"""Keyword slots of a stream (``IMAGE_KEYWORD``: 'L' int64, 'D' double, 'S' 16-byte string, 'N' unused).

Keywords carry slow metadata next to the pixels (gain, engine name, residual rms). They have no lock in
ImageStreamIO: a writer updates a slot in place, so a reader racing it may see a half-updated value; reads that
do not decode are retried once, as pyMilk does.
"""

from __future__ import annotations

import ctypes
import struct

from ._layout import Keyword
from .errors import StreamValueError

KeywordValue = int | float | str


def _decode(kw: Keyword) -> tuple[str, KeywordValue] | None:
    name = kw.name.decode("ascii", "replace")
    raw = ctypes.string_at(ctypes.addressof(kw) + Keyword.value.offset, 16)  # kw.value stops at a NUL byte
    t = kw.type
    if t == b"L":
        return name, struct.unpack_from("<q", raw)[0]
    if t == b"D":
        return name, struct.unpack_from("<d", raw)[0]
    if t == b"S":
        return name, raw.split(b"\0", 1)[0].decode("utf-8")
    return None


def read_all(slots: ctypes.Array) -> dict[str, KeywordValue]:
    """Return every used keyword slot as ``{name: value}`` in slot order."""
    out: dict[str, KeywordValue] = {}
    for kw in slots:
        try:
            item = _decode(kw)
        except UnicodeDecodeError:  # racing writer: read the slot again once
            item = _decode(kw)
        if item is not None:
            out[item[0]] = item[1]
    return out


def read_comments(slots: ctypes.Array) -> dict[str, str]:
    """Return ``{name: comment}`` of every used slot."""
    return {kw.name.decode("ascii", "replace"): kw.comment.decode("utf-8", "replace")
            for kw in slots if kw.type in (b"L", b"D", b"S")}


def write(slots: ctypes.Array, stream: str, name: str, value: KeywordValue, comment: str = "") -> None:
    """Set keyword ``name`` in its existing slot, or in the first unused one.

    Parameters
    ----------
    slots : ctypes array of Keyword
        The stream's keyword section.
    stream : str
        Stream name, for messages.
    name : str
        1-15 ASCII characters.
    value : int, float or str
        int (and bool) -> 'L' int64; float -> 'D' double; str -> 'S', at most 15 UTF-8 bytes.
    comment : str
        At most 79 UTF-8 bytes.

    Raises
    ------
    StreamValueError
        Bad name, value type or length, or no free slot (create the stream with more ``nb_keywords``).
    """
    if not isinstance(name, str) or not name.isascii() or not 1 <= len(name) <= 15 or "\0" in name:
        raise StreamValueError(f"{stream}: keyword name {name!r} must be 1-15 ASCII characters")
    bname = name.encode("ascii")
    if isinstance(value, bool | int):
        if not -(2**63) <= int(value) < 2**63:
            raise StreamValueError(f"{stream}: keyword {name}={value} does not fit an int64 ('L')")
        ktype, raw = b"L", struct.pack("<q", int(value)) + bytes(8)
    elif isinstance(value, float):
        ktype, raw = b"D", struct.pack("<d", value) + bytes(8)
    elif isinstance(value, str):
        enc = value.encode("utf-8")
        if len(enc) > 15 or b"\0" in enc:
            raise StreamValueError(f"{stream}: keyword {name} string {value!r} is over 15 bytes ('S' holds 16 "
                                   "with its NUL)")
        ktype, raw = b"S", enc.ljust(16, b"\0")
    else:
        raise StreamValueError(f"{stream}: keyword {name} value {value!r} must be int, float or str")
    bcomment = str(comment).encode("utf-8")
    if len(bcomment) > 79:
        raise StreamValueError(f"{stream}: keyword {name} comment is over 79 bytes")
    slot = next((kw for kw in slots if kw.type in (b"L", b"D", b"S") and kw.name == bname), None)
    if slot is None:
        slot = next((kw for kw in slots if kw.type not in (b"L", b"D", b"S")), None)
    if slot is None:
        raise StreamValueError(f"{stream}: no free keyword slot for {name!r} ({len(slots)} slots, all used); "
                               "re-create the stream with a larger nb_keywords")
    slot.name = bname
    ctypes.memmove(ctypes.addressof(slot) + Keyword.value.offset, raw, 16)
    slot.type = ktype
    # cnt is left alone, as the C library does, so files stay byte-identical to C-written ones
    slot.comment = bcomment.ljust(80, b"\0")[:80]
