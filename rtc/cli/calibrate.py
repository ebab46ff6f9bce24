"""``rtc calibrate [SIMCONFIG]``: measure a push-pull interaction matrix and save the linear reconstructor.

Where it sits: CLI over :mod:`rtc.offline.calibrate`. With the simulator backend (default) it builds the sim_hw bench of
SIMCONFIG ('small', 'magaox' or a TOML path) and pokes its modes directly; with ``--streams`` it pokes a DM
stream and averages camera-stream frames (a bench, or ``rtc sim``), SIMCONFIG then only giving the basis; the result is a ``LinearEngine``
``.npz`` that ``rtc run`` and ``rtc eval`` load like any engine.

Examples::

    rtc calibrate small --modulated --out engines/models/small_linear_mod.npz
    rtc calibrate small --unmodulated --out /tmp/unmod.npz --cutoff 1e-3
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

__all__ = ["main"]

log = logging.getLogger(__name__)


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc calibrate",
        description="Push-pull interaction matrix on the simulated pyramid and truncated-SVD control matrix, "
        "saved as a LinearEngine .npz with its metadata (reference, basis id, cutoff, singular values).",
        epilog="environment: RTC_LOG_LEVEL (default INFO)",
    )
    p.add_argument("sim", nargs="?", default="small", help="simulator config name or TOML path (default small)")
    sensor = p.add_mutually_exclusive_group()
    sensor.add_argument("--modulated", dest="modulated", action="store_true", default=True,
                        help="calibrate the modulated pyramid (default)")
    sensor.add_argument("--unmodulated", dest="modulated", action="store_false",
                        help="calibrate the unmodulated pyramid")
    p.add_argument("--out", required=True, help="output .npz path")
    p.add_argument("--amplitude-nm", type=float, default=None,
                   help="push-pull amplitude, nm OPD (default 0.01 rad unmodulated, 0.03 rad modulated)")
    p.add_argument("--cutoff", type=float, default=None, help="relative SVD cutoff (default 1e-3)")
    p.add_argument("--seed", type=int, default=0, help="bench seed (default 0)")
    p.add_argument("--border", type=int, default=2, metavar="PX",
                   help="zero frame inside each pupil crop, pixels (default 2, MagAO-X's zeroPad; the shipped "
                        "small models use 0)")
    bench = p.add_argument_group("bench (streams backend: poke a DM stream, read a camera stream)")
    bench.add_argument("--streams", action="store_true", help="calibrate through streams instead of sim_hw")
    bench.add_argument("--dm-stream", default="dm00disp", help="DM stream to poke, µm surface (default dm00disp)")
    bench.add_argument("--camera-stream", default="camwfs", help="camera stream (default camwfs)")
    bench.add_argument("--m2c", help="mode-to-command matrix .npy (n_act^2, n_modes), µm per nm "
                       "(default: the simulator config's)")
    bench.add_argument("--average", type=int, default=4, help="frames averaged per poke (default 4)")
    bench.add_argument("--settle", type=int, default=2, help="frames skipped after each poke (default 2)")
    p.add_argument("--json", metavar="PATH", help="also write a summary JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help -> 0, usage error -> 2
        return int(exc.code or 0)
    if not args.out.endswith(".npz"):
        print(f"rtc calibrate: --out {args.out!r} must end in .npz (a LinearEngine file)", file=sys.stderr)
        return 2
    from conftree import ConfigError
    from engines import EngineError
    from rtc.offline.calibrate import (
        DEFAULT_CUTOFF,
        SimBackend,
        calibrate,
        save_calibration,
    )
    from rtc.offline.datagen import sim_bench
    from rtc.offline.errors import CalibrationError
    from rtc.offline.sensing import basis_id_of

    try:
        bench = sim_bench(args.sim, None, args.seed)
        if args.streams:
            import numpy as np

            from rtc.offline.calibrate_streams import StreamsBackend

            m2c = np.load(args.m2c) if args.m2c else bench.modes.m2c
            backend = StreamsBackend(args.dm_stream, args.camera_stream, m2c, modulated=args.modulated,
                                     wavelength_nm=bench.cfg.wfs.wavelength_nm, settle_frames=args.settle,
                                     average_frames=args.average, border=args.border)
        else:
            backend = SimBackend(bench, args.modulated, border=args.border)
        try:
            result = calibrate(backend, amplitude_nm=args.amplitude_nm, cutoff=args.cutoff or DEFAULT_CUTOFF,
                               progress=not args.quiet, extra={"sim": args.sim, "seed": args.seed,
                                                               "backend": "streams" if args.streams else "sim"})
        finally:
            if args.streams:
                backend.close()
        path = save_calibration(args.out, result, basis_id=basis_id_of(bench, args.sim))
    except (ConfigError, CalibrationError, EngineError, OSError, TimeoutError) as exc:
        print(f"rtc calibrate: {exc}", file=sys.stderr)
        return 1
    s = result.singular_values
    summary = {
        "out": str(path), "sim": args.sim, "sensor": "modulated" if args.modulated else "unmodulated",
        "n_modes": backend.n_modes, "amplitude_nm": result.amplitude_nm, "cutoff": result.cutoff,
        "n_kept": result.n_kept, "condition_number": float(s[0] / s[result.n_kept - 1]),
    }
    print(json.dumps(summary, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=1)
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    sys.exit(main())
