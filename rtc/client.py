"""The Python client of a running control daemon (``rtc run``): requests, replies and telemetry.

Chain: a script or ``rtc ctl`` -> :class:`LoopClient` (ZeroMQ REQ, msgpack via :mod:`rtc.daemon.control.wire`)
-> the daemon's ``control.endpoint`` (:mod:`rtc.daemon.control.server`, :mod:`rtc.daemon.control.commands`)
-> the loop applies the change at its next frame boundary. Telemetry: :class:`Subscriber` (ZeroMQ SUB) on
``control.telemetry_endpoint`` receives the daemon's ``telemetry`` snapshots and its ``param`` and ``event``
messages.

Every :class:`LoopClient` method sends one request and returns plain Python values (numpy arrays for array
parameters). An error reply raises :class:`CommandRefused` (a :class:`~rtc.errors.RtcError`; a refused
parameter is also a :class:`~rtc.errors.ParamError`, a refused swap a :class:`~rtc.errors.SwapError`), no
reply within the timeout raises :class:`ControlTimeout` (also a :class:`TimeoutError`). After a timeout the
client drops its socket (a REQ socket that sent without receiving accepts nothing more) and the next call
connects afresh, so a client outlives a daemon restart. A client is safe to share between threads (one request
at a time); a :class:`Subscriber` is not.

Scripting a loop
----------------
With a daemon running (``rtc run rtc/configs/small_linear.toml`` and its camera)::

    from rtc.client import LoopClient
    from rtc.errors import ParamError

    with LoopClient("tcp://127.0.0.1:5560", telemetry="tcp://127.0.0.1:5561") as ctl:
        print(ctl.status()["state"])              # 'ACTIVE' once frames arrive
        ctl.set("gain", 0.3)
        factors = ctl.get("gain_factors")         # a numpy array, one factor per mode
        factors[: len(factors) // 2] = 0.5
        ctl.set("gain_factors", factors)
        ctl.loop(True)                            # close the loop at the next frame boundary
        with ctl.subscribe() as telemetry:        # the daemon's snapshots, telemetry_hz a second
            for _, message in zip(range(3), telemetry):
                snap = message.data
                print(snap["frames"], f"{snap['rate_hz']:.0f} Hz", snap["latency_us"]["p99_us"])
        try:
            ctl.set("gain", 5.0)                  # beyond the parameter's limits
        except ParamError as exc:
            print("refused:", exc)
        ctl.loop(False)
        print(ctl.trips())                        # the last safety trips, oldest first

With CURVE on the daemon (``control.curve_secret_key_file``), give this client's key pair and the daemon's
public key: ``LoopClient(endpoint, curve_key="ops.key_secret", server_key="server.key")`` (``rtc ctl keygen``
writes them).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterable, Iterator
from typing import NamedTuple

import numpy as np
import zmq

from rtc.daemon.control.wire import pack, unpack
from rtc.errors import ParamError, ProtocolError, RtcError, SwapError

__all__ = ["LoopClient", "Subscriber", "Published", "request", "CommandRefused", "ParamRefused", "SwapRefused",
           "ProtocolRefused", "ControlTimeout", "DEFAULT_ENDPOINT", "DEFAULT_TELEMETRY", "ENDPOINT_ENV",
           "TELEMETRY_ENV", "default_endpoint", "default_telemetry", "find_loop"]

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5560"
"""The default ``control.endpoint`` of ``rtc run``."""
DEFAULT_TELEMETRY = "tcp://127.0.0.1:5561"
"""The default ``control.telemetry_endpoint`` of ``rtc run``."""
ENDPOINT_ENV, TELEMETRY_ENV = "RTC_ENDPOINT", "RTC_TELEMETRY"
"""Environment variables that replace the defaults (for every ``rtc`` command and script on a shared host)."""


def default_endpoint() -> str:
    """``$RTC_ENDPOINT``, else :data:`DEFAULT_ENDPOINT`."""
    return os.environ.get(ENDPOINT_ENV) or DEFAULT_ENDPOINT


def default_telemetry() -> str:
    """``$RTC_TELEMETRY``, else :data:`DEFAULT_TELEMETRY`."""
    return os.environ.get(TELEMETRY_ENV) or DEFAULT_TELEMETRY


def find_loop(name: str) -> tuple[str, str]:
    """``(control endpoint, telemetry endpoint)`` of the running loop ``name`` in this stream directory
    (its daemon announces them at start: :mod:`rtc.daemon.process.announce`).

    Raises
    ------
    rtc.daemon.process.announce.LoopNotFound
        No running loop of that name.
    """
    from rtc.daemon.process.announce import lookup

    rec = lookup(name)
    return rec["endpoint"], rec.get("telemetry", "")


# ---------------------------------------------------------------------------------------------------- errors
class ControlTimeout(RtcError, TimeoutError):
    """No reply (or no telemetry) within the timeout: no daemon there, or the CURVE keys were refused."""


class CommandRefused(RtcError):
    """The daemon answered a request with an error reply (its reason in :attr:`error`).

    Attributes
    ----------
    cmd : str
        The refused command (``"set"``, ``"swap"``...).
    error : str
        The daemon's reason, as it sent it (it names the parameter, field or file).
    kind : str
        The daemon-side exception type (``"ParamError"``, ``"SwapError"``, ``"ProtocolError"``...), or ''.
    reply : dict
        The whole error reply.
    """

    def __init__(self, cmd: str, reply: dict, endpoint: str = "") -> None:
        self.cmd = cmd
        self.reply = reply
        self.error = str(reply.get("error", reply))
        self.kind = str(reply.get("type", ""))
        where = f" by the daemon at {endpoint}" if endpoint else ""
        super().__init__(f"{cmd} refused{where}: {self.error}")


class ParamRefused(CommandRefused, ParamError):
    """A parameter was unknown, mistyped, of the wrong shape or out of its limits (the message names it)."""


class SwapRefused(CommandRefused, SwapError):
    """An engine swap was refused; the running engine is untouched."""


class ProtocolRefused(CommandRefused, ProtocolError):
    """The daemon could not take the request: an unknown command, field or a value of the wrong type."""


_REFUSALS = {"ParamError": ParamRefused, "SwapError": SwapRefused, "ProtocolError": ProtocolRefused}


def _refused(cmd: str, reply: dict, endpoint: str) -> CommandRefused:
    return _REFUSALS.get(reply.get("type"), CommandRefused)(cmd, reply, endpoint)


# ---------------------------------------------------------------------------------------------------- keys
def _curve_keys(curve_key: str | os.PathLike | None, server_key: str | os.PathLike | None,
                curve: dict | None) -> dict | None:
    if curve is not None:
        if curve_key is not None or server_key is not None:
            raise ValueError("give either curve (loaded keys) or curve_key and server_key (key files), not both")
        missing = {"public", "secret", "server"} - set(curve)
        if missing:
            raise ValueError(f"curve: keys {sorted(missing)} missing; expected 'public', 'secret', 'server'")
        return dict(curve)
    if (curve_key is None) != (server_key is None):
        raise ValueError("curve_key and server_key go together (this client's NAME.key_secret, the daemon's "
                         "public SERVER.key)")
    if curve_key is None:
        return None
    from rtc.daemon.control.auth import load_keys

    public, secret = load_keys(curve_key, "curve_key", need_secret=True)
    server, _ = load_keys(server_key, "server_key", need_secret=False)
    return {"public": public, "secret": secret, "server": server}


def _apply_curve(sock: zmq.Socket, curve: dict | None) -> None:
    if curve:
        sock.curve_publickey, sock.curve_secretkey = curve["public"], curve["secret"]
        sock.curve_serverkey = curve["server"]


def _timeout_ms(timeout: float) -> int:
    """ZeroMQ's RCVTIMEO for ``timeout`` seconds (``math.inf``: -1, wait for ever)."""
    t = float(timeout)
    if not t > 0:
        raise ValueError(f"timeout must be > 0 seconds, got {timeout!r}")
    return -1 if t == float("inf") else max(1, int(round(t * 1e3)))


