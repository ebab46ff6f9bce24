"""``rtc bench loop``: end-to-end latency of the daemon, WFS frame post -> DM command post, per stage.

Where it sits: measures :class:`rtc.daemon.loop.RtcLoop` exactly as ``rtc run`` drives it (control/telemetry thread
running, real-time settings applied where permitted) on the **shipped** loop configs (``rtc/configs/small_cnn.toml``,
``small_linear.toml``: their engines, M2C, gains, limits and safety interlocks, all on), changed only where a
benchmark must (:func:`bench_overrides`: private stream names and sockets, loop closed at start, the CPU and
scheduler settings asked for). A synthetic camera process (``spawn``) on its own CPU posts the engine's
flat-wavefront reference frames with photon noise at a fixed cadence, so the loop runs closed with its modes
at noise level.

Per case: latency = DM ``writetime`` - camera frame ``writetime`` (the loop's ``total`` stage); overhead = every
microsecond of the frame's period that is not inference: total - inference, plus the secondary writes after
the DM post (loop channel, modeval, modecmd, timing stream; measured from the DM post to the end of the step).
Frame accounting: posted = warm-up + seen + missed + errors + unread (unread: posted after the loop stopped;
0 when the loop consumed the last frame), every term reported.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import queue
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rtc.bench.machine import describe, header_lines
from rtc.bench.peer_args import add_peer_arguments
from rtc.bench.synthetic import paced
from rtc.paths import CONFIGS_DIR
from streams import CLOCK_ISIO

__all__ = ["main", "run_case", "run_in_process", "bench_overrides", "SHIPPED"]

SHIPPED = {"cnn": CONFIGS_DIR / "small_cnn.toml", "linear": CONFIGS_DIR / "small_linear.toml"}
_clock_ns = time.clock_gettime_ns


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc bench loop", description="End-to-end WFS frame -> DM command latency of the control daemon, "
        "on the shipped loop configs (rtc/configs/small_cnn.toml, small_linear.toml) with safety on.",
        epilog="environment: MILK_SHM_DIR is replaced by a private temporary directory for the benchmark.")
    p.add_argument("--frames", type=int, default=100_000, help="measured frames per case (default 100000)")
    p.add_argument("--warmup", type=int, default=1000, help="frames posted before the measurement of each case")
    p.add_argument("--rates", default="1000,2000", help="camera cadences, Hz (default 1000,2000)")
    p.add_argument("--engines", default="cnn,linear",
                   help="shipped configs to run: cnn (small_cnn.toml), linear (small_linear.toml)")
    p.add_argument("--model", help="CNN ONNX file or export directory instead of small_cnn.toml's engine.path")
    p.add_argument("--json", type=Path, help="write the results (one object per case) to this file")
    p.add_argument("--png", type=Path, help="histogram PNG (default: next to --json, else out/bench_loop.png)")
    p.add_argument("--loop-cpu", type=int, default=None, help="CPU for the loop thread (default: the last)")
    p.add_argument("--writer-cpu", type=int, default=None, help="CPU for the camera writer (default: the first)")
    p.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority for the loop (default 0: off)")
    p.add_argument("--spin-us", type=float, default=0.0,
                   help="input.spin_us of the loop: block, then poll cnt0 this long before each frame (default 0)")
    p.add_argument("--writer-spin-us", type=float, default=250.0,
                   help="the camera process sleeps until this long before each frame, then spins (default 250)")
    p.add_argument("--writer-fifo", type=int, default=None,
                   help="SCHED_FIFO priority of the camera process (default: --fifo's; only when on its own CPU)")
    p.add_argument("--hotpaths", default="",
                   help="frame implementations to compare, comma-separated: reference,trimmed,folded (default: the "
                        "shipped configs' realtime.hotpath); e.g. reference,trimmed = previous path as the baseline")
    p.add_argument("--wait-modes", default="",
                   help="wait modes to compare, comma-separated: semaphore (spin 0), spin (--spin-us, or 100 µs "
                        "when --spin-us is 0), poll (spin = the period: never block); default: --spin-us alone")
    p.add_argument("--repeats", type=int, default=1,
                   help="run the whole set of cases this many times, interleaved (A B A B), default 1")
    p.add_argument("--in-process", action="store_true",
                   help="also run each engine with the camera in the loop's thread (no wake-up: the CPU-cost floor)")
    p.add_argument("--telemetry-hz", type=float, default=5.0, help="telemetry PUB rate of the daemon (default 5)")
    p.add_argument("--probe-s", type=float, default=10.0,
                   help="seconds of the machine baseline probes on the loop CPU before the cases (0: skip; default 10)")
    add_peer_arguments(p)
    return p


def bench_overrides(workdir: Path, tag: str, frames: int, spin_us: float, telemetry_hz: float,
                    loop_cpu: int | None, fifo: int, model: str | None = None, hotpath: str = "") -> dict:
    """What the benchmark changes in a shipped config: names, sockets, loop on at start, CPU and scheduler
    (and the frame implementation, ``hotpath``, when one is asked for)."""
    over = {
        "name": "bench", "input": {"stream": "bcam", "spin_us": spin_us}, "dm": {"prefix": "bdm"},
        "controller": {"loop_on_at_start": True},
        "control": {"endpoint": f"ipc://{workdir}/ctl_{tag}", "telemetry_endpoint": f"ipc://{workdir}/tel_{tag}",
                    "telemetry_hz": telemetry_hz, "stats_ring": frames},
        "realtime": {"cpus": [] if loop_cpu is None else [loop_cpu], "sched_fifo_priority": fifo},
    }
    if hotpath:
        over["realtime"]["hotpath"] = hotpath
    if model:
        over["engine"] = {"path": str(Path(model).resolve())}
    return over


WAIT_MODES = ("semaphore", "spin", "poll")
DEFAULT_SPIN_US = 100.0
"""The spin of the "spin" wait mode when --spin-us is 0."""


def wait_mode_of(spin_us: float, rate_hz: float) -> str:
    """The waiter's mode for ``input.spin_us`` at this cadence (rtc/daemon/waiter.py)."""
    if spin_us <= 0:
        return "semaphore"
    if rate_hz > 0 and spin_us * 1e-6 * rate_hz >= 1.0:
        return "poll"
    return f"spin{spin_us:g}"


