"""The daemon's wire protocol: msgpack maps over ZeroMQ, numpy arrays as bytes, bounded decoding.

Where it sits: under the control server (:mod:`rtc.daemon.control.server`) and the client (:mod:`rtc.client`,
which ``rtc ctl``, the recorder, the demo and scripts use), so both ends encode the same way. Messages are
maps ``{"cmd": NAME, ...}``; replies are ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. Arrays
travel as ``{"__ndarray__": true, "dtype", "shape", "data"}``, never pickled.

Requests come from outside the daemon, so :func:`decode_request` bounds everything before and while it decodes:
the size (:data:`MAX_MESSAGE_BYTES`), each string, binary, array and map, the number of containers and list
items, the nesting depth, array dtypes and shapes, and each known command's fields (:func:`check_fields`). The
size limit is sized to the largest legitimate request, a full-size MagAO-X array parameter: a 128x128 raw-frame
``dark`` in float64 is 131 kB, 1563 float64 gain factors 12.5 kB, a 50x50 DM map 20 kB; 512 KiB leaves a
factor 4 (a 240x240 float64 frame still fits) while the one step that is not sliced, building a binary payload,
stays a small fraction of a 2 kHz frame. Decoding reads the message in :data:`READ_CHUNK` slices (msgpack's C
decoder holds the GIL while it runs) and Python code runs between slices, so a loop thread that wants the GIL
back gets it within a slice plus the switch interval (``sys.setswitchinterval``, set by ``rtc run``).
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

from rtc.errors import ProtocolError

__all__ = ["MAX_MESSAGE_BYTES", "HARD_MAX_MESSAGE_BYTES", "MAX_SWAP_WARMUP", "pack", "unpack", "decode_request",
           "check_fields"]

MAX_MESSAGE_BYTES = 512 * 1024
# ZeroMQ's ZMQ_MAXMSGSIZE: above this the transport drops the connection before anything is read (no reply
# possible); between MAX_MESSAGE_BYTES and this a clear error reply is sent without decoding
HARD_MAX_MESSAGE_BYTES = 4 * MAX_MESSAGE_BYTES
MAX_STR_LEN = 4096  # a file path (PATH_MAX)
MAX_ARRAY_LEN = 4096  # a plain list: 1563 MagAO-X modes, a 50x50 DM map row by row
MAX_MAP_LEN = 32
MAX_CONTAINERS = 64  # lists and maps in one request (a 50x50 map as nested lists is 51)
MAX_LIST_ITEMS = 4096  # items of all lists together: bounds the objects built and converted (time, memory)
MAX_DEPTH = 4  # request map -> value -> rows -> numbers
MAX_NDIM = 4
MAX_SWAP_WARMUP = 1000
READ_CHUNK = 4096  # bytes per decoder slice: <= ~4k objects, a fraction of a 2 kHz frame
_REAL_KINDS = "biuf"  # bool, int, uint, float: no complex, object, bytes, str, void, datetime


def _default(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {"__ndarray__": True, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ndarray(obj: dict) -> np.ndarray:
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if not isinstance(dtype, str) or len(dtype) > 16:
        raise ProtocolError(f"bad ndarray encoding: 'dtype' must be a short string like '<f8', got {dtype!r:.40}")
    try:
        dt = np.dtype(dtype)
    except (TypeError, ValueError):
        raise ProtocolError(f"bad ndarray encoding: unknown dtype {dtype!r}") from None
    if dt.kind not in _REAL_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise ProtocolError(f"bad ndarray encoding: dtype {dt} not allowed (real numbers only: bool, int, uint, "
                            "float)")
    if (not isinstance(shape, list) or len(shape) > MAX_NDIM
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise ProtocolError(f"bad ndarray encoding: 'shape' must be a list of at most {MAX_NDIM} sizes >= 0, got "
                            f"{shape!r:.60}")
    if not isinstance(data, bytes):
        raise ProtocolError("bad ndarray encoding: 'data' must be binary")
    if math.prod(shape) * dt.itemsize != len(data):
        raise ProtocolError(f"bad ndarray encoding: shape {shape} of {dt} needs {math.prod(shape) * dt.itemsize} "
                            f"bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dt).reshape(shape).copy()


def _hook(obj: dict) -> object:
    if obj.get("__ndarray__") is True:
        try:
            return _ndarray(obj)
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(f"bad ndarray encoding ({exc})") from None
    return obj


def pack(obj: object) -> bytes:
    """msgpack bytes of ``obj`` (numpy arrays and scalars included)."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(data: bytes) -> object:
    """Inverse of :func:`pack` for replies and telemetry (our own daemon's output: no field limits, only the
    size); raises :class:`~rtc.errors.ProtocolError` on anything that is not msgpack."""
    if len(data) > 64 * MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {len(data)} bytes: larger than {64 * MAX_MESSAGE_BYTES}")
    try:
        return msgpack.unpackb(data, raw=False, object_hook=_hook, strict_map_key=False)
    except ProtocolError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise ProtocolError(f"not a msgpack message ({type(exc).__name__}: {exc})") from None


