"""``rtc record STREAM... --out DIR`` records streams; ``rtc record info DIR`` summarises a session;
``rtc record import-xrif FILE... --out DIR`` converts MagAO-X streamwriter archives (needs ``fixr``).

Where it sits: the command-line face of :mod:`rtc.record.recorder` (a process of its own beside the daemon) and
of :mod:`rtc.record.session`. Stop a recording with Ctrl-C or SIGTERM (the rings are drained and the manifest is
marked complete), or give ``--frames`` / ``--duration``.

Environment: ``MILK_SHM_DIR`` (stream directory, then ``/milk/shm``, then ``/tmp``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time

from conftree import ConfigError, from_dict

__all__ = ["main", "info_main", "import_main"]

_EPILOG = "environment: MILK_SHM_DIR (stream directory; default /milk/shm, then /tmp)"


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc record",
        description="Record streams (every frame with cnt0, atime, writetime, trigger) into a session directory "
                    "of npy chunks and a manifest. 'rtc record info DIR' summarises a session.",
        epilog=_EPILOG,
    )
    p.add_argument("streams", nargs="+", metavar="STREAM", help="stream names to record (the first one drives "
                   "--frames); e.g. camwfs aol0_modeval dm00disp01 dm00disp aol0_timing")
    p.add_argument("--out", required=True, metavar="DIR", help="session directory (new or empty)")
    p.add_argument("--rotate-mb", type=float, default=1024.0, metavar="N", help="new chunk every N MB (1024)")
    p.add_argument("--rotate-s", type=float, default=0.0, metavar="S", help="new chunk every S seconds (off)")
    p.add_argument("--queue", type=int, default=512, metavar="N", help="ring size per stream, frames (512)")
    stop = p.add_mutually_exclusive_group()
    stop.add_argument("--frames", type=int, default=0, metavar="N", help="stop after N frames of the first stream")
    stop.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S seconds")
    p.add_argument("--open-timeout", type=float, default=10.0, metavar="S",
                   help="wait this long for each stream to appear (10 s)")
    p.add_argument("--events", default="", metavar="ENDPOINT",
                   help="daemon telemetry PUB endpoint to copy 'param'/'event' messages from into events.jsonl")
    p.add_argument("--events-topics", default="param,event", metavar="T1,T2", help="topic prefixes (param,event)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def _build_info_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtc record info", description="Summarise a recorded session: streams, "
                                "frames, drops, rates, time span, cnt0 gaps, damaged chunks.", epilog=_EPILOG)
    p.add_argument("dir", metavar="DIR", help="session directory")
    p.add_argument("--verify", action="store_true", help="check every chunk's CRC-32 (reads all data)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    return p


def _progress_line(stats: list, elapsed: float, last: dict) -> str:
    parts = []
    for st in stats:
        prev_n, prev_b, prev_t = last.get(st.name, (0, 0, 0.0))
        dt = max(elapsed - prev_t, 1e-9)
        hz = (st.frames_written - prev_n) / dt
        mbs = (st.bytes_written - prev_b) / dt / 1e6
        last[st.name] = (st.frames_written, st.bytes_written, elapsed)
        parts.append(f"[{st.name} cnt {st.frames_written} f {hz:.0f} Hz {mbs:.1f} MB/s "
                     f"drops {st.drops_queue_full + st.missed_by_reader} peak-q {st.queue_peak}]")
    return f"{elapsed:7.1f} s " + " ".join(parts)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``rtc record``; 0 ok, 1 failure, 2 usage."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "info":
        return info_main(argv[1:])
    if argv and argv[0] == "import-xrif":
        return import_main(argv[1:])
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    from rtc.record.errors import RecordError
    from rtc.record.recorder import Recorder, RecorderConfig

    try:
        cfg = from_dict(RecorderConfig, {
            "streams": args.streams, "out": args.out, "queue": args.queue, "rotate_mb": args.rotate_mb,
            "rotate_s": args.rotate_s, "frames": args.frames, "duration_s": args.duration,
            "open_timeout_s": args.open_timeout, "events_endpoint": args.events,
            "events_topics": [t for t in args.events_topics.split(",") if t],
        })
    except ConfigError as exc:
        print(f"rtc record: {exc}", file=sys.stderr)
        return 2
    from streams import StreamError

    try:
        rec = Recorder(cfg)
    except (RecordError, StreamError, TimeoutError) as exc:
        print(f"rtc record: {exc}", file=sys.stderr)
        return 1
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: rec.request_stop("signal"))
    rec.start()
    print(f"rtc record: recording {', '.join(cfg.streams)} into {cfg.out} (Ctrl-C stops)", file=sys.stderr)
    last: dict = {}
    tty = sys.stderr.isatty()
    while not rec.wait(timeout=1.0):
        if not args.quiet:
            line = _progress_line(rec.statistics(), time.monotonic() - rec.t_start, last)
            print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)
    manifest = rec.stop()
    if tty and not args.quiet:
        print(file=sys.stderr)
    for name, e in manifest.streams.items():
        print(f"{name}: {e.frames_written} frames in {len(e.chunks)} chunk(s), drops {e.drops} "
              f"(queue full {e.drops_queue_full}, missed {e.missed_by_reader})")
    print(f"stopped: {manifest.stop_reason}")
    return 0 if manifest.complete else 1


def info_main(argv: list[str]) -> int:
    """``rtc record info DIR``: print the session summary; 1 if a chunk is damaged or the session incomplete."""
    try:
        args = _build_info_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    from rtc.record.errors import RecordError
    from rtc.record.session import Session

    try:
        session = Session(args.dir)
        summaries = [session.summary(n, verify=args.verify) for n in session.stream_names]
        n_events = len(session.events())
    except RecordError as exc:
        print(f"rtc record info: {exc}", file=sys.stderr)
        return 1
    m = session.manifest
    bad = any(s.bad_chunks for s in summaries)
    if args.json:
        print(json.dumps({"dir": str(args.dir), "complete": m.complete, "created_utc": m.created_utc,
                          "stopped_utc": m.stopped_utc, "stop_reason": m.stop_reason, "events": n_events,
                          "streams": [s.to_dict() for s in summaries]}, indent=1))
        return 1 if bad else 0
    print(f"session {args.dir}  created {m.created_utc}  stopped {m.stopped_utc or '-'}  "
          f"({'complete' if m.complete else 'INCOMPLETE: recorder did not stop cleanly'}; {m.stop_reason})")
    print(f"{'stream':<16} {'shape':<14} {'dtype':<5} {'frames':>8} {'drops':>6} {'gaps':>5} {'gap-fr':>6} "
          f"{'rate Hz':>9} {'span s':>8} {'chunks':>6} {'MB':>9}")
    for s in summaries:
        shape = "x".join(map(str, s.shape))
        print(f"{s.name:<16} {shape:<14} {s.dtype:<5} {s.frames:>8} {s.drops:>6} {s.cnt0_gaps:>5} "
              f"{s.cnt0_gap_frames:>6} {s.rate_hz:>9.1f} {s.span_s:>8.3f} {s.chunks:>6} {s.nbytes / 1e6:>9.2f}")
        for b in s.bad_chunks:
            print(f"  DAMAGED chunk {b}")
    print(f"events: {n_events} (events.jsonl)")
    for e in session.errors:
        print(f"error: {e}", file=sys.stderr)
    return 1 if bad else 0


def _build_import_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtc record import-xrif", description="Convert MagAO-X streamwriter xrif "
                                "archives of one stream into a session (needs the optional package fixr).")
    p.add_argument("files", nargs="+", metavar="FILE", help=".xrif files of one stream")
    p.add_argument("--out", required=True, metavar="DIR", help="session directory (new or empty)")
    p.add_argument("--name", help="stream name in the session (default: the file-name prefix)")
    return p


def import_main(argv: list[str]) -> int:
    """``rtc record import-xrif FILE... --out DIR``; 0 ok, 1 failure, 2 usage."""
    try:
        args = _build_import_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    from rtc.record.errors import RecordError
    from rtc.record.xrif import import_xrif

    try:
        m = import_xrif(args.files, args.out, args.name)
    except RecordError as exc:
        print(f"rtc record import-xrif: {exc}", file=sys.stderr)
        return 1
    for name, e in m.streams.items():
        print(f"{name}: {e.frames_written} frames {'x'.join(map(str, e.shape))} {e.dtype} in {len(e.chunks)} "
              f"chunk(s), {e.missed_by_reader} missing in cnt0 -> {args.out}")
    return 0