def spin_for(mode: str, rate_hz: float, spin_us: float) -> float:
    """``input.spin_us`` that gives wait mode ``mode`` (:data:`WAIT_MODES`) at this cadence."""
    if mode == "semaphore":
        return 0.0
    if mode == "poll":
        return 1e6 / rate_hz
    return spin_us if spin_us > 0 else DEFAULT_SPIN_US


def _camera_writer(shm_dir: str, name: str, frames: list, rate_hz: float, n_frames: int, cpu: int | None,
                   fifo: int, ready, start, result, spin_us: float = 250.0) -> None:
    """Child process: create the camera stream and post ``n_frames`` on an absolute schedule."""
    os.environ["MILK_SHM_DIR"] = shm_dir
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError:
            pass
        if fifo:  # only when pinned apart from the loop: a spinning FIFO writer must not share its CPU
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
            except OSError:
                pass
    from rtc.daemon.rtsettings import set_timer_slack
    from streams import Stream

    set_timer_slack(1)  # its sleeps end on time (a normal thread's may end 50 µs late)
    s = Stream.create(name, frames[0].shape, np.float32)
    ready.set()
    start.wait(60)
    late = 0
    n = len(frames)
    for k, is_late in paced(n_frames, rate_hz, spin_us):
        late += is_late
        s.write(frames[k % n])
    result.put({"late_posts": late, "posted": n_frames})
    time.sleep(0.5)
    s.close()


