"""``rtc bench loop``: end-to-end latency of the daemon, WFS frame post -> DM command post, per stage.

Where it sits: measures :class:`rtc.daemon.loop.RtcLoop` exactly as ``rtc run`` drives it (control/telemetry thread
running, real-time settings applied where permitted) on the **shipped** loop configs (``rtc/configs/small_cnn.toml``,
``small_linear.toml``: their engines, M2C, gains, limits and safety interlocks, all on), changed only where a
benchmark must (:func:`~rtc.bench.loop_case.bench_overrides`: private stream names and sockets, loop closed at
start, the CPU and scheduler settings asked for). A synthetic camera process (``spawn``) on its own CPU posts the
engine's flat-wavefront reference frames with photon noise at a fixed cadence, so the loop runs closed with its
modes at noise level. This module is the command (options, tables, histogram); one case (a
:class:`~rtc.bench.loop_case.LoopCase`) runs in :mod:`rtc.bench.loop_case`.

Per case: latency = DM ``writetime`` - camera frame ``writetime`` (the loop's ``total`` stage); overhead = every
microsecond of the frame's period that is not inference: total - inference, plus the secondary writes after
the DM post (loop channel, modeval, modecmd, timing stream; measured from the DM post to the end of the step).
Frame accounting: posted = warm-up + seen + missed + errors + unread (unread: posted after the loop stopped;
0 when the loop consumed the last frame), every term reported.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from rtc.bench.loop_case import (DEFAULT_SPIN_US, SHIPPED, WAIT_MODES, LoopCase, bench_overrides, run_case,
                                 run_in_process, spin_for, wait_mode_of)
from rtc.bench.machine import describe, header_lines
from rtc.bench.peer_args import add_peer_arguments

__all__ = ["main", "run_case", "run_in_process", "bench_overrides", "LoopCase", "SHIPPED", "WAIT_MODES",
           "DEFAULT_SPIN_US", "spin_for", "wait_mode_of"]


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc bench loop", description="End-to-end WFS frame -> DM command latency of the control daemon, "
        "on the shipped loop configs (rtc/configs/small_cnn.toml, small_linear.toml) with safety on.",
        epilog="environment: each case's streams live in a private temporary directory (MILK_SHM_DIR is set to "
        "it for the case and restored after it).")
    p.add_argument("--frames", type=int, default=100_000, help="measured frames per case (default 100000)")
    p.add_argument("--warmup", type=int, default=1000, help="frames posted before the measurement of each case")
    p.add_argument("--rates", default="1000,2000", help="camera cadences, Hz (default 1000,2000)")
    p.add_argument("--engines", default="cnn,linear",
                   help="shipped configs to run: cnn (small_cnn.toml), linear (small_linear.toml), magaox-cnn "
                   "(magaox_cnn.toml: 4 x 64 x 64 -> 1563 modes -> 50 x 50 DM), magaox-linear (magaox_linear.toml)")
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
    print(f"\n{'late frames: whose':<34}{'machine':>9}{'loop':>7}{'missed by machine':>19}{'missed by loop':>16}"
          f"  reasons")
    for r in rows:
        print(f"{r['case']:<34}{r.get('late_machine', 0):>9}{r.get('late_loop', 0):>7}{r.get('missed_machine', 0):>19}"
              f"{r.get('missed_loop', 0):>16}  late {r.get('late_reasons', {})}, missed {r.get('missed_reasons', {})}")
    print("(machine: the loop thread was preempted, lacked the CPU or woke late; loop: its own work overran the "
          "period with the CPU in hand)")
    stage_names = [k for k in rows[0]["stages"] if k != "period"] if rows else []
    print(f"\n{'stages, median µs':<34}" + "".join(f"{k:>11}" for k in stage_names))
    for r in rows:
        print(f"{r['case']:<34}" + "".join(f"{r['stages'][k]['median_us']:>11.1f}" for k in stage_names))


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    if args.peer:  # the peer comparison (rtc.bench.peer, our side through rtc.bench.loop_case): its own process
        import subprocess

        return subprocess.call([sys.executable, "-m", "rtc.bench.peer", *(sys.argv[1:] if argv is None else argv)])
    rates = [float(r) for r in args.rates.split(",") if r]
    names = [e.strip() for e in args.engines.split(",") if e.strip()]
    modes = [m.strip() for m in args.wait_modes.split(",") if m.strip()] or [None]
    bad = [n for n in names if n not in SHIPPED] + [m for m in modes if m is not None and m not in WAIT_MODES]
    if bad or args.frames < 1 or args.warmup < 0 or args.repeats < 1:
        print(f"rtc bench loop: unknown {', '.join(bad) or 'value'} (engines {', '.join(SHIPPED)}; wait modes "
              f"{', '.join(WAIT_MODES)}), or frames < 1, warmup < 0, repeats < 1", file=sys.stderr)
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
          f"flat-wavefront reference at 2e4 photons with photon noise; CNN: {args.model or 'as shipped'}; "
          f"wait modes {args.wait_modes or 'from --spin-us'}; repeats {args.repeats}",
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
                        case = LoopCase.from_args(args, name, rate, loop_cpu, writer_cpu, spin)
                        print(f"running {name} @ {rate:g} Hz, {case.wait_mode}{tag} ...", file=sys.stderr,
                              flush=True)
                        row = run_case(case, work, tag=f"{name}_{int(rate)}_{len(rows)}")
                        row["repeat"] = rep + 1
                        rows.append(row)
            if args.in_process:
                for name in names:
                    print(f"running {name} in process{tag} ...", file=sys.stderr, flush=True)
                    row = run_in_process(name, args.frames, args.warmup, work, args.model if name == "cnn" else None)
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
