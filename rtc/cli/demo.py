"""``rtc demo``: the main job - close the loop on the simulated bench, CNN+unmodulated vs linear+modulated.

Where it sits: parses the command line and calls :mod:`rtc.demo` (cases, report, HIL check).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from rtc.demo.report import figures, summarise, table
from rtc.demo.run import Case, open_loop_reference, run_case
from rtc.paths import MODELS_DIR as MODELS

__all__ = ["main"]


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc demo",
        description="Close the AO loop on the simulated small bench (lockstep): the shipped CNN on the "
                    "unmodulated pyramid, then the linear reconstructor on the modulated pyramid, same turbulence.",
        epilog="Writes summary.json, psf_*.npy/png and strehl_vs_time.png to --out. "
               "Environment: MILK_SHM_DIR is replaced by a private temporary directory for the run.")
    p.add_argument("--frames", type=int, default=3000, help="closed-loop frames per case (default 3000 = 1.5 s at 2 kHz)")
    p.add_argument("--seed", type=int, default=1, help="turbulence and noise seed (default 1)")
    p.add_argument("--magnitude", type=float, default=8.0, help="guide-star magnitude (default 8)")
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--cnn", default=str(MODELS / "small_cnn_fp32.onnx"), help="CNN model for the unmodulated case")
    p.add_argument("--linear", default=str(MODELS / "small_linear_mod.npz"),
                   help="linear control matrix for the modulated case")
    p.add_argument("--gain-cnn", type=float, default=0.5, help="integrator gain, CNN case (default 0.5)")
    p.add_argument("--gain-linear", type=float, default=0.5, help="integrator gain, linear case (default 0.5)")
    p.add_argument("--only", choices=("cnn", "linear"), help="run one case only")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds allowed per case (default 600)")
    p.add_argument("--record", action="store_true",
                   help="record each case's session (rtc record) into OUT/<case>/session")
    p.add_argument("--hil", action="store_true",
                   help="record, then replay each session through a fresh daemon and check its outputs "
                        "(HIL regression; implies --record)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    cases = [Case("cnn-unmodulated", False, Path(args.cnn), args.gain_cnn),
             Case("linear-modulated", True, Path(args.linear), args.gain_linear)]
    if args.only:
        cases = [c for c in cases if c.label.startswith(args.only)]
    for c in cases:
        if not c.engine.exists():
            print(f"rtc demo: engine file {c.engine} not found (train it with `rtc train`)", file=sys.stderr)
            return 1
    print(f"rtc demo: small bench, lockstep 2 kHz, 1.5-frame delay, magnitude {args.magnitude:g}, seed {args.seed}, "
          f"{args.frames} frames per case", file=sys.stderr)
    results = []
    for case in cases:
        print(f"- {case.label}: engine {case.engine.name}, gain {case.gain:g}", file=sys.stderr)
        try:
            res = run_case(case, frames=args.frames, seed=args.seed, magnitude=args.magnitude, out=out,
                           timeout=args.timeout, record=args.record or args.hil)
        except (RuntimeError, TimeoutError) as exc:
            print(f"rtc demo: {case.label} failed: {exc} (logs in {out / case.label})", file=sys.stderr)
            return 1
        if res.psf_sum is not None and res.psf_count:
            np.save(out / f"psf_{case.label}.npy", (res.psf_sum / res.psf_count).astype(np.float32))
        results.append(res)
    ol = open_loop_reference(args.frames, args.seed)
    rows = [summarise(r, args.frames) for r in results]
    written = figures(out, results, ol)
    summary = {"settings": {"config": "small", "clock": "lockstep", "frame_rate_hz": 2000, "loop_delay_frames": 1.5,
                            "magnitude": args.magnitude, "seed": args.seed, "frames": args.frames,
                            "science_wavelength_nm": 1600},
               "open_loop": {"strehl_median": float(np.median(ol["strehl"])),
                             "resid_rms_nm_median": float(np.median(ol["resid_rms_nm"]))},
               "cases": rows,
               "strehl_vs_time": {r.label: {"frames": r.frames, "strehl": r.strehl, "strehl_long": r.strehl_long,
                                            "resid_rms_nm": r.resid_rms_nm} for r in results}}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print()
    print(table(rows, ol))
    print("\nStrehl short = median instantaneous Strehl after the first third; long = peak of the settled "
          "long-exposure PSF; latency = camera frame post -> DM post inside the daemon.")
    print(f"wrote {out / 'summary.json'}" + "".join(f", {f}" for f in written))
    if args.hil:
        return _hil(out, cases)
    return 0


def _hil(out: Path, cases: list[Case]) -> int:
    from rtc.demo.hil import hil_check

    ok = True
    for case in cases:
        case_dir = out / case.label
        for r in hil_check(case_dir / "session", case_dir / "loop.toml", case_dir):
            print(f"\nHIL {case.label} {r['stream']}:\n{r['text']}")
            ok = ok and r["returncode"] == 0
    return 0 if ok else 1