class _Slices:
    """File-like view of a buffer for msgpack's Unpacker: each ``read`` returns the next slice."""

    def __init__(self, data) -> None:
        self.view = memoryview(data).cast("B")
        self.pos = 0

    def read(self, n: int) -> bytes:
        chunk = bytes(self.view[self.pos:self.pos + n])
        self.pos += len(chunk)
        return chunk


class _Budget:
    """Counts containers and list items as the decoder completes them; raises past the limits."""

    def __init__(self) -> None:
        self.containers = 0
        self.items = 0

    def _count(self) -> None:
        self.containers += 1
        if self.containers > MAX_CONTAINERS:
            raise ProtocolError(f"request has more than {MAX_CONTAINERS} lists and maps; send arrays as numpy "
                                "arrays (rtc.daemon.control.wire.pack), not nested lists")

    def list_hook(self, obj: list) -> list:
        self._count()
        self.items += len(obj)
        if self.items > MAX_LIST_ITEMS:
            raise ProtocolError(f"request has more than {MAX_LIST_ITEMS} list items in all; send arrays as numpy "
                                "arrays (rtc.daemon.control.wire.pack)")
        return obj

    def object_hook(self, obj: dict) -> object:
        self._count()
        return _hook(obj)


_CONTAINER_TYPES = {dict, list}


def _depth(obj: object, level: int = 1) -> int:
    if level > MAX_DEPTH:
        return level
    values = obj.values() if isinstance(obj, dict) else obj
    if not set(map(type, values)) & _CONTAINER_TYPES:  # rows of numbers: no Python loop over them
        return level
    return max([_depth(v, level + 1) for v in values if isinstance(v, (dict, list))], default=level)


def decode_request(data) -> dict:
    """Decode one request under every bound; returns the map (``cmd`` a string) or raises ProtocolError.

    ``data`` is any buffer (bytes, a ZeroMQ frame's buffer); nothing is copied beyond one slice at a time and
    the binary payloads.
    """
    size = memoryview(data).nbytes
    if size > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {size} bytes refused: the limit is {MAX_MESSAGE_BYTES} bytes")
    if size == 0:
        raise ProtocolError("empty message; a request is a msgpack map with a string 'cmd' (e.g. {'cmd': 'status'})")
    budget = _Budget()
    src = _Slices(data)
    u = msgpack.Unpacker(src, read_size=READ_CHUNK, max_buffer_size=MAX_MESSAGE_BYTES, raw=False,
                         strict_map_key=True, object_hook=budget.object_hook, list_hook=budget.list_hook,
                         max_str_len=MAX_STR_LEN, max_bin_len=MAX_MESSAGE_BYTES, max_array_len=MAX_ARRAY_LEN,
                         max_map_len=MAX_MAP_LEN, max_ext_len=0, ext_hook=_no_ext)
    try:
        msg = u.unpack()
    except ProtocolError:
        raise
    except msgpack.OutOfData:
        raise ProtocolError("truncated msgpack message") from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise ProtocolError(f"not a valid request ({type(exc).__name__}: {exc}); limits: strings {MAX_STR_LEN}, "
                            f"lists {MAX_ARRAY_LEN}, maps {MAX_MAP_LEN} entries, map keys strings") from None
    if u.tell() != size:
        raise ProtocolError(f"{size - u.tell()} bytes after the request map; send one msgpack object per message")
    if not isinstance(msg, dict) or not isinstance(msg.get("cmd"), str):
        raise ProtocolError("a request is a msgpack map with a string 'cmd' (e.g. {'cmd': 'status'})")
    if len(msg["cmd"]) > 32:
        raise ProtocolError(f"command name of {len(msg['cmd'])} characters: unknown command")
    if _depth(msg) > MAX_DEPTH:  # (the container budget already bounds it; this names the reason)
        raise ProtocolError(f"request nested deeper than {MAX_DEPTH} levels")
    return msg


