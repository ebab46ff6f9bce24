"""Control (ZeroMQ REP, msgpack) and telemetry (ZeroMQ PUB) of a running loop, in their own thread.

Chain: ``rtc ctl`` (REQ) -> :class:`ControlServer` -> :mod:`rtc.daemon.commands` (validate, log, queue) -> the loop
applies at the next frame boundary. Telemetry: every ``1 / telemetry_hz`` s the same thread publishes a
snapshot (state, counters, latency percentiles, last modes and commands) on the PUB socket as
``[b"telemetry", msgpack]``; nothing is published from the hot loop.

Messages are msgpack maps ``{"cmd": NAME, ...}``; replies are ``{"ok": true, ...}`` or
``{"ok": false, "error": "..."}``. Anything that fails to decode gets an error reply and the loop is unaffected.
Arrays travel as ``{"__ndarray__": true, "dtype", "shape", "data"}`` (see :func:`rtc.daemon.protocol.pack`), or as plain lists.
"""

from __future__ import annotations

import logging
import threading
import time

import zmq

from rtc.daemon.commands import Commands
from rtc.daemon.protocol import MAX_MESSAGE_BYTES, pack, unpack
from rtc.errors import ProtocolError, RtcError

__all__ = ["ControlServer"]

log = logging.getLogger(__name__)

class ControlServer:
    """REP control socket plus PUB telemetry socket, served by one background thread.

    Parameters
    ----------
    loop : RtcLoop
        The loop to control.
    endpoint : str
        REP bind address, e.g. ``tcp://127.0.0.1:5560`` or ``ipc:///tmp/aol0.ctl``.
    telemetry_endpoint : str
        PUB bind address; '' disables telemetry.
    cpus : list of int, optional
        CPU affinity of the server thread.
    """

    def __init__(self, loop, endpoint: str, telemetry_endpoint: str = "", cpus: list[int] | None = None) -> None:
        self.loop = loop
        self.commands = Commands(loop)
        self.endpoint = endpoint
        self.telemetry_endpoint = telemetry_endpoint
        self.cpus = list(cpus or [])
        self.requests = 0
        self.errors = 0
        self.published = 0
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._ctx = zmq.Context.instance()
        self._rep = self._ctx.socket(zmq.REP)
        self._rep.setsockopt(zmq.LINGER, 0)
        self._rep.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
        try:
            self._rep.bind(endpoint)
        except zmq.ZMQError as exc:
            self._rep.close()
            raise RtcError(f"control.endpoint {endpoint!r}: cannot bind ({exc}); another daemon on this "
                           "port? choose another endpoint") from None
        self._pub = None
        if telemetry_endpoint:
            self._pub = self._ctx.socket(zmq.PUB)
            self._pub.setsockopt(zmq.LINGER, 0)
            self._pub.setsockopt(zmq.SNDHWM, 100)  # slow subscribers drop telemetry, never block us
            try:
                self._pub.bind(telemetry_endpoint)
            except zmq.ZMQError as exc:
                self._rep.close()
                self._pub.close()
                raise RtcError(f"control.telemetry_endpoint {telemetry_endpoint!r}: cannot bind ({exc})") from None

    def start(self) -> None:
        """Start the server thread (non-real-time; the loop thread sets its own priority afterwards)."""
        self._thread = threading.Thread(target=self._serve, name="rtc-control", daemon=True)
        self._thread.start()
        self._ready.wait(5.0)

    def stop(self) -> None:
        """Stop the thread and close both sockets."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self._rep.close()
        if self._pub is not None:
            self._pub.close()

    def handle(self, data: bytes) -> bytes:
        """One request -> one reply (bytes); never raises."""
        self.requests += 1
        try:
            msg = unpack(data)
            if not isinstance(msg, dict) or not isinstance(msg.get("cmd"), str):
                raise ProtocolError("a request is a msgpack map with a string 'cmd' (e.g. {'cmd': 'status'})")
            reply = self.commands.dispatch(msg)
            reply.setdefault("ok", True)
        except (RtcError, ValueError, TypeError, KeyError, OSError) as exc:
            self.errors += 1
            log.warning("control request refused: %s", exc)
            reply = {"ok": False, "error": str(exc), "type": type(exc).__name__}
        except Exception as exc:  # message boundary: a handler bug must not kill the REP thread (logged in full)
            self.errors += 1
            log.exception("control request failed unexpectedly")
            reply = {"ok": False, "error": f"internal error: {type(exc).__name__}: {exc}", "type": "InternalError"}
        try:
            return pack(reply)
        except (TypeError, ValueError) as exc:
            self.errors += 1
            return pack({"ok": False, "error": f"reply not encodable ({exc})"})

    def _serve(self) -> None:
        if self.cpus:
            from rtc.daemon.rtsettings import set_affinity

            set_affinity(self.cpus, "control thread")
        poller = zmq.Poller()
        poller.register(self._rep, zmq.POLLIN)
        self._ready.set()
        next_pub = time.monotonic()
        while not self._stop.is_set():
            period = 1.0 / max(self.loop.telemetry_hz, 0.1)
            wait_ms = max(0, int((next_pub - time.monotonic()) * 1e3)) if self._pub is not None else 100
            events = dict(poller.poll(min(wait_ms, 100)))
            if self._rep in events:
                try:
                    data = self._rep.recv(zmq.NOBLOCK)
                except zmq.ZMQError:
                    continue
                self._await_frame_boundary()  # decode, act and encode while the loop waits for a frame
                self._rep.send(self.handle(data))
            if self._pub is not None:
                self._publish_events()
                if time.monotonic() >= next_pub:
                    next_pub = time.monotonic() + period
                    self._await_frame_boundary()
                    self._publish()

    def _await_frame_boundary(self, timeout: float = 0.01) -> bool:
        """Block until the loop has finished a frame (then it waits for the next one), at most ``timeout``.

        Requests and snapshots are handled in that gap, not while the loop needs the GIL; a loop without frames
        (stopped, no camera) just costs the timeout.
        """
        lp = self.loop
        lp.frame_done.clear()
        lp.snapshot_request = True
        done = lp.frame_done.wait(timeout)
        lp.snapshot_request = False
        return done

    def _publish_events(self) -> None:
        """Send the loop's queued parameter changes and events (topics ``param``, ``event``) as they come."""
        events = self.loop.events
        while events:
            topic, data = events.popleft()
            try:
                self._pub.send_multipart([topic.encode(), pack(data)], zmq.NOBLOCK)
                self.published += 1
            except zmq.Again:
                pass  # a stuck subscriber: events are also in the daemon log
            except (TypeError, ValueError):
                log.exception("event %s not encodable; dropped (it is in the log)", topic)

    def _publish(self) -> None:
        try:
            payload = pack(self.commands.telemetry())
            self._pub.send_multipart([b"telemetry", payload], zmq.NOBLOCK)
            self.published += 1
        except zmq.Again:
            pass  # no room at the high-water mark: drop this snapshot
