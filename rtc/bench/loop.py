"""``rtc bench loop``: end-to-end latency of the daemon, WFS frame post -> DM command post, per stage.

Where it sits: measures :class:`rtc.daemon.loop.RtcLoop` exactly as ``rtc run`` drives it (control/telemetry thread
running, real-time settings applied where permitted), fed by a synthetic camera process (``spawn``) that posts
(2P, 2P) frames at a fixed cadence on its own CPU. Cases: {1 kHz, 2 kHz} x {CNN, linear}, small config
(P = 24, 140 modes, 14x14 DM). Latency = DM ``writetime`` - camera frame ``writetime`` on the stream clock, taken
from the loop's own stage ring (``total``); overhead = total - inference, per frame.

The CNN is the shipped small model when one is found under ``engines/models/`` (or ``--model``), else a
representative untrained ONNX of the small size built with ``engines.training`` (needs torch; said in the
output). matplotlib is imported only to draw the histogram.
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
from rtc.paths import MODELS_DIR

__all__ = ["main", "run_case"]

SMALL = {"p": 24, "n_modes": 140, "n_act": 14}


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc bench loop", description="End-to-end WFS frame -> DM command latency of the control daemon.",
        epilog="environment: MILK_SHM_DIR is replaced by a private temporary directory for the benchmark.")
    p.add_argument("--frames", type=int, default=100_000, help="measured frames per case (default 100000)")
    p.add_argument("--warmup", type=int, default=1000, help="frames discarded at the start of each case")
    p.add_argument("--rates", default="1000,2000", help="camera cadences, Hz (default 1000,2000)")
    p.add_argument("--engines", default="cnn,linear", help="engines to run (default cnn,linear)")
    p.add_argument("--model", help="CNN ONNX file or export directory (default: shipped small model)")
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
    p.add_argument("--in-process", action="store_true",
                   help="also run each engine with the camera in the loop's thread (no wake-up: the CPU-cost floor)")
    p.add_argument("--telemetry-hz", type=float, default=5.0, help="telemetry PUB rate of the daemon (default 5)")
    p.add_argument("--probe-s", type=float, default=10.0,
                   help="seconds of the machine baseline probes on the loop CPU before the cases (0: skip; default 10)")
    return p


def _camera_frames(shape: tuple) -> list:
    """32 noisy pupil frames (seeded) the synthetic camera cycles through."""
    from rtc.bench.synthetic import pupil_frame

    rng = np.random.default_rng(0)
    base = pupil_frame(shape[0] // 2)
    return [np.clip(base * (1 + 0.05 * rng.standard_normal(shape)), 0, None).astype(np.float32) for _ in range(32)]


def _camera_writer(shm_dir: str, name: str, shape: tuple, rate_hz: float, n_frames: int, cpu: int | None,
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
    frames = _camera_frames(shape)
    s = Stream.create(name, shape, np.float32)
    ready.set()
    start.wait(60)
    period = int(round(1e9 / rate_hz))
    spin_ns = int(spin_us * 1e3)
    t0 = time.monotonic_ns() + 20_000_000
    late = 0
    for k in range(n_frames):
        target = t0 + k * period
        while True:
            dt = target - time.monotonic_ns()
            if dt <= 0:
                break
            if dt > spin_ns + 50_000:
                time.sleep((dt - spin_ns) / 1e9)  # sleep most of the way, spin the last spin_us
        if -dt > period:
            late += 1
        s.write(frames[k & 31])
    result.put({"late_posts": late})
    time.sleep(0.5)
    s.close()


def _find_model(arg: str | None) -> tuple[Path | None, str]:
    if arg:
        return Path(arg), "given"
    models = MODELS_DIR
    if models.is_dir():
        # fp32 first: on the CPU provider an fp16 file is upcast at load (same arithmetic, extra casts)
        for pattern in ("*small*fp32.onnx", "*small*.onnx", "*small*/model_fp32.onnx", "*.onnx", "*/model_fp32.onnx"):
            found = sorted(models.glob(pattern))
            if found:
                return found[0], "shipped"
    return None, ""


def _representative_cnn(directory: Path, kit) -> Path:
    """Untrained CNN of the small size (engines.training defaults), exported to ONNX fp32."""
    import torch  # only here: the benchmark's fallback when no model is shipped

    from engines import LinearEngine
    from engines.preprocess import input_valid_mask
    from engines.training.export import export_onnx
    from engines.training.model import CnnReconstructor

    torch.manual_seed(0)
    lin = LinearEngine(kit.engine_path)
    shape = lin.input_shape
    mask = input_valid_mask(shape)
    R = lin.control_matrix[:, mask.ravel()]
    model = CnnReconstructor(shape, R, mask)
    report = export_onnx(model, lin.metadata, directory / "cnn", fp16=False)
    return Path(report["files"]["fp32"])


def _bench_config(engine_name: str, engine_path: Path, kit, workdir: Path, tag: str, frames: int, spin_us: float,
                  telemetry_hz: float, loop_cpu: int | None, fifo: int):
    """The daemon config of one case and its own stream directory (MILK_SHM_DIR is set to it)."""
    import conftree
    from rtc.daemon.config import LoopConfig

    shm = workdir / f"shm_{tag}"
    shm.mkdir()
    os.environ["MILK_SHM_DIR"] = str(shm)
    cfg = conftree.from_dict(LoopConfig, {
        "name": "bench", "input": {"stream": "bcam", "trigger_timeout_s": 1.0, "open_timeout_s": 30.0,
                                   "spin_us": spin_us},
        "engine": {"path": str(engine_path), "provider": "cpu", "threads": 1},
        "controller": {"gain": 0.1, "leak": 0.01, "limit_nm": 1e5, "loop_on_at_start": True},
        "dm": {"m2c": str(kit.m2c_path), "prefix": "bdm"},
        "safety": {"enabled": False},
        "control": {"endpoint": f"ipc://{workdir}/ctl_{tag}", "telemetry_endpoint": f"ipc://{workdir}/tel_{tag}",
                    "telemetry_hz": telemetry_hz, "stats_ring": frames},
        "realtime": {"cpus": [] if loop_cpu is None else [loop_cpu], "sched_fifo_priority": fifo,
                     "gc_freeze": True},
    })
    return cfg, shm


def _row(loop, case: str, rate_hz: float, engine_name: str, engine_path: Path, spin_us: float, missed: int,
         late: int) -> dict:
    """The result row of a finished case (µs), from the loop's own stage ring."""
    t = loop.timer
    tot = t.window("total")
    overhead = tot - t.window("inference")
    st = t.statistics()
    row = {
        "case": case, "rate_hz": rate_hz, "engine": engine_name, "spin_us": spin_us,
        "median_us": st.stages["total"].median_us, "p99_us": st.stages["total"].p99_us,
        "p999_us": st.stages["total"].p999_us, "max_us": st.stages["total"].max_us,
        "missed_frames": int(missed), "frames": int(t.frames),
        "overhead_median_us": float(np.median(overhead) / 1e3) if overhead.size else 0.0,
        "overhead_p99_us": float(np.percentile(overhead, 99) / 1e3) if overhead.size else 0.0,
        "stages": {k: v.as_dict() for k, v in st.stages.items()},
        "writer_late_posts": late, "provider": getattr(loop.engine, "provider", "?"),
        "model": str(engine_path),
    }
    row["_total_us"] = tot / 1e3
    return row


