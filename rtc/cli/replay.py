"""``rtc replay DIR``: write a recorded session back into streams; ``--check STREAM`` makes it a HIL regression.

Where it sits: the command-line face of :mod:`rtc.record.replay` and :mod:`rtc.record.check`. A regression run
starts the daemon on the replayed input stream first, then::

    rtc replay SESSION --stream camwfs --check aol0_modeval --report report.json

replays ``camwfs`` in lockstep with the daemon's ``aol0_modeval`` and compares every output with the recorded
one (bit-exact by default; ``--tolerance``/``--rtol`` for FP16 engines). Exit status 0 = PASS (or a plain
replay), 1 = FAIL or error, 2 = usage.

Environment: ``MILK_SHM_DIR`` (stream directory, then ``/milk/shm``, then ``/tmp``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

__all__ = ["main"]


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc replay",
        description="Replay a recorded session into streams with the recorded timing, a fixed rate, in lockstep "
                    "with a daemon's output, or as fast as possible; optionally check the daemon's outputs "
                    "against the recording (HIL regression).",
        epilog="environment: MILK_SHM_DIR (stream directory; default /milk/shm, then /tmp)",
    )
    p.add_argument("dir", metavar="DIR", help="session directory (from 'rtc record')")
    p.add_argument("--stream", action="append", metavar="NAME[:NEWNAME]",
                   help="recorded stream to replay, optionally under a new name (repeat); default: every "
                        "recorded stream, or only the first recorded one with --check/--lockstep-on")
    p.add_argument("--timing", default=None, metavar="MODE",
                   help="recorded | rate:HZ | lockstep | fast (default: lockstep with --check, else recorded)")
    p.add_argument("--loop", nargs="?", type=int, const=0, default=1, metavar="N",
                   help="replay N times; --loop alone repeats until Ctrl-C")
    p.add_argument("--lockstep-on", metavar="STREAM", help="daemon output to wait on (default: the --check stream)")
    p.add_argument("--lockstep-timeout", type=float, default=2.0, metavar="S", help="wait per output (2 s)")
    p.add_argument("--check", metavar="STREAM", help="compare this daemon output with its recording")
    p.add_argument("--check-against", metavar="NAME", help="recorded stream to compare with (default: same name)")
    p.add_argument("--tolerance", type=float, default=0.0, metavar="X",
                   help="absolute tolerance in stream units (0 = bit-exact, for deterministic CPU engines)")
    p.add_argument("--rtol", type=float, default=0.0, metavar="R",
                   help="tolerance relative to the recorded output rms (FP16 engines: e.g. 1e-2)")
    p.add_argument("--report", metavar="PATH.json", help="write the check report (and replay timing) as JSON")
    p.add_argument("--fresh-atime", action="store_true", help="stamp atime now instead of the recorded one")
    p.add_argument("--replace", action="store_true",
                   help="re-create an output stream that exists with another shape/dtype (default: refuse)")
    p.add_argument("--no-preload", action="store_true",
                   help="replay from memory-mapped chunks instead of reading the session into memory first "
                        "(default: preload up to 2 GiB)")
    p.add_argument("--skip-damaged", action="store_true", help="skip damaged chunks instead of failing")
    p.add_argument("--json", metavar="PATH", help="write the replay result (timing errors) as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``rtc replay``; 0 ok/PASS, 1 failure/FAIL, 2 usage."""
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.loop < 0:
        print("rtc replay: --loop N needs N >= 0", file=sys.stderr)
        return 2
    from rtc.record.check import compare_outputs
    from rtc.record.errors import RecordError
    from rtc.record.replay import (
        OutputCapture,
        Replayer,
        parse_stream_map,
        parse_timing,
    )
    from rtc.record.session import Session
    from streams import StreamError

    out_name = args.lockstep_on or args.check
    try:
        session = Session(args.dir)
        specs = args.stream or ([session.stream_names[0]] if out_name else None)
        mapping = parse_stream_map(specs, session)
        timing = parse_timing(args.timing or ("lockstep" if args.check else "recorded"))
        if args.check:
            recorded_name = args.check_against or args.check
            session.entry(recorded_name)
        on_error = "skip" if args.skip_damaged else "raise"
        n_frames = sum(session.entry(n).frames_written for n in mapping)
        capture = None
        if out_name:
            capture = OutputCapture(out_name, capacity=n_frames * max(args.loop, 1) + 16)
        replayer = Replayer(session, mapping, timing, loops=args.loop,
                            lockstep=capture if timing.kind == "lockstep" else None,
                            lockstep_timeout_s=args.lockstep_timeout, fresh_atime=args.fresh_atime,
                            on_error=on_error, replace=args.replace,
                            preload=False if args.no_preload else "auto", progress=_progress)
    except (RecordError, StreamError, TimeoutError) as exc:
        print(f"rtc replay: {exc}", file=sys.stderr)
        return 1
    signal.signal(signal.SIGINT, lambda *_: replayer.stop())
    if capture is not None and timing.kind != "lockstep":
        capture.start()
    try:
        result = replayer.run()
    except (RecordError, StreamError) as exc:
        print(f"\nrtc replay: {exc}", file=sys.stderr)
        return 1
    finally:
        if capture is not None:
            capture.stop(settle_s=0.0 if timing.kind == "lockstep" else 0.3)
    print(file=sys.stderr)
    print(result.text())
    if args.json:
        Path(args.json).write_text(json.dumps([result.to_dict()], indent=1) + "\n")
    if not args.check:
        return 0
    rec = session.read(recorded_name, on_error=on_error)
    data, _, cap_trig = capture.frames()
    link = result.link[mapping[next(iter(mapping))]]  # the trigger stream is the first replayed one
    report = compare_outputs(args.check, rec["data"], rec["trigger_cnt0"], data, cap_trig, link,
                             tolerance=args.tolerance, rtol=args.rtol,
                             allow_missing=timing.kind not in ("lockstep",))
    print(report.text())
    if args.report:
        d = report.to_dict()
        d["session"] = str(args.dir)
        d["replay"] = result.to_dict()
        Path(args.report).write_text(json.dumps(d, indent=1) + "\n")
    return 0 if report.passed else 1


def _progress(done: int, total: int) -> None:
    text = f"\rreplayed {done}/{total or '∞'} frames"
    print(text, end="", file=sys.stderr, flush=True)
