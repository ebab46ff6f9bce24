"""``rtc eval dynamic-range``: open-loop relative error vs input rms for CNN and linear reconstructors.

(Also ``closed-loop``, ``budget``, ``noise``, ``robustness`` and ``geometry``: see ``rtc eval --help``.)

Where it sits: CLI over :mod:`rtc.offline.evaluate`. Cases: unmodulated pyramid + CNN (``--model``), unmodulated +
linear (``--linear-unmod``), modulated + linear (``--linear-mod``). The defaults are the shipped small-config
models in ``engines/models/``; a missing linear file is calibrated on the fly on the simulator (seconds for the
small config), a missing CNN is an error unless ``--no-cnn``. Writes ``dynamic_range.json`` and
``dynamic_range.png`` into ``--out`` and prints the table of median relative errors.

Example::

    rtc eval dynamic-range --sim small --out /tmp/dr
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

from rtc.errors import RtcError
from rtc.paths import MODELS_DIR

__all__ = ["main"]

log = logging.getLogger(__name__)



def _psd_index(text: str) -> float:
    from rtc.offline.evaluate import KOLMOGOROV

    if text.lower() == "kolmogorov":
        return KOLMOGOROV
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a number or 'kolmogorov'") from None


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtc eval", description="Open-loop evaluations of the reconstructors.",
                                epilog="environment: RTC_LOG_LEVEL (default INFO)")
    sub = p.add_subparsers(dest="what", required=True)
    d = sub.add_parser("dynamic-range", help="relative reconstruction error vs input rms (PNG + JSON)",
                       description="Relative reconstruction error (residual rms / input rms) against input rms, "
                       "for unmodulated+CNN, unmodulated+linear and modulated+linear, per guide-star magnitude.")
    d.add_argument("--sim", default="small", help="simulator config name or TOML path (default small)")
    d.add_argument("--model", help="CNN .onnx (default engines/models/<sim>_cnn_fp32.onnx)")
    d.add_argument("--linear-unmod", help="unmodulated linear .npz (default engines/models/<sim>_linear_unmod.npz)")
    d.add_argument("--linear-mod", help="modulated linear .npz (default engines/models/<sim>_linear_mod.npz)")
    d.add_argument("--no-cnn", action="store_true", help="evaluate the linear reconstructors only")
    d.add_argument("--out", default="dynamic_range", help="output directory (default ./dynamic_range)")
    d.add_argument("--rms", nargs=3, type=float, metavar=("MIN", "MAX", "N"), default=(5.0, 600.0, 12),
                   help="input rms range, nm, and number of log-spaced values (default 5 600 12)")
    d.add_argument("--magnitudes", type=float, nargs="*", default=[5.0, 8.0, 11.0],
                   help="noisy guide-star magnitudes (default 5 8 11); noiseless is always included")
    d.add_argument("--draws", type=int, default=12, help="wavefronts per rms value (default 12)")
    d.add_argument("--psd-index", type=_psd_index, default=-2.0,
                   help="PSD power-law index, or 'kolmogorov' (-11/3) (default -2)")
    d.add_argument("--out-of-band", type=float, default=0.0, metavar="F",
                   help="add an out-of-band wavefront of F x the in-band rms to each draw (default 0)")
    d.add_argument("--seed", type=int, default=1234)
    d.add_argument("--no-plot", action="store_true", help="JSON only (no matplotlib)")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    c = sub.add_parser("closed-loop", help="Strehl vs guide-star magnitude, seeing and seed (gains optimised)",
                       description="Closed-loop sweeps in lockstep simulated time for CNN + unmodulated, linear + "
                       "modulated and linear + unmodulated; each point's loop gain is optimised (and the modulated "
                       "baseline's high-order gain factor). Resumable: runs already in OUT/runs are kept.")
    c.add_argument("--sim", default="small", help="simulator config (default small)")
    c.add_argument("--systems", default=",".join(("cnn-unmod", "linear-mod", "linear-unmod")),
                   help="comma list of cnn-unmod, linear-mod, linear-unmod, cnn-faint-unmod (the faint-star CNN) "
                   "and cnn-pair-unmod (the bright/faint pair: the CNN the daemon's flux switch runs at that "
                   "magnitude, threshold from rtc/configs/<sim>_cnn.toml); default the first three")
    c.add_argument("--magnitudes", type=float, nargs="+", default=[4.0, 8.0, 10.0, 12.0, 14.0])
    c.add_argument("--seeing", nargs="+", default=["0.16:1"], metavar="R0:WIND[:LWE]",
                   help="r0 at 500 nm (m), wind-speed scale and optionally the low-wind-effect petal piston rms "
                   "(nm, ELT toy only) (default 0.16:1)")
    c.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    c.add_argument("--gains", type=float, nargs="+", default=[0.2, 0.35, 0.5, 0.7])
    c.add_argument("--gains-at", nargs="+", default=[], metavar="MAG:G,G,...",
                   help="gains tried at one magnitude instead of --gains, e.g. 4:0.7,0.9 14:0.05,0.1")
    c.add_argument("--ho-factors", type=float, nargs="+", default=[1.0, 1.5],
                   help="high-order gain factors tried for linear + modulated (default 1 1.5)")
    c.add_argument("--controlled", type=float, nargs="+", default=[1.0], metavar="F",
                   help="fractions of the modes controlled, tried for every system: the first F x n modes "
                   "(lowest spatial frequencies) keep their gain, the rest get 0 (default 1: all)")
    c.add_argument("--frame-rates", type=float, nargs="+", default=[0.0], metavar="HZ",
                   help="WFS frame rates tried for every system (default 0: the sim config's); --frames and "
                   "--settle stay frame counts")
    c.add_argument("--frames", type=int, default=2000, help="frames per run (default 2000 = 1 s at 2 kHz)")
    c.add_argument("--settle", type=int, default=500, help="frames before the long exposure (default 500)")
    c.add_argument("--models", default="", help="models folder (default engines/models)")
    c.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    c.add_argument("--out", default="closed_loop", help="output directory (default ./closed_loop)")
    c.add_argument("--quiet", action="store_true")
    b = sub.add_parser("budget", help="error budget (fitting, servo-lag, aliasing, noise) and transfer functions",
                       description="For each system, three lockstep runs on the same turbulence (oracle sensor, "
                       "noiseless camera, noisy camera) split the residual into fitting, servo-lag, aliasing + "
                       "reconstruction and noise, and give the measured rejection and noise transfer functions "
                       "against the integrator theory.")
    b.add_argument("--sim", default="small")
    b.add_argument("--systems", default="cnn-unmod,linear-mod")
    b.add_argument("--magnitude", type=float, default=8.0)
    b.add_argument("--seed", type=int, default=1)
    b.add_argument("--gain", type=float, default=0.4, help="loop gain when --gains-from does not give one")
    b.add_argument("--gains-from", help="closed_loop.json of `rtc eval closed-loop`: its best gain per system")
    b.add_argument("--frames", type=int, default=3000)
    b.add_argument("--settle", type=int, default=500)
    b.add_argument("--models", default="")
    b.add_argument("--out", default="budget")
    n = sub.add_parser("noise", help="noise propagation of each reconstructor against its working point",
                       description="Reconstruction noise (nm rms) at a guide-star magnitude for wavefronts of given "
                       "rms (the residual the loop works at): CNN vs both linear reconstructors.")
    n.add_argument("--sim", default="small")
    n.add_argument("--magnitude", type=float, default=11.0)
    n.add_argument("--rms", type=float, nargs="+", default=[0.0, 20.0, 50.0, 100.0, 150.0])
    n.add_argument("--draws", type=int, default=6)
    n.add_argument("--noise-draws", type=int, default=8)
    n.add_argument("--models", default="", help="models folder (default engines/models; a case whose file is "
                   "missing there is an error, but the faint-star CNN is optional)")
    n.add_argument("--out", default="noise")
    n.add_argument("--quiet", action="store_true")
    g = sub.add_parser("geometry", help="light on the engine and linear noise per pupil margin and crop border",
                       description="Per pupil margin (simulator wfs.pupil_margin_px) and engine crop border "
                       "(zero frame inside each crop), per pyramid: the fraction of the photons on the detector and "
                       "on the engine (noiseless flat frame), and the noise of that geometry's own linear "
                       "reconstructor at --magnitude (nm rms over the modes, noisy flat frames).")
    g.add_argument("--sim", default="small", help="simulator config name or TOML path (default small)")
    g.add_argument("--margins", type=int, nargs="+", default=[2, 3, 4], help="pupil margins, px (default 2 3 4)")
    g.add_argument("--borders", type=int, nargs="+", default=[2, 1, 0], help="crop borders, px (default 2 1 0)")
    g.add_argument("--magnitude", type=float, default=10.0, help="guide-star magnitude (default 10)")
    g.add_argument("--draws", type=int, default=200,
                   help="noisy frames per case (default 200; 0: light fractions only, no calibration)")
    g.add_argument("--json", metavar="PATH", help="write the rows (one object per case) here")
    g.add_argument("--quiet", action="store_true")
    r = sub.add_parser("robustness", help="Strehl under DM misregistration, WFS pupil shift and NCPA, per system",
                       description="Closed loop at one magnitude with one perturbation at a time: DM grid shift "
                       "(actuator pitches) and rotation (degrees), WFS pupil shift on the detector (pixels), and a "
                       "static science-path NCPA (nm rms) compensated by the controller's zeropoint; reconstructors, "
                       "basis and M2C stay nominal. Resumable: runs already in OUT/runs are kept.")
    r.add_argument("--sim", default="small")
    r.add_argument("--systems", default="cnn-unmod,linear-mod,linear-unmod")
    r.add_argument("--magnitude", type=float, default=8.0)
    r.add_argument("--seeds", type=int, nargs="+", default=[1])
    r.add_argument("--gains", type=float, nargs="+", default=[],
                   help="gains tried per case, best kept (default: the best gain of `rtc eval closed-loop` at this "
                   "magnitude, see the README)")
    r.add_argument("--dm-shifts", type=float, nargs="*", default=[0.0, 0.1, 0.2, 0.3, 0.5],
                   help="DM shifts along x, actuator pitches (default 0 0.1 0.2 0.3 0.5; none: skip)")
    r.add_argument("--rotations", type=float, nargs="*", default=[0.0, 1.0, 2.0, 4.0],
                   help="DM rotations, degrees (default 0 1 2 4)")
    r.add_argument("--wfs-shifts", type=float, nargs="*", default=[0.0, 0.25, 0.5],
                   help="WFS pupil shifts along x, detector pixels (default 0 0.25 0.5)")
    r.add_argument("--ncpa", type=float, nargs="*", default=[0.0, 25.0, 50.0, 100.0],
                   help="NCPA rms, nm (default 0 25 50 100)")
    r.add_argument("--ncpa-index", type=float, default=3.0, help="NCPA PSD power-law index (default 3)")
    r.add_argument("--og-compensation", action="store_true",
                   help="also run each NCPA case with its zeropoint scaled by the modal optical gains measured "
                   "(push-pull probes around closed-loop residuals) at that system's working point")
    r.add_argument("--og-iterations", type=int, default=2, help="optical-gain estimates: the first at the nominal "
                   "working point, each next at the one the scaled zeropoint reaches (default 2)")
    r.add_argument("--og-eps", type=float, default=10.0, help="push-pull probe amplitude, nm (default 10)")
    r.add_argument("--og-maps", type=int, default=8, help="residual maps averaged per estimate (default 8)")
    r.add_argument("--og-noisy", action="store_true", help="probe with noisy camera frames (default noiseless)")
    r.add_argument("--og-tracking", action="store_true",
                   help="also run each NCPA case with the optical gains tracked during the run from its own "
                   "telemetry: a small sinusoidal dither near Nyquist on a few modes, demodulated every window")
    r.add_argument("--track-probes", type=int, default=10, help="modes dithered (default 10, log-spaced)")
    r.add_argument("--track-amplitude", type=float, default=5.0, help="dither amplitude per mode, nm (default 5)")
    r.add_argument("--track-window", type=int, default=400, help="frames per estimate (default 400)")
    r.add_argument("--frames", type=int, default=2000)
    r.add_argument("--settle", type=int, default=500)
    r.add_argument("--models", default="")
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--out", default="robustness", help="run folder (default ./robustness)")
    r.add_argument("--json", help="table as JSON (default OUT/robustness.json)")
    r.add_argument("--png", help="figure (default OUT/robustness.png)")
    r.add_argument("--quiet", action="store_true")
    return p


def _robustness(args: argparse.Namespace) -> int:
    from rtc.offline.robustness import RobustnessConfig, plot, sweep, table

    cfg = RobustnessConfig(sim=args.sim, systems=tuple(s for s in args.systems.split(",") if s),
                           magnitude=args.magnitude, seeds=tuple(args.seeds), gains=tuple(args.gains),
                           dm_shift=tuple(args.dm_shifts), dm_rotation=tuple(args.rotations),
                           wfs_shift=tuple(args.wfs_shifts), ncpa=tuple(args.ncpa), ncpa_index=args.ncpa_index,
                           og_compensation=args.og_compensation, og_iterations=args.og_iterations,
                           og_eps_nm=args.og_eps, og_maps=args.og_maps, og_noisy=args.og_noisy,
                           og_tracking=args.og_tracking, track_probes=args.track_probes,
                           track_amplitude_nm=args.track_amplitude, track_window=args.track_window,
                           frames=args.frames, settle=args.settle, models_dir=args.models)
    problems = cfg.problems() + (["--workers >= 1"] if args.workers < 1 else [])
    if problems:
        print(f"rtc eval robustness: {'; '.join(problems)}", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        rows = sweep(cfg, out, workers=args.workers, progress=not args.quiet)
    except (RtcError, OSError, ValueError) as exc:
        print(f"rtc eval robustness: {exc}", file=sys.stderr)
        return 1
    jpath = Path(args.json) if args.json else out / "robustness.json"
    jpath.parent.mkdir(parents=True, exist_ok=True)
    jpath.write_text(json.dumps(rows, indent=1))
    r0 = rows[0]["r0_m"] if rows else float("nan")
    seeds = f"seed{'s' if len(args.seeds) > 1 else ''} {', '.join(map(str, args.seeds))}"
    gains = (f"gain: best of {', '.join(f'{g:g}' for g in args.gains)} per case" if args.gains
             else "gain: per system, the best of the closed-loop sweep at this magnitude")
    title = (f"Robustness, {args.sim} config, magnitude {args.magnitude:g}, r0 {r0:g} m at 500 nm, {seeds}, "
             f"{args.frames} frames ({args.settle} settling), lockstep 2 kHz\n{gains}"
             + (f"\ndashed: NCPA zeropoint × modal optical gain ({args.og_iterations} estimate(s), ±{args.og_eps:g} "
                f"nm push-pull, {args.og_maps} maps, {'noisy' if args.og_noisy else 'noiseless'} frames)"
                if args.og_compensation else "")
             + (f"\ndotted: optical gains tracked in the run ({args.track_probes} modes dithered at "
                f"{args.track_amplitude:g} nm near Nyquist, {args.track_window}-frame windows)"
                if args.og_tracking else ""))
    png = Path(args.png) if args.png else out / "robustness.png"
    try:
        plot(rows, png, title)
        figure = f" and {png}"
    except ImportError:
        figure = " (no PNG: matplotlib not installed)"
    print(title)
    print(table(rows))
    print(f"wrote {jpath}{figure}")
    return 0


def _geometry(args: argparse.Namespace) -> int:
    from conftree import ConfigError
    from rtc.offline.geometry import format_table, measure_geometry

    if args.draws == 1 or args.draws < 0 or min(args.margins) < 0 or min(args.borders) < 0:
        print("rtc eval geometry: --draws 0 (light only) or >= 2, --margins and --borders >= 0", file=sys.stderr)
        return 2
    try:
        rows = measure_geometry(args.sim, tuple(args.margins), tuple(args.borders), magnitude=args.magnitude,
                                draws=args.draws, progress=not args.quiet)
    except (ConfigError, RtcError, ValueError) as exc:
        print(f"rtc eval geometry: {exc}", file=sys.stderr)
        return 1
    print(f"pupil geometry, {args.sim}: fractions of the photons entering the pupil; linear-reconstructor noise at "
          f"magnitude {args.magnitude:g} ({args.draws} frames; ratio to the first row of the same sensor)")
    print(format_table(rows))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1))
        print(f"wrote {args.json}")
    return 0


def _noise(args: argparse.Namespace) -> int:
    from engines import EngineError
    from rtc.offline.closed_loop import SYSTEMS, load_system, system_path
    from rtc.offline.datagen import sim_bench
    from rtc.offline.evaluate import EvalCase, noise_propagation

    if args.draws < 1 or args.noise_draws < 2 or any(r < 0 for r in args.rms):
        print("rtc eval noise: --draws >= 1, --noise-draws >= 2, --rms >= 0", file=sys.stderr)
        return 2
    bench = sim_bench(args.sim, None, 0)
    names = {"cnn-unmod": "unmod+cnn", "linear-unmod": "unmod+linear", "linear-mod": "mod+linear",
             "cnn-faint-unmod": "unmod+cnn-faint"}
    if not system_path("cnn-faint-unmod", args.sim, args.models).exists():
        names.pop("cnn-faint-unmod")  # no faint-star CNN shipped for this config
    try:
        cases = [EvalCase(names[s], load_system(s, args.sim, args.models), SYSTEMS[s][1], s) for s in names]
    except (EngineError, RtcError, OSError, ValueError) as exc:
        print(f"rtc eval noise: {exc}", file=sys.stderr)
        return 1
    res = noise_propagation(bench, cases, rms_nm=tuple(args.rms), magnitude=args.magnitude, n_draws=args.draws,
                            n_noise=args.noise_draws, progress=not args.quiet)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "noise.json").write_text(json.dumps(res, indent=1))
    print(f"reconstruction noise, {args.sim}, magnitude {args.magnitude:g} (nm rms; response = small-signal gain on "
          "noiseless / noisy frames; referred = noise / noisy response; ratios to unmod+linear)")
    for key, label in (("noise_nm", "noise"), ("response", "response"), ("response_noisy", "response, noisy"),
                       ("noise_referred_nm", "referred")):
        ref = next(r for r in res["cases"] if r["case"] == "unmod+linear")[key]
        print(f"{label + ', working point nm':>27} | " + " | ".join(f"{r['case']:>20}" for r in res["cases"]))
        for i, rms in enumerate(res["working_point_rms_nm"]):
            cells = [f"{r[key][i]:8.3g} ({r[key][i] / max(ref[i], 1e-9):4.2f}x)" for r in res["cases"]]
            print(f"{rms:27.1f} | " + " | ".join(f"{c:>20}" for c in cells))
    print(f"wrote {out / 'noise.json'}")
    return 0


def _rates_text(rates) -> str:
    """Frame rates for a title, 0 / None read as "the config's rate"."""
    return ", ".join(f"{f:g} Hz" if f else "the config's rate" for f in rates)


def _budget(args: argparse.Namespace) -> int:
    from rtc.offline.budget import error_budget, plot_transfer_functions
    from rtc.offline.closed_loop import SYSTEMS, load_system, modal_gain_factors
    from sim_hw import build_bench, load_sim_config

    systems = [s for s in args.systems.split(",") if s]
    if any(s not in SYSTEMS for s in systems) or args.frames - args.settle < 256:
        print("rtc eval budget: --systems from cnn-unmod, linear-mod, linear-unmod; --frames - --settle >= 256",
              file=sys.stderr)
        return 2
    chosen = {}
    if args.gains_from:
        for r in json.loads(Path(args.gains_from).read_text()):
            if r["magnitude"] == args.magnitude:
                chosen[r["system"]] = (r["gain"], r["ho_factor"], r.get("controlled", 1.0),
                                       r.get("frame_rate_hz", 0.0))

    def bench_factory(rate: float):
        def factory(noiseless: bool):
            over: dict = {"photons": {"magnitude": args.magnitude}}
            if noiseless:
                over["camera"] = {"model": "noiseless"}
            if rate:
                over["timing"] = {"frame_rate_hz": rate}
            return build_bench(load_sim_config(args.sim, over), args.seed)
        return factory

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for s in systems:
        gain, ho, cut, rate = chosen.get(s, (args.gain, 1.0, 1.0, 0.0))
        engine = load_system(s, args.sim, args.models)
        print(f"- {s}: gain {gain:g}, high-order factor {ho:g}, modes controlled {cut:g}"
              + (f", {rate:g} Hz" if rate else "") + f" (3 runs of {args.frames} frames)", file=sys.stderr)
        results[s] = error_budget(bench_factory(rate), engine, SYSTEMS[s][1], gain=gain, frames=args.frames,
                                  settle=args.settle, gain_factors=modal_gain_factors(engine.n_modes, ho, cut))
        results[s] |= {"gain": gain, "ho_factor": ho, "controlled": cut, "frame_rate_hz": rate or None}
    keys = ("fitting_nm", "servo_lag_nm", "aliasing_reconstruction_nm", "noise_nm", "total_nm", "measured_total_nm",
            "strehl_long")
    print(f"error budget, {args.sim}, magnitude {args.magnitude:g}, seed {args.seed}, nm rms (Strehl at 1.6 µm)")
    print(f"{'term':<28}" + "".join(f"{s:>16}" for s in systems))
    for k in keys:
        print(f"{k:<28}" + "".join(f"{results[s].get(k, 'diverged')!s:>16}" for s in systems))
    plain = {s: {k: v for k, v in r.items() if k not in ("rtf", "rtf_oracle", "ntf", "theory")}
             for s, r in results.items()}
    (out / "budget.json").write_text(json.dumps({"sim": args.sim, "magnitude": args.magnitude, "seed": args.seed,
                                                 "frames": args.frames, "settle": args.settle, "systems": plain},
                                                indent=1))
    try:
        plot_transfer_functions(results, out / "transfer_functions.png",
                                f"Transfer functions, {args.sim}, magnitude {args.magnitude:g}, seed {args.seed}, "
                                f"{_rates_text(sorted({r['frame_rate_hz'] or 0.0 for r in results.values()}))}, "
                                f"{args.frames - args.settle} frames")
    except ImportError:
        pass
    print(f"wrote {out / 'budget.json'}")
    return 0


def _closed_loop(args: argparse.Namespace) -> int:
    from rtc.offline.closed_loop import (
        SYSTEM_NAMES,
        SweepConfig,
        petal_table,
        plot,
        plot_petals,
        summarise,
        sweep,
        table,
    )

    systems = tuple(s for s in args.systems.split(",") if s)
    bad = [s for s in systems if s not in SYSTEM_NAMES]
    try:
        seeing = tuple(tuple(float(v) for v in item.split(":")) for item in args.seeing)
    except ValueError:
        seeing = ((),)
    try:
        gains_at = tuple((float(m), tuple(float(g) for g in gs.split(",")))
                         for m, gs in (item.split(":") for item in args.gains_at))
    except ValueError:
        gains_at = ((math.nan, ()),)
    bad_gains = any(not gs or math.isnan(m) or min(gs) < 0 for m, gs in gains_at)
    if (bad or any(len(s) not in (2, 3) for s in seeing) or bad_gains or args.frames <= args.settle
            or args.workers < 1 or not all(0.0 < c <= 1.0 for c in args.controlled)
            or not all(f == 0.0 or 1.0 <= f <= 1e5 for f in args.frame_rates)):
        print(f"rtc eval closed-loop: bad arguments (systems {bad or 'ok'}, --seeing R0:WIND[:LWE], "
              "--gains-at MAG:G,G,..., --controlled in (0, 1], --frame-rates 0 or 1-1e5 Hz, --frames > --settle, "
              "--workers >= 1)", file=sys.stderr)
        return 2
    cfg = SweepConfig(sim=args.sim, systems=systems, magnitudes=tuple(args.magnitudes), seeing=seeing,
                      seeds=tuple(args.seeds), gains=tuple(args.gains), gains_at=gains_at,
                      high_order_factors=tuple(args.ho_factors), controlled=tuple(args.controlled),
                      frame_rates=tuple(args.frame_rates),
                      frames=args.frames, settle=args.settle, models_dir=args.models)
    out = Path(args.out)
    try:
        runs = sweep(cfg, out, workers=args.workers, progress=not args.quiet)
    except (RtcError, OSError, ValueError) as exc:
        print(f"rtc eval closed-loop: {exc}", file=sys.stderr)
        return 1
    rows = summarise(runs)
    (out / "closed_loop.json").write_text(json.dumps(rows, indent=1))
    rates = _rates_text(args.frame_rates)
    best = ["loop gain"] + ([f"frame rate ({rates})"] if len(args.frame_rates) > 1 else []) + (
        [f"fraction of modes controlled ({', '.join(f'{c:g}' for c in args.controlled)})"]
        if len(args.controlled) > 1 else [])
    title = (f"Closed loop, {args.sim} config, lockstep"
             + (f" at {rates}" if len(args.frame_rates) == 1 else "")
             + f", {args.frames} frames ({args.settle} settling), seeds {', '.join(map(str, args.seeds))}\n"
             f"best per point of: {'; '.join(best)}")
    petals = any("petal_rms_nm_mean" in r for r in rows)
    try:
        plot(rows, out / "strehl_vs_magnitude.png", title)
        figure = f" and {out / 'strehl_vs_magnitude.png'}"
        if petals:
            plot_petals(rows, out / "petals.png", title + ", ELT-toy petals")
            figure += f" and {out / 'petals.png'}"
    except ImportError:
        figure = " (no PNG: matplotlib not installed)"
    print(table(rows, show_rate=len(args.frame_rates) > 1))
    if petals:
        print(petal_table(rows))
    print(f"wrote {out / 'closed_loop.json'}{figure}")
    return 0


def _linear_case(path: str | None, default_name: str, bench, sim: str, modulated: bool, quiet: bool):
    from engines import load_engine
    from rtc.offline.calibrate import SimBackend, calibrate, save_calibration
    from rtc.offline.sensing import basis_id_of

    target = Path(path) if path else MODELS_DIR / default_name
    if not target.exists():
        if path:  # named explicitly: do not silently replace it
            raise FileNotFoundError(f"{target}: no such linear reconstructor")
        import tempfile

        target = Path(tempfile.mkdtemp(prefix="rtc-eval-")) / default_name
        log.info("no %s shipped: calibrating the %s pyramid on the simulator", default_name,
                 "modulated" if modulated else "unmodulated")
        res = calibrate(SimBackend(bench, modulated), progress=not quiet, extra={"sim": sim})
        save_calibration(target, res, basis_id=basis_id_of(bench, sim))
    return load_engine(target), str(target)


def _dynamic_range(args: argparse.Namespace) -> int:
    from conftree import ConfigError
    from engines import EngineError, load_engine
    from rtc.errors import RtcError
    from rtc.offline.datagen import sim_bench
    from rtc.offline.evaluate import (
        DynamicRangeConfig,
        EvalCase,
        dynamic_range,
        plot_dynamic_range,
        summary_table,
    )

    sim_name = Path(args.sim).stem
    try:
        cfg = DynamicRangeConfig(rms_min_nm=args.rms[0], rms_max_nm=args.rms[1], n_rms=int(args.rms[2]),
                                 magnitudes=tuple(args.magnitudes), n_draws=args.draws, psd_index=args.psd_index,
                                 out_of_band_fraction=args.out_of_band, seed=args.seed)
        bench = sim_bench(args.sim, None, 0)
        cases = []
        if not args.no_cnn:
            model = Path(args.model) if args.model else MODELS_DIR / f"{sim_name}_cnn_fp32.onnx"
            prec = "fp32" if model.suffix == ".onnx" else "auto"  # the fp32 file itself, not the int8 sibling
            cases.append(EvalCase("unmod+cnn", load_engine(model, provider="cpu", precision=prec, spin=False), False,
                                  str(model)))
        eng, src = _linear_case(args.linear_unmod, f"{sim_name}_linear_unmod.npz", bench, args.sim, False, args.quiet)
        cases.append(EvalCase("unmod+linear", eng, False, src))
        eng, src = _linear_case(args.linear_mod, f"{sim_name}_linear_mod.npz", bench, args.sim, True, args.quiet)
        cases.append(EvalCase("mod+linear", eng, True, src))
        result = dynamic_range(bench, cases, cfg, progress=not args.quiet)
    except (ConfigError, EngineError, RtcError, FileNotFoundError, ValueError) as exc:
        print(f"rtc eval dynamic-range: {exc}", file=sys.stderr)
        return 1
    result["sim"] = args.sim
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "dynamic_range.json").write_text(json.dumps(result, indent=1))
    if not args.no_plot:
        plot_dynamic_range(result, out / "dynamic_range.png")
    for mag in result["magnitudes"]:
        print(summary_table(result, mag) + "\n")
    print(f"wrote {out / 'dynamic_range.json'}" + ("" if args.no_plot else f" and {out / 'dynamic_range.png'}"))
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help -> 0, usage error -> 2
        return int(exc.code or 0)
    if args.what == "dynamic-range":
        if args.draws < 1 or args.rms[2] < 2 or not 0 < args.rms[0] < args.rms[1] or math.isnan(args.psd_index):
            print("rtc eval dynamic-range: need --draws >= 1 and --rms MIN MAX N with 0 < MIN < MAX, N >= 2",
                  file=sys.stderr)
            return 2
        return _dynamic_range(args)
    if args.what == "closed-loop":
        return _closed_loop(args)
    if args.what == "budget":
        return _budget(args)
    if args.what == "noise":
        return _noise(args)
    if args.what == "robustness":
        return _robustness(args)
    if args.what == "geometry":
        return _geometry(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
