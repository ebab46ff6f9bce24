"""``rtc ctl``: the operator's client of a running daemon (ZeroMQ REQ, msgpack), and a telemetry listener.

Chain: this CLI -> ``control.endpoint`` of ``rtc run`` (:mod:`rtc.daemon.server`) -> reply printed (``--json`` for
machine output). Exit code 0 when the daemon accepted the command, 1 when it refused it (the reason is printed)
or did not answer, 2 on a usage error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from rtc.daemon.protocol import request

__all__ = ["main"]

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5560"
DEFAULT_TELEMETRY = "tcp://127.0.0.1:5561"


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc ctl", description="Talk to a running control daemon (rtc run).",
        epilog="examples: rtc ctl status | rtc ctl set gain 0.4 | rtc ctl set gain_factors @g.npy | "
               "rtc ctl loop on | rtc ctl step 100 | rtc ctl swap engines/models/small_cnn.onnx | "
               "rtc ctl telemetry --count 5. Environment: MILK_SHM_DIR is not read (the daemon owns streams).")
    p.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help=f"control endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the reply (default 10)")
    p.add_argument("--json", action="store_true", help="print the reply as JSON")
    sub = p.add_subparsers(dest="command", required=True)
    for name, text in (("status", "loop state, counters, latency"), ("stats", "per-stage timing statistics"),
                       ("params", "the parameters with types and limits"), ("trips", "the last safety trips"),
                       ("ping", "is the daemon answering?"), ("zero", "modal command and loop channel to 0"),
                       ("reset-counters", "zero the per-mode limit-hit counters")):
        sub.add_parser(name, help=text)
    g = sub.add_parser("get", help="read a parameter")
    g.add_argument("name")
    s = sub.add_parser("set", help="set a parameter (JSON value, or @file.npy for arrays)")
    s.add_argument("name")
    s.add_argument("value")
    lp = sub.add_parser("loop", help="close (on) or open (off) the loop")
    lp.add_argument("state", choices=("on", "off"))
    st = sub.add_parser("step", help="close the loop for N frames")
    st.add_argument("n", type=int)
    sw = sub.add_parser("swap", help="load, check and switch to another engine at a frame boundary")
    sw.add_argument("path")
    sw.add_argument("--reference", help=".npz with reference 'x' and 'y' to check the new engine against")
    sw.add_argument("--atol", type=float, help="tolerance of the reference check, nm")
    te = sub.add_parser("telemetry", help="print telemetry snapshots from the PUB socket")
    te.add_argument("--telemetry-endpoint", default=DEFAULT_TELEMETRY)
    te.add_argument("--count", type=int, default=5)
    return p


def _parse_value(text: str) -> object:
    if text.startswith("@"):
        return np.load(Path(text[1:]))
    if text in ("on", "off"):
        return text == "on"
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text  # the daemon names the expected type


def _plain(v: object) -> object:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def _message(args: argparse.Namespace) -> dict:
    c = args.command
    if c == "get":
        return {"cmd": "get", "name": args.name}
    if c == "set":
        return {"cmd": "set", "name": args.name, "value": _parse_value(args.value)}
    if c == "loop":
        return {"cmd": "loop", "state": args.state}
    if c == "step":
        return {"cmd": "step", "n": args.n}
    if c == "swap":
        msg = {"cmd": "swap", "path": str(Path(args.path).resolve()) if Path(args.path).exists() else args.path}
        if args.reference:
            msg["reference"] = str(Path(args.reference).resolve())
        if args.atol is not None:
            msg["atol"] = args.atol
        return msg
    return {"cmd": c.replace("-", "_")}


def _print(reply: dict, as_json: bool) -> None:
    reply = _plain(reply)
    if as_json:
        print(json.dumps(reply, indent=1))
        return
    for k, v in reply.items():
        if k == "ok":
            continue
        if isinstance(v, dict):
            inner = "  ".join(f"{a}={b:.1f}" if isinstance(b, float) else f"{a}={b}" for a, b in v.items())
            print(f"{k:>18}: {inner}")
        else:
            print(f"{k:>18}: {v}")


def _telemetry(args: argparse.Namespace) -> int:
    import zmq

    from rtc.daemon.protocol import unpack

    sock = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, int(args.timeout * 1e3))
    sock.setsockopt(zmq.SUBSCRIBE, b"telemetry")
    sock.connect(args.telemetry_endpoint)
    try:
        for _ in range(args.count):
            try:
                _, payload = sock.recv_multipart()
            except zmq.Again:
                print(f"rtc ctl: no telemetry from {args.telemetry_endpoint} within {args.timeout:g} s",
                      file=sys.stderr)
                return 1
            t = unpack(payload)
            if args.json:
                print(json.dumps(_plain(t)))
            else:
                lat = t["latency_us"]
                print(f"[frame {t['frames']}] [{t['state']} loop {'ON' if t['loop'] else 'off'}] "
                      f"[f {t['rate_hz']:.1f} Hz] [lat p50 {lat['median_us']:.0f} p99 {lat['p99_us']:.0f} us] "
                      f"[missed {t['missed_frames']}] [|cmd| {float(np.linalg.norm(t['modecmd'])):.1f} nm]")
    finally:
        sock.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.command == "telemetry":
        return _telemetry(args)
    try:
        reply = request(args.endpoint, _message(args), args.timeout)
    except (TimeoutError, OSError) as exc:
        print(f"rtc ctl: {exc}", file=sys.stderr)
        return 1
    if not isinstance(reply, dict) or not reply.get("ok", False):
        err = reply.get("error", reply) if isinstance(reply, dict) else reply
        print(f"rtc ctl: refused: {err}", file=sys.stderr)
        return 1
    _print(reply, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
