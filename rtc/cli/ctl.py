"""``rtc ctl``: the operator's client of a running daemon (ZeroMQ REQ, msgpack), and a telemetry listener.

Chain: this CLI -> :class:`rtc.client.LoopClient` (the client scripts use too) -> ``control.endpoint`` of
``rtc run`` (:mod:`rtc.daemon.control.server`) -> reply printed: tables with
units and UTC ISO-8601 times for ``params``/``stats``/``trips`` (``--json`` for machine output, raw values).
Exit code 0 when the daemon accepted the command, 1 when it refused it (the reason is printed) or did not
answer, 2 on a usage error. With CURVE on the daemon (``control.curve_secret_key_file``), give this client's
key pair (``--curve-key NAME.key_secret``) and the daemon's public key (``--server-key SERVER.key``);
``rtc ctl keygen DIR NAME`` writes a pair.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

import numpy as np

from rtc.client import (ENDPOINT_ENV, TELEMETRY_ENV, CommandRefused, ControlTimeout, LoopClient, default_endpoint,
                        default_telemetry, find_loop)
from rtc.errors import RtcError

__all__ = ["main"]


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc ctl", description="Talk to a running control daemon (rtc run).",
        epilog="examples: rtc ctl status | rtc ctl set gain 0.4 | rtc ctl set gain_factors @g.npy | "
               "rtc ctl loop on | rtc ctl step 100 | rtc ctl swap engines/models/small_cnn_fp16.onnx | "
               "rtc ctl og on | rtc ctl gains optimise --frames 4096 --dry-run | rtc ctl predictor fit | "
               "rtc ctl shadow load engines/models/small_linear_unmod.npz | rtc ctl handover | "
               "rtc ctl telemetry --count 5 | rtc ctl keygen /etc/rtc/curve ops. "
               f"Environment: {ENDPOINT_ENV} / {TELEMETRY_ENV} replace the default endpoints; MILK_SHM_DIR is read "
               "only by --loop (to find the loop's announce file).")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--endpoint", default=None,
                       help=f"control endpoint (default ${ENDPOINT_ENV}, else {default_endpoint()})")
    where.add_argument("--loop", metavar="NAME", help="the running loop NAME of this MILK_SHM_DIR (its daemon "
                       "announces its endpoints), instead of --endpoint")
    p.add_argument("--wait", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for the loop to be up (announced with --loop, and answering)")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds to wait for the reply (default 10; swap: 120)")
    p.add_argument("--json", action="store_true", help="print the reply as JSON (raw values, epoch times)")
    p.add_argument("--curve-key", metavar="NAME.key_secret",
                   help="this client's CURVE key pair (needs --server-key; the daemon must list NAME.key)")
    p.add_argument("--server-key", metavar="SERVER.key", help="the daemon's CURVE public key file")
    sub = p.add_subparsers(dest="command", required=True)
    for name, text in (("status", "loop state, counters, latency"), ("stats", "per-stage timing statistics"),
                       ("params", "the parameters with types and limits"), ("trips", "the last safety trips"),
                       ("ping", "is the daemon answering?"),
                       ("reset-counters", "zero the per-mode limit-hit counters")):
        sub.add_parser(name, help=text)
    z = sub.add_parser("zero", help="modal command and loop channel to 0")
    z.add_argument("--tools", action="store_true", help="restart the operator's tools as the config starts them "
                   "too (optical gains 1, POL ring emptied, predictor fit forgotten): a freshly started daemon's "
                   "state")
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
    sw.add_argument("--warmup", type=int, help="warm-up runs before the switch (0 to 1000; default engine.warmup_runs)")
    og = sub.add_parser("og", help="optical-gain tracking by modal dithering: on, off, status")
    og.add_argument("action", choices=("on", "off", "status"))
    gn = sub.add_parser("gains", help="modal gains from the pseudo-open-loop telemetry (Gendron & Lena)")
    gn.add_argument("action", choices=("optimise",))
    gn.add_argument("--frames", type=int, help="last N frames of the POL ring (default: all it keeps)")
    gn.add_argument("--dry-run", action="store_true", help="print the table, change nothing")
    pr = sub.add_parser("predictor", help="predictive control: fit (off the frame thread), on, off, status")
    pr.add_argument("action", choices=("fit", "on", "off", "status"))
    pr.add_argument("--frames", type=int, help="fit: last N frames of the POL ring (default: all it keeps)")
    sh = sub.add_parser("shadow", help="a second engine on the same frames: load PATH, off, status")
    sh.add_argument("action", choices=("load", "off", "status"))
    sh.add_argument("path", nargs="?", help="load: the model (.onnx, .npz or an export folder)")
    sh.add_argument("--reference", help=".npz with reference 'x' and 'y' to check the shadow engine against")
    sh.add_argument("--atol", type=float, help="tolerance of the reference check, nm")
    sh.add_argument("--warmup", type=int, help="warm-up runs (0 to 1000; default engine.warmup_runs)")
    ho = sub.add_parser("handover", help="switch the loop's engine and the shadow, the integrator kept")
    ho.add_argument("--no-bumpless", action="store_true",
                    help="a plain switch (default: ramp the engines' mismatch out over handover.ramp_frames)")
    kg = sub.add_parser("keygen", help="write a CURVE key pair DIR/NAME.key (public) and DIR/NAME.key_secret")
    kg.add_argument("dir")
    kg.add_argument("name")
    te = sub.add_parser("telemetry", help="print telemetry snapshots from the PUB socket")
    te.add_argument("--telemetry-endpoint", default=None,
                    help=f"default ${TELEMETRY_ENV}, else {default_telemetry()} (or the --loop's)")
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


def _send(client: LoopClient, args: argparse.Namespace) -> dict:
    """Run the command through the client's method for it; returns the daemon's whole reply (printed)."""
    c = args.command
    if c == "get":
        client.get(args.name)
    elif c == "set":
        client.set(args.name, _parse_value(args.value))
    elif c == "loop":
        client.loop(args.state == "on")
    elif c == "step":
        client.step(args.n)
    elif c == "swap":
        path = str(Path(args.path).resolve()) if Path(args.path).exists() else args.path
        client.swap(path, reference=str(Path(args.reference).resolve()) if args.reference else None,
                    atol=args.atol, warmup=args.warmup)
    elif c == "og":
        client.og(args.action)
    elif c == "gains":
        client.gains_optimise(args.frames, dry_run=args.dry_run)
    elif c == "predictor":
        client.predictor(args.action, args.frames)
    elif c == "shadow":
        if args.action == "load" and not args.path:
            raise ValueError("shadow load: give the model PATH")
        path = args.path and (str(Path(args.path).resolve()) if Path(args.path).exists() else args.path)
        client.shadow(args.action, path, reference=str(Path(args.reference).resolve()) if args.reference else None,
                      atol=args.atol, warmup=args.warmup)
    elif c == "handover":
        client.handover(False if args.no_bumpless else None)
    elif c == "zero":
        client.zero(tools=args.tools)
    else:  # status, stats, params, trips, ping, reset-counters
        getattr(client, c.replace("-", "_"))()
    return client.last_reply


_TIME_KEYS = ("pong", "time_s", "t")  # epoch seconds in replies, shown as UTC ISO-8601


def _iso(t: float) -> str:
    """Epoch seconds as UTC ISO-8601 with milliseconds, e.g. 2026-05-09T08:40:01.123Z."""
    return datetime.datetime.fromtimestamp(t, datetime.timezone.utc).isoformat(timespec="milliseconds")[:-6] + "Z"


def _table(header: list[str], rows: list[list[str]]) -> str:
    """Left-aligned text columns, header underlined."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = "  ".join(f"{h:<{w}}" for h, w in zip(header, widths)).rstrip()
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(f"{c:<{w}}" for c, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(out)


def _num(v: object) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _params_table(params: list[dict]) -> str:
    rows = [[p["name"], p["kind"], "x".join(map(str, p["shape"])) or "-", _num(p["lo"]), _num(p["hi"]),
             p["unit"] or "-", p["doc"]] for p in params]
    return _table(["name", "type", "shape", "min", "max", "unit", "meaning"], rows)


def _stats_table(st: dict) -> str:
    units = {"rate_hz": ("rate", "Hz"), "window": ("window", "frames")}
    head = "  ".join(f"{units.get(k, (k,))[0]} {_num(v)}{' ' + units[k][1] if k in units else ''}"
                     for k, v in st.items() if k != "stages")
    keys = ("median_us", "p90_us", "p99_us", "p999_us", "max_us")
    rows = [[stage, *(f"{v[k]:.1f}" for k in keys)] for stage, v in st["stages"].items()]
    return head + "\n" + _table(["stage", "median (µs)", "p90 (µs)", "p99 (µs)", "p99.9 (µs)", "max (µs)"], rows)


def _trips_table(trips: list[dict]) -> str:
    if not trips:
        return "no safety trips since the daemon started"
    rows = [[_iso(t["time_s"]), str(t["frame"]), t["reason"]] for t in trips]
    return _table(["time (UTC)", "frame", "reason"], rows)


def _gains_table(rows: list[dict]) -> str:
    keys = ("old_gain", "new_gain", "expected_residual_nm", "expected_residual_old_nm", "old_factor", "new_factor")
    return _table(["mode", "old gain", "new gain", "expected residual (nm)", "now (nm)", "old factor", "new factor"],
                  [[str(r["mode"]), *(_num(r[k]) for k in keys)] for r in rows])


def _predictor_table(rows: list[dict]) -> str:
    keys = ("err_predictor_nm", "err_persistence_nm", "err_integrator_nm", "integrator_gain")
    return _table(["mode", "drives", "stable", "predictor (nm)", "persistence (nm)", "integrator (nm)", "at gain",
                   "why not"], [[str(r["mode"]), r["method"], "yes" if r["stable"] else "no",
                                 *(_num(r[k]) for k in keys), r["reason"]] for r in rows])


def _og_table(state: dict) -> str:
    last = state.get("last_window") or {}
    head = (f"tracking {'on' if state.get('tracking') else 'off'}  windows {state['windows']} (used "
            f"{state['windows_used']})  mean g {state['mean_gain']:.3f}"
            + (f"  held: {last['hold_reason']}" if last.get("hold_reason") else "")
            + (f"  OPEN RECOMMENDED: {state['open_reason']}" if state.get("recommend_open") else ""))
    rows = [[str(q["mode"]), _num(q["freq"]), _num(q["amplitude_nm"]), _num(q["g"]), _num(q["g_window"]),
             _num(q["snr"]), "yes" if q["accepted"] else "no", q["reason"]] for q in last.get("probes", [])]
    return head + ("\n" + _table(["mode", "freq (of rate)", "amplitude (nm)", "g", "g window", "snr", "used",
                                  "why not"], rows) if rows else "")


def _print_tools(reply: dict, command: str) -> bool:
    """The operator's tools' replies as tables; False when ``reply`` is not one of them."""
    if command == "gains":
        print(_gains_table(reply["table"]))
        print(f"expected residual {reply['expected_residual_nm']:.4g} nm rss (now "
              f"{reply['expected_residual_old_nm']:.4g} nm) on {reply['frames']} frames; "
              + ("dry run: nothing changed" if reply["dry_run"] else
                 f"gain_factors {'set' if reply['applied'] else 'queued for the next frame boundary'}"))
        return True
    if command == "predictor" and ("table" in reply or reply.get("predictor")):
        st = reply.get("predictor", reply)
        if st.get("summary"):
            print("  ".join(f"{k}={_num(v)}" for k, v in st["summary"].items()))
        if st.get("table"):
            print(_predictor_table(st["table"]))
        rest = {k: v for k, v in reply.items() if k not in ("table", "summary", "predictor")}
        rest.update({k: v for k, v in st.items() if k not in ("table", "summary")} if "predictor" in reply else {})
        print("  ".join(f"{k}={_num(v)}" for k, v in rest.items() if k != "ok"))
        return True
    if command == "og" and reply.get("og"):
        print(_og_table(reply["og"]))
        return True
    if command == "shadow" and reply.get("shadow"):
        sh = reply["shadow"]
        print("  ".join(f"{k}={_num(v)}" for k, v in sh.items() if not isinstance(v, list)))
        if isinstance(sh.get("rms_diff_nm"), list):
            print(_table(["mode", "rms difference (nm)", "correlation"],
                         [[str(i), _num(a), _num(b)] for i, (a, b) in enumerate(zip(sh["rms_diff_nm"],
                                                                                    sh["correlation"]))]))
        return True
    return False


def _print(reply: dict, as_json: bool, command: str = "") -> None:
    reply = _plain(reply)
    if as_json:
        print(json.dumps(reply, indent=1))
        return
    if _print_tools(reply, command):
        return
    if command == "params":
        print(_params_table(reply["params"]))
        return
    if command == "stats":
        print(_stats_table(reply["stats"]))
        return
    if command == "trips":
        print(_trips_table(reply["trips"]))
        return
    for k, v in reply.items():
        if k == "ok":
            continue
        if k in _TIME_KEYS and isinstance(v, (int, float)):
            v = _iso(v)
        if isinstance(v, dict):
            inner = "  ".join(f"{a}={b:.1f}" if isinstance(b, float) else f"{a}={b}" for a, b in v.items())
            print(f"{k:>18}: {inner}")
        else:
            print(f"{k:>18}: {v}")


def _telemetry(client: LoopClient, args: argparse.Namespace) -> int:
    # a telemetry endpoint beyond loopback is CURVE-protected like the control one: the same keys
    with client.subscribe("telemetry") as sub:
        for _ in range(args.count):
            try:
                t = sub.recv().data
            except ControlTimeout as exc:
                print(f"rtc ctl: {exc}", file=sys.stderr)
                return 1
            if args.json:
                print(json.dumps(_plain(t)))
            else:
                lat = t["latency_us"]
                print(f"[frame {t['frames']}] [{t['state']} loop {'ON' if t['loop'] else 'off'}] "
                      f"[f {t['rate_hz']:.1f} Hz] [lat p50 {lat['median_us']:.0f} p99 {lat['p99_us']:.0f} us] "
                      f"[missed {t['missed_frames']}] [|cmd| {float(np.linalg.norm(t['modecmd'])):.1f} nm]")
    return 0


def _curve(args: argparse.Namespace) -> dict | None:
    from rtc.daemon.control.auth import client_keys

    if bool(args.curve_key) != bool(args.server_key):
        raise ValueError("--curve-key and --server-key go together (this client's pair, the daemon's public key)")
    return client_keys(args.curve_key, args.server_key) if args.curve_key else None


def _keygen(args: argparse.Namespace) -> int:
    from rtc.daemon.control.auth import keygen

    try:
        public, secret = keygen(args.dir, args.name)
    except (OSError, ValueError) as exc:
        print(f"rtc ctl keygen: {exc}", file=sys.stderr)
        return 1
    print(f"public key {public} (give it to the daemon: control.curve_authorized_keys_dir, or as --server-key)")
    print(f"secret key {secret} (keep it private: control.curve_secret_key_file, or as --curve-key)")
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.command == "keygen":
        return _keygen(args)
    from rtc.daemon.process.config import endpoint_problem

    telemetry = getattr(args, "telemetry_endpoint", None)
    if args.wait < 0:
        print("rtc ctl: --wait must be >= 0 s", file=sys.stderr)
        return 2
    deadline = time.monotonic() + args.wait
    if args.loop:
        while True:
            try:
                args.endpoint, announced = find_loop(args.loop)
                break
            except RtcError as exc:
                if time.monotonic() >= deadline:
                    print(f"rtc ctl: {exc}", file=sys.stderr)
                    return 1
                time.sleep(0.2)
        telemetry = telemetry or announced
    args.endpoint = args.endpoint or default_endpoint()
    telemetry = telemetry if telemetry is not None else default_telemetry()
    for flag, ep in (("--endpoint", args.endpoint), ("--telemetry-endpoint", telemetry)):
        why = endpoint_problem(ep) if ep else ""
        if why:
            print(f"rtc ctl: {flag} {ep!r}: {why}", file=sys.stderr)
            return 2
    try:
        curve = _curve(args)
    except (RtcError, ValueError) as exc:
        print(f"rtc ctl: {exc}", file=sys.stderr)
        return 2
    timeout = {"timeout": args.timeout, "swap_timeout": args.timeout} if args.timeout is not None else {}
    try:
        client = LoopClient(args.endpoint, telemetry, curve=curve, **timeout)
    except ValueError as exc:
        print(f"rtc ctl: {exc}", file=sys.stderr)
        return 2
    with client:
        while args.wait and time.monotonic() < deadline:  # until the daemon answers
            try:
                client.ping()
                break
            except ControlTimeout:
                pass
        try:
            if args.command == "telemetry":
                return _telemetry(client, args)
            reply = _send(client, args)
        except CommandRefused as exc:
            print(f"rtc ctl: refused: {exc.error}", file=sys.stderr)
            return 1
        except (RtcError, OSError) as exc:  # no reply (ControlTimeout), a bad endpoint, a bad reply
            print(f"rtc ctl: {exc}", file=sys.stderr)
            return 1
        except ValueError as exc:  # a usage error found after parsing (shadow load without a path)
            print(f"rtc ctl: {exc}", file=sys.stderr)
            return 2
    _print(reply, args.json, args.command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