def _no_ext(code: int, data: bytes) -> object:
    raise ProtocolError(f"msgpack extension type {code} not allowed in a request")


# Known commands' fields: name -> (type check, meaning). Commands not listed pass with only the decode bounds
# (the command layer names unknown commands).
def _is_str(v: object) -> bool:
    return isinstance(v, str)


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _any(v: object) -> bool:
    return True


_NAME = (_is_str, "a parameter name (string)")
FIELDS: dict[str, dict[str, tuple]] = {
    "ping": {}, "status": {}, "stats": {}, "params": {}, "trips": {}, "reset_counters": {},
    "zero": {"tools": (lambda v: isinstance(v, bool), "true or false")},
    "get": {"name": _NAME},
    "set": {"name": _NAME, "value": (_any, "the value (checked against the parameter's type and limits)")},
    "loop": {"state": (lambda v: v in ("on", "off") or isinstance(v, bool), "'on' or 'off'")},
    "step": {"n": (_is_int, "an integer number of frames")},
    "swap": {"path": (_is_str, "a model file path (string)"),
             "reference": (lambda v: v is None or _is_str(v), "an .npz path (string)"),
             "atol": (lambda v: v is None or (_is_real(v) and 0 <= v <= 1e6), "a tolerance in nm, 0 to 1e6"),
             "warmup": (lambda v: v is None or (_is_int(v) and 0 <= v <= MAX_SWAP_WARMUP),
                        f"warm-up runs, an integer 0 to {MAX_SWAP_WARMUP}")},
    "og": {"action": (lambda v: v in ("on", "off", "status"), "'on', 'off' or 'status'")},
    "gains": {"action": (lambda v: v == "optimise", "'optimise'"),
              "frames": (lambda v: v is None or (_is_int(v) and v > 0), "a number of frames (integer > 0)"),
              "dry_run": (lambda v: isinstance(v, bool), "true or false")},
    "predictor": {"action": (lambda v: v in ("fit", "install", "on", "off", "status"),
                             "'fit', 'install', 'on', 'off' or 'status'"),
                  "frames": (lambda v: v is None or (_is_int(v) and v > 0), "a number of frames (integer > 0)"),
                  "fit": (lambda v: isinstance(v, dict), "a fit: a map of arrays (FitReport.to_wire)")},
    "shadow": {"action": (lambda v: v in ("load", "off", "status"), "'load', 'off' or 'status'"),
               "path": (lambda v: v is None or _is_str(v), "a model file path (string)"),
               "reference": (lambda v: v is None or _is_str(v), "an .npz path (string)"),
               "atol": (lambda v: v is None or (_is_real(v) and 0 <= v <= 1e6), "a tolerance in nm, 0 to 1e6"),
               "warmup": (lambda v: v is None or (_is_int(v) and 0 <= v <= MAX_SWAP_WARMUP),
                          f"warm-up runs, an integer 0 to {MAX_SWAP_WARMUP}")},
    "handover": {"bumpless": (lambda v: v is None or isinstance(v, bool), "true or false")},
}


def check_fields(msg: dict) -> None:
    """Refuse unknown or mistyped fields of a known command (ProtocolError naming the field)."""
    cmd = msg["cmd"]
    spec = FIELDS.get(cmd)
    if spec is None:
        return
    for key, value in msg.items():
        if key == "cmd":
            continue
        if key not in spec:
            allowed = ", ".join(spec) or "none"
            raise ProtocolError(f"{cmd}: unknown field {key!r} (allowed: {allowed})")
        ok, meaning = spec[key]
        if not ok(value):
            raise ProtocolError(f"{cmd}: field {key!r} must be {meaning}, got {type(value).__name__} {value!r:.60}")