# ---------------------------------------------------------------------------------------------------- client
def _model_check_fields(reference, atol, warmup) -> dict:
    """The request fields of a model's check before it runs (``swap`` and ``shadow load``): those given."""
    fields: dict = {}
    if reference is not None:
        fields["reference"] = os.fspath(reference)
    if atol is not None:
        fields["atol"] = float(atol)
    if warmup is not None:
        fields["warmup"] = int(warmup)
    return fields


class LoopClient:
    """A connection to one daemon's control socket (and the address of its telemetry socket).

    Parameters
    ----------
    endpoint : str, optional
        The daemon's ``control.endpoint`` (default ``tcp://127.0.0.1:5560``; ``ipc://...`` works too).
    telemetry : str, optional
        The daemon's ``control.telemetry_endpoint``, used by :meth:`subscribe` (default
        ``tcp://127.0.0.1:5561``).
    timeout : float, optional
        Seconds to wait for each reply (default 10; a change waits for a frame boundary, at most the trigger
        timeout plus 1 s on the daemon's side).
    swap_timeout : float, optional
        Seconds to wait for a :meth:`swap` reply (default 120: loading, warming up and checking an engine).
    curve_key, server_key : str or path-like, optional
        CURVE: this client's key pair file (``NAME.key_secret``) and the daemon's public key file
        (``SERVER.key``), both or neither; see :mod:`rtc.daemon.control.auth`.
    curve : dict, optional
        Already loaded CURVE keys ``{"public", "secret", "server"}`` (Z85 bytes), instead of the files.

    Raises
    ------
    ValueError
        A timeout that is not positive, or CURVE arguments that do not go together.
    rtc.errors.DaemonConfigError
        A CURVE key file is missing or unusable.

    Notes
    -----
    Nothing is connected until the first request. Every method raises :class:`ControlTimeout` when no reply
    comes in time and :class:`CommandRefused` (or its subclasses) on an error reply; :attr:`last_reply` holds
    the whole reply of the last request that was answered (``ok`` included; what ``rtc ctl --json`` prints).
    A change that timed out was sent all the same: the daemon may still apply it (``status()`` tells).
    """

    def __init__(self, endpoint: str | None = None, telemetry: str | None = None, *,
                 timeout: float = 10.0, swap_timeout: float = 120.0, curve_key: str | os.PathLike | None = None,
                 server_key: str | os.PathLike | None = None, curve: dict | None = None) -> None:
        _timeout_ms(timeout)
        _timeout_ms(swap_timeout)
        self.endpoint = endpoint or default_endpoint()
        self.telemetry = default_telemetry() if telemetry is None else telemetry
        self.timeout = float(timeout)
        self.swap_timeout = float(swap_timeout)
        self.curve = _curve_keys(curve_key, server_key, curve)
        self.last_reply: dict = {}
        self._ctx = zmq.Context.instance()
        self._sock: zmq.Socket | None = None
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return (f"LoopClient({self.endpoint!r}, telemetry={self.telemetry!r}, timeout={self.timeout:g}"
                f"{', curve' if self.curve else ''})")

    def __enter__(self) -> LoopClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @classmethod
    def for_loop(cls, name: str, **kwargs) -> LoopClient:
        """A client of the running loop ``name`` (its announced endpoints: :func:`find_loop`)."""
        endpoint, telemetry = find_loop(name)
        return cls(endpoint, telemetry, **kwargs)

    def close(self) -> None:
        """Close the control socket (a later request connects again)."""
        with self._lock:
            self._drop()

    def _drop(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def _connected(self) -> zmq.Socket:
        if self._sock is None:
            sock = self._ctx.socket(zmq.REQ)
            try:
                sock.setsockopt(zmq.LINGER, 0)
                _apply_curve(sock, self.curve)
                sock.connect(self.endpoint)
            except zmq.ZMQError as exc:
                sock.close(linger=0)
                raise RtcError(f"cannot connect to {self.endpoint!r}: {exc} (an endpoint is like "
                               f"tcp://127.0.0.1:5560 or ipc:///tmp/aol0.ctl)") from None
            self._sock = sock
        return self._sock

    # ------------------------------------------------------------------ requests
    def request(self, msg: dict, timeout: float | None = None) -> dict:
        """Send one request map and return the reply map as it came, error replies included.

        Parameters
        ----------
        msg : dict
            ``{"cmd": NAME, ...}`` (see :mod:`rtc.daemon.control.commands`); numpy arrays allowed.
        timeout : float, optional
            Seconds to wait for the reply (default :attr:`timeout`).

        Returns
        -------
        dict
            ``{"ok": True, ...}`` or ``{"ok": False, "error": ..., "type": ...}``.

        Raises
        ------
        ControlTimeout
            No reply in time; the socket is dropped and the next request reconnects.
        rtc.errors.ProtocolError
            The reply was not a msgpack map.
        TypeError
            ``msg`` holds something msgpack cannot carry.
        """
        ms = _timeout_ms(self.timeout if timeout is None else timeout)
        data = pack(msg)
        with self._lock:
            sock = self._connected()
            sock.setsockopt(zmq.SNDTIMEO, ms)
            sock.setsockopt(zmq.RCVTIMEO, ms)
            try:
                sock.send(data)
                raw = sock.recv()
            except zmq.Again:
                self._drop()  # the REQ socket waits for a reply that may never come: start a fresh one
                hint = " or the CURVE keys were refused" if self.curve else ""
                raise ControlTimeout(f"no reply from {self.endpoint} within {ms / 1e3:g} s (is `rtc run` running "
                                     f"there{hint}?)") from None
            except zmq.ZMQError as exc:
                self._drop()
                raise RtcError(f"request to {self.endpoint} failed: {exc}") from None
            except BaseException:  # e.g. KeyboardInterrupt in recv: the socket is mid-request, never reuse it
                self._drop()
                raise
        reply = unpack(raw)
        if not isinstance(reply, dict):
            raise ProtocolError(f"reply from {self.endpoint} is a {type(reply).__name__}, not a map")
        self.last_reply = reply
        return reply

    def call(self, cmd: str, *, timeout: float | None = None, **fields: object) -> dict:
        """Send ``{"cmd": cmd, **fields}``; return the reply without its ``ok`` key.

        Raises
        ------
        CommandRefused
            An error reply (:class:`ParamRefused`, :class:`SwapRefused`, :class:`ProtocolRefused` by reason).
        ControlTimeout
            No reply in time.
        """
        reply = self.request({"cmd": cmd, **fields}, timeout)
        if reply.get("ok") is not True:
            raise _refused(cmd, reply, self.endpoint)
        return {k: v for k, v in reply.items() if k != "ok"}

    # ------------------------------------------------------------------ reads
    def ping(self) -> float:
        """The daemon's clock (epoch seconds) when it answered: is it alive?"""
        return float(self.call("ping")["pong"])

    def status(self) -> dict:
        """The loop's state and counters.

        Returns
        -------
        dict
            ``state`` ('INIT', 'ACTIVE'...), ``loop`` (closed?), ``frames``, ``rate_hz``, ``latency_us``
            (percentiles), ``engine``, ``trips``, ``last_trip``, ``swap_pending``, ``changes`` and more
            (:meth:`rtc.daemon.loop.RtcLoop.status`).
        """
        return self.call("status")

    def params(self) -> list[dict]:
        """Every parameter: ``name``, ``kind``, ``shape``, ``lo``, ``hi``, ``unit``, ``doc``, sorted by name."""
        return list(self.call("params")["params"])

    def get(self, name: str) -> object:
        """A parameter's current value: a float, int or bool, or a numpy array for an array parameter.

        Raises
        ------
        ParamRefused
            Unknown parameter (the message names it).
        """
        return self.call("get", name=name)["value"]

    def param_values(self) -> dict[str, object]:
        """Every parameter's current value, by name (one request per parameter)."""
        return {p["name"]: self.get(p["name"]) for p in self.params()}

    def stats(self) -> dict:
        """Per-stage timing statistics: ``frames``, ``rate_hz``, ``window``..., ``stages`` -> name ->
        ``median_us``, ``p90_us``, ``p99_us``, ``p999_us``, ``max_us``."""
        return self.call("stats")["stats"]

    def trips(self) -> list[dict]:
        """The last safety trips, oldest first: ``time_s`` (epoch), ``frame``, ``reason``."""
        return list(self.call("trips")["trips"])

    # ------------------------------------------------------------------ changes
    def set(self, name: str, value: object) -> bool:
        """Set a parameter at the next frame boundary.

        Parameters
        ----------
        name : str
            The parameter (:meth:`params` lists them).
        value : float, int, bool, array-like
            Checked by the daemon against the parameter's type, shape and limits.

        Returns
        -------
        bool
            True when applied, False when queued (no frame boundary came within the daemon's wait).

        Raises
        ------
        ParamRefused
            The name is unknown, or the value mistyped, misshaped or out of limits; nothing changed.
        """
        return bool(self.call("set", name=name, value=value)["applied"])

    def loop(self, on: bool | str) -> bool:
        """Close (``True`` or ``"on"``) or open (``False`` or ``"off"``) the loop; True when applied."""
        if isinstance(on, (bool, np.bool_)):
            state = "on" if on else "off"
        elif on in ("on", "off"):
            state = on
        else:  # (not bool(on): 'off' and 'no' are true)
            raise TypeError(f"loop: on must be True/False or 'on'/'off', got {on!r}")
        return bool(self.call("loop", state=state)["applied"])

    def zero(self, tools: bool = False) -> bool:
        """Set the modal command and the loop's DM channel to 0 and post the DM; True once the post reached the
        DM streams, False when not applied yet (no frame boundary within the daemon's wait). A failed post (a
        damaged DM stream) is a :class:`CommandRefused` whose ``kind`` is ``"OutputError"``. ``tools``: the
        operator's tools restart as the config starts them (tracker, POL ring, predictor fit forgotten)."""
        return bool((self.call("zero", tools=True) if tools else self.call("zero"))["applied"])

    def step(self, n: int) -> bool:
        """Close the loop for ``n`` frames (1 to 10,000,000), then open it; True when applied."""
        return bool(self.call("step", n=int(n))["applied"])

    def reset_counters(self) -> bool:
        """Zero the per-mode limit-hit counters; True when applied."""
        return bool(self.call("reset_counters")["applied"])

    def swap(self, path: str | os.PathLike, *, reference: str | os.PathLike | None = None,
             atol: float | None = None, warmup: int | None = None, timeout: float | None = None) -> dict:
        """Load, check and switch to another engine at a frame boundary.

        Parameters
        ----------
        path : str or path-like
            A model on the daemon's machine: ``.onnx``, ``.npz`` or an ``rtc export`` folder. A relative path
            is resolved by the daemon (against its config's folder, then its working directory).
        reference : str or path-like, optional
            An ``.npz`` with inputs ``x`` and outputs ``y`` the new engine must reproduce.
        atol : float, optional
            Tolerance of that check, nm.
        warmup : int, optional
            Warm-up runs before the switch (0 to 1000; default the config's ``engine.warmup_runs``).
        timeout : float, optional
            Seconds to wait (default :attr:`swap_timeout`).

        Returns
        -------
        dict
            ``switched`` (True once the loop runs the new engine) and the check's report.

        Raises
        ------
        SwapRefused
            The model could not be loaded, differs in shape, or failed the warm-up or reference check; the
            running engine is untouched.
        ControlTimeout
            No reply in time. The swap goes on in the daemon: ``status()["swap_pending"]`` names it until it is
            done, then ``status()["engine"]`` tells whether it switched.
        """
        fields: dict = {"path": os.fspath(path), **_model_check_fields(reference, atol, warmup)}
        return self.call("swap", timeout=self.swap_timeout if timeout is None else timeout, **fields)

    # ------------------------------------------------------------------ the operator's tools
    def og(self, action: str = "status") -> dict:
        """Optical-gain tracking: ``"on"`` (dither and track from the next frame boundary), ``"off"`` (stop; the
        designed gain factors and zeropoint back) or ``"status"``.

        Returns
        -------
        dict
            on/off: ``tracking``, ``applied`` (and for on: ``probes``, ``cycles``, ``window``); status: ``og``,
            the tracker's state (``windows``, ``mean_gain``, ``held``, ``last_window`` with each probe's ``g``,
            ``snr``... , ``optical_gains``, ``base_factors``) or None when the loop never tracked.
        """
        return self.call("og", action=action)

    def gains_optimise(self, frames: int | None = None, *, dry_run: bool = False,
                       timeout: float | None = None) -> dict:
        """Per-mode integrator gains from the last ``frames`` frames of pseudo-open-loop data (default: all the
        daemon keeps), applied as ``gain_factors`` at a frame boundary unless ``dry_run``.

        Returns
        -------
        dict
            ``table`` (per mode: ``mode``, ``old_gain``, ``new_gain``, ``expected_residual_nm``,
            ``expected_residual_old_nm``, ``old_factor``, ``new_factor``...), ``gain_factors`` (the new designed
            factors), ``expected_residual_nm`` / ``expected_residual_old_nm`` (rss over the modes), ``applied``,
            ``dry_run``, ``frames``, ``compensated`` (the optical-gain tracker divides them by g).

        Raises
        ------
        ParamRefused
            No POL ring, or it holds fewer than ``frames`` frames (the message says how many).
        """
        fields: dict = {"action": "optimise", "dry_run": bool(dry_run)}
        if frames is not None:
            fields["frames"] = int(frames)
        return self.call("gains", timeout=self.swap_timeout if timeout is None else timeout, **fields)

    def predictor(self, action: str = "status", frames: int | None = None, *, timeout: float | None = None) -> dict:
        """Predictive control: ``"fit"`` (on the last ``frames`` POL frames, default all; installed at a frame
        boundary; each mode falls back to the integrator as the fit's checks decide), ``"on"``, ``"off"`` or
        ``"status"``.

        Returns
        -------
        dict
            fit: ``installed``, ``summary`` (modes ``driven``, per method, held-out errors), ``table`` (per mode);
            on/off: ``enabled``, ``applied``, ``fitted``, ``driven``; status: ``predictor`` (None without a POL ring).
        """
        fields: dict = {"action": action}
        if frames is not None:
            fields["frames"] = int(frames)
        slow = action == "fit"
        return self.call("predictor", timeout=(self.swap_timeout if slow else None) if timeout is None else timeout,
                         **fields)

    def shadow(self, action: str = "status", path: str | os.PathLike | None = None, *,
               reference: str | os.PathLike | None = None, atol: float | None = None, warmup: int | None = None,
               timeout: float | None = None) -> dict:
        """A shadow engine on the loop's frames: ``"load"`` ``path`` (checked like a :meth:`swap`), ``"off"`` or
        ``"status"`` (its agreement with the loop's engine: ``rms_diff_nm`` and ``correlation`` per mode,
        ``runs``, ``skipped``, ``overwritten``, ``cost_us``).

        Raises
        ------
        SwapRefused
            The model could not be loaded or failed a check (load).
        """
        fields: dict = {"action": action, **({} if path is None else {"path": os.fspath(path)}),
                        **_model_check_fields(reference, atol, warmup)}
        slow = action == "load"
        return self.call("shadow", timeout=(self.swap_timeout if slow else None) if timeout is None else timeout,
                         **fields)

    def handover(self, bumpless: bool | None = None) -> dict:
        """Switch the loop's engine and the shadow (the integrator kept); ``bumpless`` (default the daemon's
        ``handover.bumpless``) ramps their mismatch out over ``handover.ramp_frames``.

        Returns
        -------
        dict
            ``switched``, ``engine`` (now), ``shadow`` (the engine left), ``predicted_step_um``,
            ``full_step_um``, ``max_step_um``, ``ramp_frames``, ``mismatch_rms_nm``...

        Raises
        ------
        CommandRefused
            No shadow, one that may not be switched to or has not run enough, or a predicted actuator step
            over ``handover.max_step_um`` (the message gives the numbers); nothing changed.
        """
        return self.call("handover", **({} if bumpless is None else {"bumpless": bool(bumpless)}))

    # ------------------------------------------------------------------ telemetry
    def subscribe(self, topics: str | Iterable[str] | None = ("telemetry",), *, timeout: float | None = None,
                  use_keys: bool = True) -> Subscriber:
        """A :class:`Subscriber` on this daemon's telemetry endpoint.

        Parameters
        ----------
        topics : str or iterable of str or None, optional
            ``"telemetry"`` (snapshots), ``"param"`` (parameter changes), ``"event"`` (zero, step, swap, trips);
            None for all.
        timeout : float, optional
            Seconds to wait for each message (default :attr:`timeout`).
        use_keys : bool, optional
            Use this client's CURVE keys (default): a daemon with CURVE on makes its telemetry socket a CURVE
            server too, loopback or not. False: subscribe without keys (a daemon without CURVE).
        """
        return Subscriber(self.telemetry, topics, timeout=self.timeout if timeout is None else timeout,
                          curve=self.curve if use_keys else None)


class Published(NamedTuple):
    """One message of the telemetry socket."""

    topic: str
    """``telemetry``, ``param`` or ``event``."""
    data: dict
    """The snapshot, the parameter change or the event (numpy arrays for array values)."""


class Subscriber:
    """A ZeroMQ SUB socket on a daemon's telemetry endpoint; iterate it for :class:`Published` messages.

    Parameters
    ----------
    endpoint : str, optional
        The daemon's ``control.telemetry_endpoint`` (default ``tcp://127.0.0.1:5561``).
    topics : str or iterable of str or None, optional
        Topics to receive (default ``("telemetry",)``); None for all.
    timeout : float, optional
        Seconds to wait for each message (default 10).
    curve : dict, optional
        CURVE keys ``{"public", "secret", "server"}`` for a telemetry endpoint beyond loopback.

    Notes
    -----
    A subscription reaches the daemon shortly after connecting (ZeroMQ's "slow joiner"): ``param`` and
    ``event`` messages sent in that moment are not received; snapshots come ``telemetry_hz`` times a second.
    A subscriber that reads too slowly loses messages (the daemon never waits for it). Iteration ends only
    by :class:`ControlTimeout` or by leaving the loop.
    """

    def __init__(self, endpoint: str = DEFAULT_TELEMETRY, topics: str | Iterable[str] | None = ("telemetry",), *,
                 timeout: float = 10.0, curve: dict | None = None) -> None:
        _timeout_ms(timeout)
        self.endpoint = endpoint
        self.timeout = float(timeout)
        self.topics = [""] if topics is None else [topics] if isinstance(topics, str) else list(topics)
        sock = zmq.Context.instance().socket(zmq.SUB)
        try:
            sock.setsockopt(zmq.LINGER, 0)
            for t in self.topics:
                sock.setsockopt(zmq.SUBSCRIBE, t.encode())
            _apply_curve(sock, curve)
            sock.connect(endpoint)
        except zmq.ZMQError as exc:
            sock.close(linger=0)
            raise RtcError(f"cannot connect to {endpoint!r}: {exc}") from None
        self._sock: zmq.Socket | None = sock

    def __enter__(self) -> Subscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the socket."""
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def recv(self, timeout: float | None = None) -> Published:
        """The next message.

        Raises
        ------
        ControlTimeout
            Nothing arrived within ``timeout`` s (default :attr:`timeout`).
        """
        if self._sock is None:
            raise RtcError(f"subscriber of {self.endpoint} is closed")
        ms = _timeout_ms(self.timeout if timeout is None else timeout)
        self._sock.setsockopt(zmq.RCVTIMEO, ms)
        try:
            parts = self._sock.recv_multipart()
        except zmq.Again:
            raise ControlTimeout(f"no telemetry from {self.endpoint} within {ms / 1e3:g} s") from None
        data = unpack(parts[-1])
        return Published(parts[0].decode(errors="replace"), data if isinstance(data, dict) else {"value": data})

    def __iter__(self) -> Iterator[Published]:
        while True:
            yield self.recv()


# ---------------------------------------------------------------------------------------------------- one-shot
def request(endpoint: str, msg: dict, timeout: float = 10.0, curve: dict | None = None) -> dict:
    """Send one request on a fresh connection and return the reply map as it came (error replies included).

    Parameters
    ----------
    endpoint : str
        The daemon's ``control.endpoint``.
    msg : dict
        ``{"cmd": NAME, ...}``.
    timeout : float, optional
        Seconds to wait for the reply.
    curve : dict, optional
        ZeroMQ CURVE keys ``{"public", "secret", "server"}`` (bytes, Z85), see :mod:`rtc.daemon.control.auth`.

    Raises
    ------
    ControlTimeout
        No reply within ``timeout`` s (also what an unauthorized CURVE client sees: the server drops it).
    """
    with LoopClient(endpoint, timeout=timeout, curve=curve) as client:
        return client.request(msg)