def run_in_process(engine_name: str, engine_path: Path, kit, frames: int, warmup: int, workdir: Path) -> dict:
    """Camera and loop in one thread (write a frame, step): the daemon's CPU cost without any wake-up.

    The same loop, streams and stages as :func:`run_case`; ``wake`` is then only the reader's copy (and the
    rest of the camera's write), so overhead here is the floor the cross-process cases start from.
    """
    from rtc.daemon.loop import RtcLoop
    from rtc.daemon.rtsettings import gc_off, gc_on
    from streams import Stream

    try:  # never busy at SCHED_FIFO (left by an earlier case): the kernel would throttle it 50 ms a second
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    cfg, _ = _bench_config(engine_name, engine_path, kit, workdir, f"{engine_name}_inproc", frames, 0.0, 5.0, None, 0)
    cam = Stream.create("bcam", kit.frame_shape, np.float32)
    images = _camera_frames(kit.frame_shape)
    loop = RtcLoop(cfg)
    try:
        loop.open_streams()
        loop.controller.loop_on()
        gc_off()
        for k in range(warmup + frames):
            if k == warmup:
                loop.timer.reset()
            cam.write(images[k & 31])
            loop.step()
        return _row(loop, f"{engine_name}@in-process", 0.0, engine_name, engine_path, 0.0,
                    loop.reader.missed_frames, 0)
    finally:
        gc_on()
        loop.shutdown()
        cam.close()


