"""``rtc bench record``: recorder throughput, drops and latency at 4x64x64 float32, 2 kHz, to tmpfs and to disk.

Where it sits: beside the recorder it measures. A spawned producer process writes frames on an absolute 2 kHz
schedule (as a camera would); this process records them with :class:`~rtc.record.recorder.Recorder` exactly as
``rtc record`` does, into a session on ``/dev/shm`` (tmpfs) and then on a directory of the root filesystem
(disk, through the page cache: a few seconds at 130 MB/s fit in it, so this measures the recorder, not the disk's
sustained rate; ``--seconds`` longer than RAM/130 MB/s measures the disk). Per case: frames produced, written,
dropped (queue full / missed by the reader), MB/s, the producer-write -> recorder-receive latency percentiles,
the ring's peak fill and the time to drain and close at stop. The first target's session is then replayed with
its recorded timing into a new stream, giving the replayer's schedule error (``replay-recorded`` case).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rtc.bench.machine import describe, header_lines

__all__ = ["main", "run_case"]


def _produce(name: str, shape: tuple, rate_hz: float, seconds: float, ready, go, result) -> None:
    """Producer process: create the stream, wait for the go, write on an absolute schedule, report lateness."""
    from rtc.record.clock import now_ns, sleep_until_ns
    from streams import Stream

    s = Stream.create(name, shape, np.float32)
    frames = np.random.default_rng(0).standard_normal((8, *shape)).astype(np.float32)
    ready.set()
    go.wait(60)  # the recorder is attached
    n = int(seconds * rate_hz)
    period = int(1e9 / rate_hz)
    late = np.zeros(n, np.int64)
    t0 = now_ns() + 10_000_000
    for k in range(n):
        deadline = t0 + k * period
        sleep_until_ns(deadline)
        s.write(frames[k % 8])
        late[k] = now_ns() - deadline
    result.put((n, float(np.median(late) / 1e3), float(np.percentile(late, 99) / 1e3)))
    time.sleep(0.5)  # keep the stream alive while the recorder drains
    s.unlink()


def _replay_case(session_dir: Path, name: str) -> dict:
    """Replay the recorded session with its recorded timing into a new stream; the schedule error achieved."""
    from rtc.record.replay import Replayer, Timing
    from rtc.record.session import Session
    from streams import Stream

    sess = Session(session_dir)
    r = Replayer(sess, {name: name + "r"}, Timing("recorded")).run()
    Stream.open(name + "r").unlink()
    d = r.to_dict()
    d.update(case="replay-recorded", frames_recorded=sess.entry(name).frames_written)
    return d


def run_case(target: str, directory: Path, *, rate_hz: float, seconds: float, shape: tuple, queue: int,
             rotate_mb: float, replay_check: bool = False) -> tuple[dict, dict | None]:
    """Record one producer run into ``directory``; return the case's results (and the replay case's)."""
    from rtc.record.recorder import Recorder, RecorderConfig
    from rtc.record.session import Session

    ctx = mp.get_context("spawn")
    name = f"benchrec{os.getpid()}"
    ready, go, q = ctx.Event(), ctx.Event(), ctx.Queue()
    proc = ctx.Process(target=_produce, args=(name, shape, rate_hz, seconds, ready, go, q), daemon=True)
    proc.start()
    try:
        if not ready.wait(30):
            raise RuntimeError("producer process did not start")
        out = directory / "session"
        rec = Recorder(RecorderConfig(streams=(name,), out=str(out), queue=queue, rotate_mb=rotate_mb))
        rec.start()
        go.set()
        n_produced, prod_p50, prod_p99 = q.get(timeout=seconds + 60)
        time.sleep(0.2)
        t_stop = time.monotonic()
        m = rec.stop("benchmark done")
        drain_s = time.monotonic() - t_stop
        e = m.streams[name]
        recs = Session(out).read(name, verify=False)
        lat = (recs["recv_ns"].astype(np.int64) - recs["writetime_ns"].astype(np.int64)) / 1e3
        span = (int(recs["recv_ns"][-1]) - int(recs["recv_ns"][0])) * 1e-9 if len(recs) > 1 else 0.0
        nbytes = sum(c.nbytes for c in e.chunks)
        stats = rec.statistics()[0]
        replay = _replay_case(out, name) if replay_check else None
        return {
            "case": f"record-{target}", "target": target, "dir": str(directory), "shape": list(shape),
            "dtype": "float32", "rate_hz": rate_hz, "seconds": seconds, "queue": queue, "rotate_mb": rotate_mb,
            "frames_produced": n_produced, "frames_written": e.frames_written,
            "drops_queue_full": e.drops_queue_full, "missed_by_reader": e.missed_by_reader,
            "drops_total": n_produced - e.frames_written, "chunks": len(e.chunks),
            "mb_per_s": nbytes / 1e6 / span if span else 0.0, "queue_peak": stats.queue_peak,
            "recv_latency_p50_us": float(np.median(lat)), "recv_latency_p99_us": float(np.percentile(lat, 99)),
            "recv_latency_max_us": float(lat.max()), "producer_late_p50_us": prod_p50,
            "producer_late_p99_us": prod_p99, "stop_drain_s": drain_s,
        }, replay
    finally:
        proc.join(5)
        if proc.is_alive():
            proc.terminate()


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtc bench record", description="Recorder throughput and drops at "
                                "4x64x64 float32, 2 kHz (about 130 MB/s), to tmpfs and to disk.",
                                epilog="environment: MILK_SHM_DIR (stream directory of the producer's stream)")
    p.add_argument("--json", metavar="PATH", help="write a list of result objects, one per case")
    p.add_argument("--seconds", type=float, default=3.0, help="recording length per case (3 s)")
    p.add_argument("--rate", type=float, default=2000.0, help="frame rate, Hz (2000)")
    p.add_argument("--shape", default="4x64x64", help="frame shape (4x64x64)")
    p.add_argument("--queue", type=int, default=512, help="recorder ring, frames (512)")
    p.add_argument("--rotate-mb", type=float, default=256.0, help="chunk size, MB (256)")
    p.add_argument("--targets", default="tmpfs,disk", help="tmpfs,disk (or one of them)")
    p.add_argument("--disk-dir", default="/var/tmp", help="directory on the disk filesystem (/var/tmp)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``rtc bench record``; 0 ok, 1 failure, 2 usage."""
    try:
        args = _build_parser().parse_args(argv)
        shape = tuple(int(v) for v in args.shape.split("x"))
    except SystemExit as exc:
        return int(exc.code or 0)
    except ValueError:
        print(f"rtc bench record: --shape {args.shape!r}: give e.g. 4x64x64", file=sys.stderr)
        return 2
    import streams

    roots = {"tmpfs": "/dev/shm", "disk": args.disk_dir}
    targets = [t for t in args.targets.split(",") if t]
    if any(t not in roots for t in targets):
        print(f"rtc bench record: --targets {args.targets!r}: choose from tmpfs, disk", file=sys.stderr)
        return 2
    mb_s = np.prod(shape) * 4 * args.rate / 1e6
    machine = describe()
    print("rtc bench record:\n" + "\n".join(header_lines(machine)) + f"\nclock {streams.CLOCK_ISIO_NAME}")
    print(f"  frames {args.shape} float32 at {args.rate:g} Hz = {mb_s:.1f} MB/s, {args.seconds:g} s per case, "
          f"queue {args.queue}, chunks {args.rotate_mb:g} MB")
    results = []
    for t in targets:
        d = Path(tempfile.mkdtemp(prefix="rtc-bench-record-", dir=roots[t]))
        try:
            case, replay = run_case(t, d, rate_hz=args.rate, seconds=args.seconds, shape=shape, queue=args.queue,
                                    rotate_mb=args.rotate_mb, replay_check=(t == targets[0]))
            results.append(case)
        except (OSError, RuntimeError) as exc:
            print(f"  {t}: failed: {exc}", file=sys.stderr)
            return 1
        finally:
            shutil.rmtree(d, ignore_errors=True)
        r = results[-1]
        print(f"  [{t:<5} {r['dir']}] produced {r['frames_produced']} written {r['frames_written']} "
              f"drops {r['drops_total']} (queue {r['drops_queue_full']}, missed {r['missed_by_reader']}) "
              f"{r['mb_per_s']:.1f} MB/s, recv latency p50 {r['recv_latency_p50_us']:.0f} "
              f"p99 {r['recv_latency_p99_us']:.0f} max {r['recv_latency_max_us']:.0f} µs, "
              f"queue peak {r['queue_peak']}/{args.queue}, stop drain {r['stop_drain_s'] * 1e3:.0f} ms")
        if replay is not None:
            replay["target"] = t
            results.append(replay)
            print(f"  [replay {t}] {replay['frames']} frames with the recorded timing: error vs schedule "
                  f"median {replay['error_median_us']:.1f} p99 {replay['error_p99_us']:.1f} "
                  f"max {replay['error_max_us']:.1f} µs")
    if args.json:
        Path(args.json).write_text(json.dumps([r | {"machine": machine} for r in results], indent=1) + "\n")
    return 0
