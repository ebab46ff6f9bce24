"""The daemon's wire protocol: msgpack maps over ZeroMQ, numpy arrays as bytes, and the one-request client.

Where it sits: under the control server (:mod:`rtc.daemon.server`, REP) and every client (``rtc ctl``, the demo,
the replay check), so both ends encode the same way. Messages are maps ``{"cmd": NAME, ...}``; replies are
``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. Arrays travel as
``{"__ndarray__": true, "dtype", "shape", "data"}``, never pickled.
"""

from __future__ import annotations

import msgpack
import numpy as np
import zmq

from rtc.errors import ProtocolError

__all__ = ["MAX_MESSAGE_BYTES", "pack", "unpack", "request"]

MAX_MESSAGE_BYTES = 64 * 1024 * 1024


def _default(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {"__ndarray__": True, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _hook(obj: dict) -> object:
    if obj.get("__ndarray__") is True:
        try:
            return np.frombuffer(obj["data"], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(f"bad ndarray encoding ({exc})") from None
    return obj


def pack(obj: object) -> bytes:
    """msgpack bytes of ``obj`` (numpy arrays and scalars included)."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(data: bytes) -> object:
    """Inverse of :func:`pack`; raises :class:`~rtc.errors.ProtocolError` on anything that is not msgpack."""
    try:
        return msgpack.unpackb(data, raw=False, object_hook=_hook, strict_map_key=False)
    except ProtocolError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise ProtocolError(f"not a msgpack message ({type(exc).__name__}: {exc})") from None


def request(endpoint: str, msg: dict, timeout: float = 10.0) -> dict:
    """Send one request and return the reply map.

    Raises
    ------
    TimeoutError
        No reply within ``timeout`` s.
    """
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, int(timeout * 1e3))
    try:
        sock.connect(endpoint)
        sock.send(pack(msg))
        try:
            return unpack(sock.recv())
        except zmq.Again:
            raise TimeoutError(f"no reply from {endpoint} within {timeout:g} s (is `rtc run` running there?)") from None
    finally:
        sock.close()