class _Accounting:
    """Called at every frame boundary: warm-up cut, secondary-write times, frame accounting, stop condition."""

    def __init__(self, loop, warmup: int, frames: int, posted: int, progress: str = "") -> None:
        self.loop, self.warmup, self.posted, self.progress = loop, warmup, posted, progress
        self.secondary = np.zeros(frames + 16, np.int64)
        self.n = 0
        self.measuring = warmup == 0
        self.warm_cnt0 = 0  # frames 1..warm_cnt0 belong to the warm-up
        self.missed0 = self.errors0 = self.trips0 = 0
        self._frames = 0
        self._step = max(1, frames // 10)
        self.writer_done = False
        self.missed_end = self.last_read = 0

    def __call__(self) -> None:
        t_end = _clock_ns(CLOCK_ISIO)
        lp = self.loop
        t = lp.timer
        new = t.frames != self._frames
        self._frames = t.frames
        if new and self.measuring and self.n < self.secondary.size:
            self.secondary[self.n] = t_end - lp.streams["dm"].times()[1]  # DM post -> end of this step
            self.n += 1
        if not self.measuring and lp.last_cnt0 >= self.warmup:
            self.measuring = True
            self.warm_cnt0 = lp.last_cnt0
            self.missed0, self.errors0, self.trips0 = lp.reader.missed_frames, lp.errors, lp.safety.trip_count
            t.reset()
            self._frames = 0
            return
        if self.measuring and new and self.progress and t.frames % self._step == 0:
            print(f"  {self.progress}: {t.frames} frames", file=sys.stderr, flush=True)
        if lp.last_cnt0 >= self.posted or (t.timeouts and (self.measuring or self.writer_done)):
            lp.stop_requested = True

    def finish(self) -> None:
        """Take the reader's counters (before the loop shuts down and closes it)."""
        r = self.loop.reader
        self.missed_end, self.last_read = r.missed_frames, r.last_cnt0

    def row(self, case: str, rate_hz: float, engine_name: str, cfg, overrides: dict, late: int) -> dict:
        """The result row of a finished case (µs), from the loop's own stage ring and this accounting."""
        lp = self.loop
        t = lp.timer
        seen = int(t.frames)
        missed = int(self.missed_end - self.missed0)
        errors = int(lp.errors - self.errors0)
        unread = int(self.posted - max(self.last_read, self.warm_cnt0))
        tot, inf = t.window("total"), t.window("inference")
        k = min(tot.size, self.n)
        to_post = tot - inf
        overhead = to_post[:k] + self.secondary[:k]
        st = t.statistics()

        def q(v: np.ndarray, p: float) -> float:
            return float(np.percentile(v, p) / 1e3) if v.size else 0.0

        row = {
            "case": case, "rate_hz": rate_hz, "engine": engine_name, "config": str(SHIPPED[engine_name]),
            "overrides": overrides, "safety": bool(cfg.safety.enabled), "spin_us": cfg.input.spin_us,
            "posted": int(self.posted), "warmup_frames": int(self.warm_cnt0), "frames": seen,
            "missed_frames": missed, "errors": errors, "unread": unread,
            "accounted": self.warm_cnt0 + seen + missed + errors + unread == self.posted,
            "trips": int(lp.safety.trip_count - self.trips0), "last_trip": lp.last_trip,
            "median_us": st.stages["total"].median_us, "p99_us": st.stages["total"].p99_us,
            "p999_us": st.stages["total"].p999_us, "max_us": st.stages["total"].max_us,
            "inference_median_us": st.stages["inference"].median_us,
            "overhead_median_us": q(overhead, 50), "overhead_p99_us": q(overhead, 99),
            "overhead_to_post_median_us": q(to_post, 50),
            "secondary_median_us": q(self.secondary[:k], 50), "secondary_p99_us": q(self.secondary[:k], 99),
            "stages": {name: v.as_dict() for name, v in st.stages.items()},
            "writer_late_posts": late, "provider": getattr(lp.engine, "provider", "?"),
            "model": str(cfg.engine.path), "hotpath": lp.hotpath,
            "wait_mode": wait_mode_of(cfg.input.spin_us, rate_hz),
        }
        row["_total_us"] = tot / 1e3
        return row


def _load(engine_name: str, overrides: dict):
    from rtc.daemon.config import load_loop_config
    from rtc.daemon.loop import RtcLoop

    cfg = load_loop_config(SHIPPED[engine_name], overrides)
    return cfg, RtcLoop(cfg)


def _frames_for(loop) -> list:
    from rtc.bench.synthetic import reference_frames

    return reference_frames(loop.pre.params.reference, 32, flux=2e4, seed=0)


def run_in_process(engine_name: str, frames: int, warmup: int, workdir: Path, model: str | None = None,
                   hotpath: str = "") -> dict:
    """Camera and loop in one thread (write a frame, step): the daemon's CPU cost without any wake-up.

    The same loop, streams and stages as :func:`run_case`; ``wake`` is then only the reader's copy (and the
    rest of the camera's write), so overhead here is the floor the cross-process cases start from.
    """
    from rtc.daemon.rtsettings import gc_off, gc_on
    from streams import Stream

    try:  # never busy at SCHED_FIFO (left by an earlier case): the kernel would throttle it 50 ms a second
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    tag = f"{engine_name}_inproc_{hotpath or 'cfg'}"
    os.environ["MILK_SHM_DIR"] = str(_shm(workdir, tag))
    over = bench_overrides(workdir, tag, frames, 0.0, 5.0, None, 0, model, hotpath)
    cfg, loop = _load(engine_name, over)
    images = _frames_for(loop)
    cam = Stream.create("bcam", images[0].shape, np.float32)
    acc = _Accounting(loop, warmup, frames, warmup + frames)
    try:
        loop.open_streams()
        loop.controller.loop_on()
        gc_off()
        for k in range(warmup + frames):
            cam.write(images[k & 31])
            loop.step()
            acc()
        acc.finish()
        return acc.row(f"{engine_name}@in-process/{loop.hotpath}", 0.0, engine_name, cfg, over, 0)
    finally:
        gc_on()
        loop.shutdown()
        cam.close()


def _shm(workdir: Path, tag: str) -> Path:
    """A fresh stream folder for one case (a repeated case gets its own: ``_2``, ``_3``, ...)."""
    shm, n = workdir / f"shm_{tag}", 1
    while shm.exists():
        n += 1
        shm = workdir / f"shm_{tag}_{n}"
    shm.mkdir()
    return shm


def run_case(rate_hz: float, engine_name: str, frames: int, warmup: int, loop_cpu: int | None,
             writer_cpu: int | None, fifo: int, workdir: Path, spin_us: float = 0.0, telemetry_hz: float = 5.0,
             writer_spin_us: float = 250.0, writer_fifo: int | None = None, model: str | None = None,
             tag: str | None = None, label: str = "", hotpath: str = "") -> dict:
    """Run one case (shipped config ``SHIPPED[engine_name]``) and return its result row (µs); the row also keeps
    the per-frame ``_total_us``, ``_modal_us`` (camera post -> modes out of the engine) and ``_dm_us``."""
    from rtc.daemon.rtsettings import apply_realtime, gc_on
    from rtc.daemon.server import ControlServer

    tag = tag or f"{engine_name}_{int(rate_hz)}"
    shm = _shm(workdir, tag)
    os.environ["MILK_SHM_DIR"] = str(shm)
    over = bench_overrides(workdir, tag, frames, spin_us, telemetry_hz, loop_cpu, fifo, model, hotpath)
    cfg, loop = _load(engine_name, over)
    ctx = mp.get_context("spawn")
    ready, start, result = ctx.Event(), ctx.Event(), ctx.Queue()
    total = frames + warmup
    wfifo = (fifo if writer_fifo is None else writer_fifo) if writer_cpu != loop_cpu else 0
    writer = ctx.Process(target=_camera_writer, args=(str(shm), "bcam", _frames_for(loop), rate_hz, total,
                                                      writer_cpu, wfifo, ready, start, result, writer_spin_us),
                         daemon=True)
    writer.start()
    if not ready.wait(60):
        writer.kill()
        raise RuntimeError("camera writer did not start")
    loop.open_streams()
    server = ControlServer(loop, cfg.control.endpoint, cfg.control.telemetry_endpoint)
    server.start()
    apply_realtime(cfg.realtime)
    acc = _Accounting(loop, warmup, frames, total, f"{label}{engine_name} @ {rate_hz:g} Hz")

    def boundary() -> None:
        if loop.timer.timeouts and not writer.is_alive():
            acc.writer_done = True
        acc()

    start.set()
    try:
        loop.run(on_boundary=boundary)
    finally:
        gc_on()
        server.stop()
        try:
            late = result.get(timeout=10)["late_posts"]
        except queue.Empty:
            late = -1
        writer.join(10)
        acc.finish()
        loop.shutdown()
    case = f"{engine_name}@{rate_hz:g}Hz/{wait_mode_of(spin_us, rate_hz)}" + (f"/{hotpath}" if hotpath else "")
    row = acc.row(case, rate_hz, engine_name, cfg, over, late)
    tm = loop.timer
    row["_modal_us"] = (tm.window("wake") + tm.window("preprocess") + tm.window("inference")) / 1e3
    row["_dm_us"] = tm.window("total") / 1e3
    return row


def _histogram(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncols = min(4, len(rows))
    nrows = -(-len(rows) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.5 * ncols, 3.5 * nrows), squeeze=False, sharex=True)
    for ax in axes.flat[len(rows):]:
        ax.set_visible(False)
    top = max(max(float(np.percentile(r["_total_us"], 99.99)), 1.0) for r in rows if len(r["_total_us"])) * 1.1
    bins = np.linspace(0, top, 120)  # one x range for every panel: cases compare at a glance
    for ax, r in zip(axes.flat, rows):
        v = r["_total_us"]
        ax.hist(v, bins=bins, log=True, label=f"{r['frames']} frames")
        for qv, ls, name in ((r["median_us"], "-", "median"), (r["p99_us"], "--", "p99"),
                             (r["p999_us"], ":", "p99.9")):
            ax.axvline(qv, color="k", ls=ls, lw=0.8, label=f"{name} {qv:.0f} µs")
        rep = f" #{r['repeat']}" if r.get("repeat", 1) > 1 or len(rows) > 1 and rows[-1].get("repeat", 1) > 1 else ""
        ax.set_title(f"{r['case']}{rep} (safety on, {r['missed_frames']} missed)", fontsize=9)
        ax.set_xlabel("WFS frame write -> DM post (µs)")
        ax.legend(fontsize=7, loc="upper right")
    for row_axes in axes:
        row_axes[0].set_ylabel("frames")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _print_table(rows: list[dict]) -> None:
    print(f"{'case':<34}{'posted':>8}{'warm-up':>8}{'seen':>8}{'missed':>7}{'errors':>7}{'unread':>7}"
          f"{'trips':>6}{'median':>8}{'p99':>8}{'p99.9':>8}{'max':>8}{'infer':>7}{'overhead':>9}{'2nd':>6}"
          f"{'late':>7}")
    for r in rows:
        print(f"{r['case']:<34}{r['posted']:>8}{r['warmup_frames']:>8}{r['frames']:>8}{r['missed_frames']:>7}"
              f"{r['errors']:>7}{r['unread']:>7}{r['trips']:>6}{r['median_us']:>8.1f}{r['p99_us']:>8.1f}"
              f"{r['p999_us']:>8.1f}{r['max_us']:>8.1f}{r['inference_median_us']:>7.1f}"
              f"{r['overhead_median_us']:>9.1f}{r['secondary_median_us']:>6.1f}{r['writer_late_posts']:>7}"
              + ("" if r["accounted"] else "  (accounting does not add up)"))
    print("(µs, medians unless named; posted = warm-up + seen + missed + errors + unread; overhead = total - "
          "inference + 2nd, 2nd = the writes after the DM post; late = camera posts > 1 period late)")
    stage_names = [k for k in rows[0]["stages"] if k != "period"] if rows else []
    print(f"\n{'stages, median µs':<34}" + "".join(f"{k:>11}" for k in stage_names))
    for r in rows:
        print(f"{r['case']:<34}" + "".join(f"{r['stages'][k]['median_us']:>11.1f}" for k in stage_names))
    _print_ratios(rows)


def _print_ratios(rows: list[dict]) -> None:
    """Each case's median overhead and total against the reference hot path's in the same conditions."""
    ref = {}
    for r in rows:
        if r.get("hotpath") == "reference" and "@in-process" not in r["case"]:
            ref.setdefault((r["engine"], r["rate_hz"], r["wait_mode"]), []).append(r)
    lines = []
    for r in rows:
        base = ref.get((r["engine"], r["rate_hz"], r["wait_mode"]))
        if not base or r.get("hotpath") == "reference" or "@in-process" in r["case"]:
            continue
        ov = np.median([b["overhead_median_us"] for b in base])
        tot = np.median([b["median_us"] for b in base])
        r["overhead_ratio_to_reference"] = r["overhead_median_us"] / ov if ov else None
        r["total_ratio_to_reference"] = r["median_us"] / tot if tot else None
        lines.append(f"{r['case']:<34}{r['overhead_median_us']:>9.1f} / {ov:<8.1f}"
                     f"{r['overhead_ratio_to_reference']:>7.2f}{r['median_us']:>9.1f} / {tot:<8.1f}"
                     f"{r['total_ratio_to_reference']:>7.2f}")
    if lines:
        print(f"\n{'vs reference (same engine, rate, wait)':<34}{'overhead / ref':>20}{'ratio':>7}"
              f"{'total / ref':>20}{'ratio':>7}")
        print("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    if args.peer:  # rtc.bench.peer drives our side through this module: it runs in its own process (no cycle)
        import subprocess

        return subprocess.call([sys.executable, "-m", "rtc.bench.peer", *(sys.argv[1:] if argv is None else argv)])
    rates = [float(r) for r in args.rates.split(",") if r]
    names = [e.strip() for e in args.engines.split(",") if e.strip()]
    hotpaths = [h.strip() for h in args.hotpaths.split(",") if h.strip()] or [""]
    modes = [m.strip() for m in args.wait_modes.split(",") if m.strip()] or [None]
    from rtc.daemon.loop import HOTPATHS

    bad = ([n for n in names if n not in SHIPPED] + [h for h in hotpaths if h and h not in HOTPATHS]
           + [m for m in modes if m is not None and m not in WAIT_MODES])
    if bad or args.frames < 1 or args.warmup < 0 or args.repeats < 1:
        print(f"rtc bench loop: unknown {', '.join(bad) or 'value'} (engines {', '.join(SHIPPED)}; hot paths "
              f"{', '.join(HOTPATHS)}; wait modes {', '.join(WAIT_MODES)}), or frames < 1, warmup < 0, repeats < 1",
              file=sys.stderr)
        return 2
    cpus = sorted(os.sched_getaffinity(0))
    loop_cpu = args.loop_cpu if args.loop_cpu is not None else (cpus[-1] if len(cpus) > 1 else None)
    writer_cpu = args.writer_cpu if args.writer_cpu is not None else (cpus[0] if len(cpus) > 1 else None)
    machine = describe("onnxruntime")
    print("\n".join(header_lines(machine)) + f"\nsettings: shipped configs "
          f"{', '.join(SHIPPED[n].name for n in names)} (safety on) with the benchmark's overrides "
          f"(names, sockets, loop on at start, CPUs); {args.frames} frames (+{args.warmup} warm-up) per case, "
          f"loop CPU {loop_cpu}, writer CPU {writer_cpu}, SCHED_FIFO {args.fifo or 'off'} (camera "
          f"{(args.fifo if args.writer_fifo is None else args.writer_fifo) or 'off'}), spin {args.spin_us:g} µs, "
          f"camera spin {args.writer_spin_us:g} µs, telemetry {args.telemetry_hz:g} Hz, camera: each engine's "
          f"flat-wavefront reference at 2e4 photons with photon noise; CNN: {args.model or 'as shipped'}; hot "
          f"paths {args.hotpaths or 'as shipped'}; wait modes {args.wait_modes or 'from --spin-us'}; "
          f"repeats {args.repeats}",
          flush=True)
    stalls = None
    if args.probe_s > 0:
        from rtc.bench.stalls import probe_in_child, summary_line

        print(f"probing machine stalls on CPU {loop_cpu} for {args.probe_s:g} s ...", file=sys.stderr, flush=True)
        stalls = probe_in_child(args.probe_s, loop_cpu, args.fifo)
        print(summary_line(stalls), flush=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="rtc_bench_loop_") as tmp:
        work = Path(tmp)
        for rep in range(args.repeats):
            tag = f" (repeat {rep + 1}/{args.repeats})" if args.repeats > 1 else ""
            for rate in rates:
                for name in names:
                    for mode in modes:
                        spin = args.spin_us if mode is None else spin_for(mode, rate, args.spin_us)
                        for hp in hotpaths:
                            print(f"running {name} @ {rate:g} Hz, {wait_mode_of(spin, rate)}"
                                  f"{', ' + hp if hp else ''}{tag} ...", file=sys.stderr, flush=True)
                            row = run_case(rate, name, args.frames, args.warmup, loop_cpu, writer_cpu, args.fifo,
                                           work, spin, args.telemetry_hz, args.writer_spin_us, args.writer_fifo,
                                           args.model if name == "cnn" else None,
                                           tag=f"{name}_{int(rate)}_{len(rows)}", hotpath=hp)
                            row["repeat"] = rep + 1
                            rows.append(row)
            if args.in_process:
                for name in names:
                    for hp in hotpaths:
                        print(f"running {name} in process{', ' + hp if hp else ''}{tag} ...", file=sys.stderr,
                              flush=True)
                        row = run_in_process(name, args.frames, args.warmup, work,
                                             args.model if name == "cnn" else None, hp)
                        row["repeat"] = rep + 1
                        rows.append(row)
    _print_table(rows)
    png = args.png or (args.json.with_suffix(".png") if args.json else Path("out") / "bench_loop.png")
    try:
        png.parent.mkdir(parents=True, exist_ok=True)
        _histogram(rows, png)
        print(f"histogram: {png}")
    except ImportError:
        print("histogram skipped: matplotlib not installed (pip install .[plot])", file=sys.stderr)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        clean = [{k: v for k, v in r.items() if not k.startswith("_")} | {"machine_stalls": stalls,
                                                                           "machine": machine} for r in rows]
        args.json.write_text(json.dumps(clean, indent=1))
        print(f"json: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