def run_case(rate_hz: float, engine_name: str, engine_path: Path, kit, frames: int, warmup: int,
             loop_cpu: int | None, writer_cpu: int | None, fifo: int, workdir: Path, spin_us: float = 0.0,
             telemetry_hz: float = 5.0, writer_spin_us: float = 250.0, writer_fifo: int | None = None) -> dict:
    """Run one case and return its result row (µs)."""
    from rtc.daemon.loop import RtcLoop
    from rtc.daemon.rtsettings import apply_realtime, gc_on
    from rtc.daemon.server import ControlServer

    cfg, shm = _bench_config(engine_name, engine_path, kit, workdir, f"{engine_name}_{int(rate_hz)}", frames,
                             spin_us, telemetry_hz, loop_cpu, fifo)
    ctx = mp.get_context("spawn")
    ready, start, result = ctx.Event(), ctx.Event(), ctx.Queue()
    total = frames + warmup
    writer = ctx.Process(target=_camera_writer, args=(str(shm), "bcam", kit.frame_shape, rate_hz, total,
                                                      writer_cpu,
                                                      (fifo if writer_fifo is None else writer_fifo)
                                                      if writer_cpu != loop_cpu else 0,
                                                      ready, start, result, writer_spin_us), daemon=True)
    writer.start()
    if not ready.wait(60):
        writer.kill()
        raise RuntimeError("camera writer did not start")
    loop = RtcLoop(cfg)
    loop.open_streams()
    server = ControlServer(loop, cfg.control.endpoint, cfg.control.telemetry_endpoint)
    server.start()
    apply_realtime(cfg.realtime)
    state = {"missed0": 0, "reset": False}
    step = max(1, frames // 10)

    def boundary() -> None:
        t = loop.timer
        if not state["reset"] and t.frames >= warmup:
            state["missed0"] = loop.reader.missed_frames
            t.reset()
            state["reset"] = True
            return
        if state["reset"]:
            if t.frames and t.frames % step == 0:
                print(f"  {engine_name} @ {rate_hz:g} Hz: {t.frames}/{frames} frames", file=sys.stderr, flush=True)
            seen = t.frames + loop.reader.missed_frames - state["missed0"]
            if seen >= frames or t.timeouts:
                loop.stop_requested = True
        elif t.timeouts and not writer.is_alive():
            loop.stop_requested = True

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
        missed = loop.reader.missed_frames - state["missed0"]
        loop.shutdown()
    case = f"{engine_name}@{rate_hz:g}Hz" + (f"+spin{spin_us:g}" if spin_us else "")
    return _row(loop, case, rate_hz, engine_name, engine_path, spin_us, missed, late)


def _histogram(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(rows), figsize=(4.5 * len(rows), 3.5), squeeze=False)
    for ax, r in zip(axes[0], rows):
        v = r["_total_us"]
        ax.hist(v, bins=np.linspace(0, max(float(np.percentile(v, 99.99)), 1.0) * 1.1, 120), log=True)
        for q, ls in ((r["median_us"], "-"), (r["p99_us"], "--"), (r["p999_us"], ":")):
            ax.axvline(q, color="k", ls=ls, lw=0.8)
        ax.set_title(f"{r['case']} ({r['frames']} frames)")
        ax.set_xlabel("WFS frame -> DM post (µs)")
    axes[0][0].set_ylabel("frames")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    from rtc.bench.synthetic import make_kit

    rates = [float(r) for r in args.rates.split(",") if r]
    names = [e.strip() for e in args.engines.split(",") if e.strip()]
    bad = [n for n in names if n not in ("cnn", "linear")]
    if bad or args.frames < 1:
        print(f"rtc bench loop: unknown engine {bad} (choose cnn, linear) or frames < 1", file=sys.stderr)
        return 2
    ncpu = len(os.sched_getaffinity(0))
    cpus = sorted(os.sched_getaffinity(0))
    loop_cpu = args.loop_cpu if args.loop_cpu is not None else (cpus[-1] if ncpu > 1 else None)
    writer_cpu = args.writer_cpu if args.writer_cpu is not None else (cpus[0] if ncpu > 1 else None)
    rows = []
    with tempfile.TemporaryDirectory(prefix="rtc_bench_loop_") as tmp:
        work = Path(tmp)
        model, origin = _find_model(args.model)
        kit_kw = dict(SMALL)
        if model is not None:
            from engines import load_engine

            e = load_engine(model, provider="cpu")
            kit_kw = {"p": e.input_shape[1], "n_modes": e.n_modes, "n_act": SMALL["n_act"]}
        kit = make_kit(work / "kit", **kit_kw)
        paths = {"linear": kit.engine_path}
        if "cnn" in names:
            if model is None:
                try:
                    model, origin = _representative_cnn(work, kit), "representative (untrained, small size)"
                except ImportError as exc:
                    print(f"rtc bench loop: no shipped CNN and cannot build one ({exc}); skipping cnn",
                          file=sys.stderr)
                    names = [n for n in names if n != "cnn"]
            paths["cnn"] = model
        machine = describe("onnxruntime")
        print("\n".join(header_lines(machine)) + f"\nsettings: P={kit_kw['p']} n_modes="
              f"{kit_kw['n_modes']} n_act={kit_kw['n_act']}, {args.frames} frames (+{args.warmup} warm-up) per "
              f"case, loop CPU {loop_cpu}, writer CPU {writer_cpu}, SCHED_FIFO {args.fifo or 'off'} (camera "
              f"{(args.fifo if args.writer_fifo is None else args.writer_fifo) or 'off'}), "
              f"spin {args.spin_us:g} µs, camera spin {args.writer_spin_us:g} µs, telemetry {args.telemetry_hz:g} Hz, "
              f"ORT threads 1, CNN: {paths.get('cnn', '-')} ({origin or '-'})", flush=True)
        stalls = None
        if args.probe_s > 0:
            from rtc.bench.stalls import probe_in_child, summary_line

            print(f"probing machine stalls on CPU {loop_cpu} for {args.probe_s:g} s ...", file=sys.stderr, flush=True)
            stalls = probe_in_child(args.probe_s, loop_cpu, args.fifo)
            print(summary_line(stalls), flush=True)
        for rate in rates:
            for name in names:
                print(f"running {name} @ {rate:g} Hz ...", file=sys.stderr, flush=True)
                rows.append(run_case(rate, name, paths[name], kit, args.frames, args.warmup, loop_cpu,
                                     writer_cpu, args.fifo, work, args.spin_us, args.telemetry_hz,
                                     args.writer_spin_us, args.writer_fifo))
        if args.in_process:
            for name in names:
                print(f"running {name} in process ...", file=sys.stderr, flush=True)
                rows.append(run_in_process(name, paths[name], kit, args.frames, args.warmup, work))
    hdr = (f"{'case':<18}{'frames':>8}{'missed':>8}{'median':>9}{'p99':>9}{'p99.9':>9}{'max':>9}"
           f"{'infer':>9}{'overhead':>10}{'late':>6}  (µs; late = camera posts > 1 period late)")
    print(hdr)
    for r in rows:
        print(f"{r['case']:<18}{r['frames']:>8}{r['missed_frames']:>8}{r['median_us']:>9.1f}{r['p99_us']:>9.1f}"
              f"{r['p999_us']:>9.1f}{r['max_us']:>9.1f}{r['stages']['inference']['median_us']:>9.1f}"
              f"{r['overhead_median_us']:>10.1f}{r['writer_late_posts']:>6}")
    print("stages (median µs): " + "; ".join(
        f"{r['case']}: " + " ".join(f"{k} {v['median_us']:.1f}" for k, v in r["stages"].items() if k != "period")
        for r in rows))
    png = args.png or (args.json.with_suffix(".png") if args.json else Path("out") / "bench_loop.png")
    try:
        png.parent.mkdir(parents=True, exist_ok=True)
        _histogram(rows, png)
        print(f"histogram: {png}")
    except ImportError:
        print("histogram skipped: matplotlib not installed (pip install .[plot])", file=sys.stderr)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        clean = [{k: v for k, v in r.items() if not k.startswith("_")} | {"machine_stalls": stalls, "machine": machine} for r in rows]
        args.json.write_text(json.dumps(clean, indent=1))
        print(f"json: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
