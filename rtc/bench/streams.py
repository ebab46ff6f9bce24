"""``rtc bench streams``: post->wake latency of our ImageStreamIO streams against a plain posix_ipc baseline.

A writer (this process) and a reader (a ``spawn``-ed process) exchange 4x64x64 float32 frames at 1 kHz, 2 kHz
and free-running. Latency = reader's clock when it holds a consistent copy of frame ``k`` minus the writer's
clock just before it posts frame ``k`` (CLOCK_MONOTONIC in both: one system-wide clock). The baseline does the
same over one posix_ipc named semaphore and a posix_ipc shared-memory segment (copy in, release / acquire, copy
out, no consistency check). Cases: ``isio`` = ``reader.read(out=...)`` (seqlock copy + Frame);
``isio-wait`` = ``reader.wait()`` then an unchecked copy of the zero-copy view (the baseline's work).
Frames the reader skips are missed; our torn copies are the seqlock's retries.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import secrets
import shutil
import sys
import tempfile
import time
from typing import Any

import numpy as np

from rtc.bench.machine import describe

SHAPE = (4, 64, 64)
WARMUP = 200
RATES = (("1kHz", 1000.0), ("2kHz", 2000.0), ("free", 0.0))


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtc bench streams", description=__doc__.split("\n\n")[0],
                                epilog="environment: MILK_SHM_DIR (default here: a temporary dir in /dev/shm)")
    p.add_argument("--frames", type=int, default=20000, help="measured frames per case [20000]")
    p.add_argument("--json", metavar="PATH", help="write one JSON object per case to PATH")
    return p


# ---------------------------------------------------------------------- reader processes (spawned)
def _isio_reader(name: str, total: int, zero_copy: bool, ready, conn) -> None:  # noqa: ANN001
    from streams import StreamReader

    r = StreamReader(name)
    out = np.empty(r.shape, r.dtype)
    cnt, wake = np.zeros(total, np.int64), np.zeros(total, np.int64)
    n = 0
    ready.set()
    while n < total:
        try:
            if zero_copy:  # wake only, then an unchecked copy of the view: the baseline's work
                c = r.wait(timeout=2.0)
                np.copyto(out, r.array)
            else:
                c = r.read(timeout=2.0, out=out).cnt0
        except TimeoutError:
            break
        wake[n] = time.monotonic_ns()
        cnt[n] = c
        n += 1
        if c >= total:
            break
    conn.send((cnt[:n].tobytes(), wake[:n].tobytes(), r.torn_retries))
    r.close()


def _posix_reader(shm_name: str, sem_name: str, total: int, ready, conn) -> None:  # noqa: ANN001
    import mmap

    import posix_ipc

    shm = posix_ipc.SharedMemory(shm_name)
    sem = posix_ipc.Semaphore(sem_name)
    mm = mmap.mmap(shm.fd, shm.size)
    shm.close_fd()
    seq = np.frombuffer(mm, np.uint64, 1, 0)
    src = np.frombuffer(mm, np.float32, int(np.prod(SHAPE)), 8).reshape(SHAPE)
    out = np.empty(SHAPE, np.float32)
    cnt, wake = np.zeros(total, np.int64), np.zeros(total, np.int64)
    n, last = 0, 0
    ready.set()
    while n < total:
        try:
            sem.acquire(2.0)
        except posix_ipc.BusyError:
            break
        c = int(seq[0])
        if c == last:  # a post for a frame already taken (the counting semaphore queues every post)
            continue
        np.copyto(out, src)
        wake[n] = time.monotonic_ns()
        cnt[n] = last = c
        n += 1
        if c >= total:
            break
    conn.send((cnt[:n].tobytes(), wake[:n].tobytes(), 0))
    del seq, src
    mm.close()


# ---------------------------------------------------------------------- writers (this process)
def _pace(rate_hz: float):  # noqa: ANN202 - generator of sleeps
    period = 1.0 / rate_hz if rate_hz > 0 else 0.0
    t_next = time.monotonic()
    while True:
        if period:
            t_next += period
            dt = t_next - time.monotonic()
            if dt > 0:
                time.sleep(dt)
        yield


def _run_isio(rate_hz: float, total: int, ctx, zero_copy: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                               int]:  # noqa: ANN001
    from streams import Stream

    class _TimedStream(Stream):
        """Records CLOCK_MONOTONIC right before the semaphores are posted."""

        t_post: np.ndarray

        def post(self) -> None:
            self.t_post[self._md.cnt0] = time.monotonic_ns()
            super().post()

    name = f"bench_{os.getpid()}_{secrets.token_hex(3)}"
    s = _TimedStream.create(name, SHAPE, np.float32)
    s.t_post = np.zeros(total + 1, np.int64)
    ready, (rx, tx) = ctx.Event(), ctx.Pipe(duplex=False)
    p = ctx.Process(target=_isio_reader, args=(name, total, zero_copy, ready, tx))
    p.start()
    try:
        if not ready.wait(60):
            raise RuntimeError("isio reader did not start")
        time.sleep(0.2)
        frame = np.random.default_rng(0).standard_normal(SHAPE).astype(np.float32)
        pace = _pace(rate_hz)
        for _ in range(total):
            next(pace)
            s.write(frame)
        cnt, wake, torn = rx.recv()
    finally:
        p.join(30)
        s.unlink()
    return np.frombuffer(cnt, np.int64), np.frombuffer(wake, np.int64), s.t_post, torn


def _run_posix(rate_hz: float, total: int, ctx) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:  # noqa: ANN001
    import mmap

    import posix_ipc

    tag = f"/rtc_bench_{os.getpid()}_{secrets.token_hex(3)}"
    nbytes = 8 + int(np.prod(SHAPE)) * 4
    shm = posix_ipc.SharedMemory(tag + "_shm", posix_ipc.O_CREX, size=nbytes)
    sem = posix_ipc.Semaphore(tag + "_sem", posix_ipc.O_CREX, initial_value=0)
    mm = mmap.mmap(shm.fd, nbytes)
    shm.close_fd()
    seq = np.frombuffer(mm, np.uint64, 1, 0)
    dst = np.frombuffer(mm, np.float32, int(np.prod(SHAPE)), 8).reshape(SHAPE)
    t_post = np.zeros(total + 1, np.int64)
    ready, (rx, tx) = ctx.Event(), ctx.Pipe(duplex=False)
    p = ctx.Process(target=_posix_reader, args=(shm.name, sem.name, total, ready, tx))
    p.start()
    try:
        if not ready.wait(60):
            raise RuntimeError("posix_ipc reader did not start")
        time.sleep(0.2)
        frame = np.random.default_rng(0).standard_normal(SHAPE).astype(np.float32)
        pace = _pace(rate_hz)
        for k in range(1, total + 1):
            next(pace)
            np.copyto(dst, frame)
            seq[0] = k
            t_post[k] = time.monotonic_ns()
            sem.release()
        cnt, wake, torn = rx.recv()
    finally:
        p.join(30)
        del seq, dst
        mm.close()
        shm.unlink()
        sem.unlink()
    return np.frombuffer(cnt, np.int64), np.frombuffer(wake, np.int64), t_post, torn


# ---------------------------------------------------------------------- statistics and report
def _stats(case: str, impl: str, rate_hz: float, frames: int, cnt: np.ndarray, wake: np.ndarray,
           t_post: np.ndarray, torn: int) -> dict[str, Any]:
    keep = cnt > WARMUP
    lat_us = (wake[keep] - t_post[cnt[keep]]) / 1e3
    q = np.percentile(lat_us, [50, 99, 99.9]) if lat_us.size else [np.nan] * 3
    return {"case": case, "median_us": round(float(q[0]), 2), "p99_us": round(float(q[1]), 2),
            "p999_us": round(float(q[2]), 2), "max_us": round(float(lat_us.max()), 2) if lat_us.size else None,
            "missed_frames": int(frames - keep.sum()), "torn": int(torn), "frames": frames,
            "received": int(keep.sum()),
            "settings": {"impl": impl, "rate_hz": rate_hz or "free-running", "shape": list(SHAPE),
                         "dtype": "float32", "warmup_frames": WARMUP}}


def _machine() -> dict[str, Any]:
    from streams import CLOCK_ISIO_NAME, shm_dir

    return describe("posix_ipc") | {"shm_dir": str(shm_dir()), "clock": CLOCK_ISIO_NAME}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns 0 ok, 1 failure, 2 usage."""
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.frames < 1:
        print("rtc bench streams: --frames must be >= 1", file=sys.stderr)
        return 2
    tmp = None
    if not os.environ.get("MILK_SHM_DIR") and os.path.isdir("/dev/shm"):
        tmp = tempfile.mkdtemp(prefix="rtc_bench_", dir="/dev/shm")  # tmpfs: no page-cache writeback
        os.environ["MILK_SHM_DIR"] = tmp
    ctx = mp.get_context("spawn")
    total = args.frames + WARMUP
    machine = _machine()
    print("rtc bench streams: " + ", ".join(f"{k}={v}" for k, v in machine.items()))
    print(f"settings: {SHAPE} float32, {args.frames} frames per case after {WARMUP} warm-up, writer in this "
          "process, reader spawned; latency = reader holds the copy - writer about to post (CLOCK_MONOTONIC)")
    results = []
    cases = [(impl, label, rate) for label, rate in RATES for impl in ("isio", "isio-wait", "posix_ipc")]
    try:
        for i, (impl, label, rate) in enumerate(cases, 1):
            case = f"{impl} {label}"
            print(f"[{i}/{len(cases)}] {case} ...", end="", flush=True)
            t0 = time.monotonic()
            if impl == "posix_ipc":
                raw = _run_posix(rate, total, ctx)
            else:
                raw = _run_isio(rate, total, ctx, zero_copy=impl == "isio-wait")
            res = _stats(case, impl, rate, args.frames, *raw)
            res["settings"]["machine"] = machine
            results.append(res)
            print(f" {time.monotonic() - t0:.1f} s", flush=True)
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
            os.environ.pop("MILK_SHM_DIR", None)
    print(f"\n{'case':<16} {'frames':>7} {'missed':>7} {'torn':>5} {'median us':>10} {'p99 us':>9} "
          f"{'p99.9 us':>9} {'max us':>9}")
    for r in results:
        print(f"{r['case']:<16} {r['frames']:>7} {r['missed_frames']:>7} {r['torn']:>5} {r['median_us']:>10.1f} "
              f"{r['p99_us']:>9.1f} {r['p999_us']:>9.1f} {r['max_us']:>9.1f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
