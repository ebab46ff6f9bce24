"""``rtc eval``: the science evaluations of the reconstructors (see ``rtc eval --help``).

Subcommands: ``dynamic-range`` (open-loop relative error vs input rms, :mod:`rtc.offline.eval_open_loop`),
``closed-loop`` (Strehl vs magnitude, seeing and seed, gains optimised, :mod:`rtc.offline.eval_sweeps`),
``budget`` (error budget and transfer functions, :func:`rtc.offline.budget.run_budget`), ``noise`` (noise
propagation), ``robustness`` (misregistration, pupil shift, NCPA) and ``geometry`` (light and noise per pupil
margin and crop border). Each handler parses, calls the one library function that does the work and returns an
:class:`rtc.offline.eval_report.EvalReport`, prints its table and saves its JSON (and figures). Exit status 0 ok,
1 failure, 2 usage (bad arguments are found by the library function before any work).

Example::

    rtc eval dynamic-range --sim small --out /tmp/dr
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

__all__ = ["main"]

DYNAMIC_RANGE_HELP = (
    "Relative reconstruction error (residual rms / input rms) against input rms, for unmodulated+CNN, "
    "unmodulated+linear and modulated+linear, per guide-star magnitude. The defaults are the shipped models in "
    "engines/models/; a missing shipped linear file is calibrated on the fly on the simulator, a missing CNN is an "
    "error unless --no-cnn. Writes OUT/dynamic_range.json and OUT/dynamic_range.png.")


def _psd_index(text: str) -> float:
    from rtc.offline.evaluate import KOLMOGOROV

    if text.lower() == "kolmogorov":
        return KOLMOGOROV
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a number or 'kolmogorov'") from None


def _shared(p: argparse.ArgumentParser, *, out: str | None = None, systems: str | None = None,
            frames: int | None = None, models: bool = False, workers: bool = False) -> None:
    """The options several subcommands share, with this subcommand's defaults (None / False: it has none)."""
    p.add_argument("--sim", default="small", help="simulator config name or TOML path (default small)")
    if systems is not None:
        p.add_argument("--systems", default=systems, help="comma list of cnn-unmod, linear-mod, linear-unmod, "
                       f"cnn-faint-unmod (default {systems})")
    if frames is not None:
        p.add_argument("--frames", type=int, default=frames, help=f"frames per run (default {frames})")
        p.add_argument("--settle", type=int, default=500, help="frames before the long exposure (default 500)")
    if models:
        p.add_argument("--models", default="", help="models folder (default engines/models)")
    if workers:
        p.add_argument("--workers", type=int, default=2, help="local processes, or with --dask the local Dask "
                       "workers (default 2)")
        p.add_argument("--dask", action="store_true", help="run the units on a Dask LocalCluster on this machine "
                       "(--workers processes, 1 thread each); needs the optional extra: pip install .[dask]")
        p.add_argument("--scheduler", default="", metavar="ADDRESS",
                       help="run the units on an existing Dask cluster: its scheduler address (tcp://host:8786) "
                       "or scheduler file (.json). On SLURM / PBS / SGE / LSF start one with dask-jobqueue "
                       "(e.g. SLURMCluster(...).scale(jobs=N), pass its scheduler_address) or dask-mpi; workers need "
                       "this package and the models at the same paths, records are written here (resumable)")
    if out is not None:
        p.add_argument("--out", default=out, help=f"output directory (default ./{out})")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def _dynamic_range_parser(sub) -> None:
    d = sub.add_parser("dynamic-range", help="relative reconstruction error vs input rms (PNG + JSON)",
                       description=DYNAMIC_RANGE_HELP)
    _shared(d, out="dynamic_range")
    d.add_argument("--model", help="CNN .onnx (default engines/models/<sim>_cnn_fp32.onnx)")
    d.add_argument("--linear-unmod", help="unmodulated linear .npz (default engines/models/<sim>_linear_unmod.npz)")
    d.add_argument("--linear-mod", help="modulated linear .npz (default engines/models/<sim>_linear_mod.npz)")
    d.add_argument("--no-cnn", action="store_true", help="evaluate the linear reconstructors only")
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


def _closed_loop_parser(sub) -> None:
    c = sub.add_parser("closed-loop", help="Strehl vs guide-star magnitude, seeing and seed (gains optimised)",
                       description="Closed-loop sweeps in lockstep simulated time; each point's loop gain is "
                       "optimised (and the modulated baseline's high-order gain factor). --systems also takes "
                       "cnn-pair-unmod (the bright/faint pair: the CNN the daemon's flux switch runs at that "
                       "magnitude, threshold from rtc/configs/<sim>_cnn.toml). Resumable: runs already in OUT/runs "
                       "are kept. Statistics: with --tune-seeds and --report-seeds the settings are chosen on the "
                       "tuning seeds and only the held-out seeds are reported (mean +- standard error with n, and "
                       "paired differences per seed); without them the seeds of --seeds both choose and report.")
    _shared(c, out="closed_loop", systems="cnn-unmod,linear-mod,linear-unmod", frames=2000, models=True,
            workers=True)
    c.add_argument("--magnitudes", type=float, nargs="+", default=[4.0, 8.0, 10.0, 12.0, 14.0])
    c.add_argument("--seeing", nargs="+", default=["0.16:1"], metavar="R0:WIND[:LWE]",
                   help="r0 at 500 nm (m), wind-speed scale and optionally the low-wind-effect petal piston rms "
                   "(nm, ELT toy only) (default 0.16:1)")
    c.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="seeds that both choose each point's setting and are reported (in-sample; default 1 2)")
    c.add_argument("--tune-seeds", type=int, nargs="+", default=[], metavar="SEED",
                   help="held-out statistics: every setting runs on these seeds, the best mean long-exposure "
                   "Strehl picks each point's setting (e.g. 1 2 3 4); needs --report-seeds")
    c.add_argument("--report-seeds", type=int, nargs="+", default=[], metavar="SEED",
                   help="held-out seeds, none of them a tuning seed (e.g. 5 6 7 8 9 10 11 12): only each point's "
                   "chosen setting runs on them, and they alone are reported (mean, s.e., n, paired differences)")
    c.add_argument("--pairs", nargs="+", default=[], metavar="A:B",
                   help="system pairs whose per-seed Strehl differences A - B are reported with mean and s.e. "
                   "(default: every system against linear-mod, when it runs), e.g. cnn-pair-unmod:linear-mod")
    c.add_argument("--gains", type=float, nargs="+", default=[0.2, 0.35, 0.5, 0.7])
    c.add_argument("--gains-at", nargs="+", default=[], metavar="MAG:G,G,...",
                   help="gains tried at one magnitude instead of --gains, e.g. 4:0.7,0.9 14:0.05,0.1")
    c.add_argument("--ho-factors", type=float, nargs="+", default=[1.0, 1.5],
                   help="high-order gain factors tried for linear + modulated (default 1 1.5)")
    c.add_argument("--controlled", type=float, nargs="+", default=[1.0], metavar="F",
                   help="fractions of the modes controlled, tried for every system: the first F x n modes "
                   "(lowest spatial frequencies) keep their gain, the rest get 0 (default 1: all)")
    c.add_argument("--mmse", type=float, nargs="+", default=[0.0], metavar="A",
                   help="regularisations tried for the linear systems: an MMSE-style reconstructor assuming a "
                   "noise-to-signal ratio A against the turbulence's modal variance (default 0: the shipped "
                   "least-squares one)")
    c.add_argument("--frame-rates", type=float, nargs="+", default=[0.0], metavar="HZ",
                   help="WFS frame rates tried for every system (default 0: the sim config's); --frames and "
                   "--settle stay frame counts")


def _budget_parser(sub) -> None:
    b = sub.add_parser("budget", help="error budget (fitting, servo-lag, aliasing, noise) and transfer functions",
                       description="For each system, three lockstep runs on the same turbulence (oracle sensor, "
                       "noiseless camera, noisy camera) split the residual into fitting, servo-lag, aliasing + "
                       "reconstruction and noise, and give the measured rejection and noise transfer functions "
                       "against the integrator theory.")
    _shared(b, out="budget", systems="cnn-unmod,linear-mod", frames=3000, models=True)
    b.add_argument("--magnitude", type=float, default=8.0)
    b.add_argument("--seed", type=int, default=1)
    b.add_argument("--gain", type=float, default=0.4, help="loop gain when --gains-from does not give one")
    b.add_argument("--gains-from", help="closed_loop.json of `rtc eval closed-loop`: its best gain per system")
    b.add_argument("--predictor", action="store_true", help="each system also with the daemon's predictive "
                   "control (fitted at frame --settle - 100 on the pseudo-open loop before): its servo-lag term")
    b.add_argument("--wind", type=float, default=0.0, metavar="M_S",
                   help="every turbulence layer at this speed, m/s (default: the config's profile)")


def _noise_parser(sub) -> None:
    n = sub.add_parser("noise", help="noise propagation of each reconstructor against its working point",
                       description="Reconstruction noise (nm rms) at a guide-star magnitude for wavefronts of given "
                       "rms (the residual the loop works at): CNN vs both linear reconstructors. A case whose file "
                       "is missing from --models is an error, but the faint-star CNN is optional.")
    _shared(n, out="noise", models=True)
    n.add_argument("--magnitude", type=float, default=11.0)
    n.add_argument("--rms", type=float, nargs="+", default=[0.0, 20.0, 50.0, 100.0, 150.0])
    n.add_argument("--draws", type=int, default=6)
    n.add_argument("--noise-draws", type=int, default=8)


def _geometry_parser(sub) -> None:
    g = sub.add_parser("geometry", help="light on the engine and linear noise per pupil margin and crop border",
                       description="Per pupil margin (simulator wfs.pupil_margin_px) and engine crop border "
                       "(zero frame inside each crop), per pyramid: the fraction of the photons on the detector and "
                       "on the engine (noiseless flat frame), and the noise of that geometry's own linear "
                       "reconstructor at --magnitude (nm rms over the modes, noisy flat frames).")
    _shared(g)
    g.add_argument("--margins", type=int, nargs="+", default=[2, 3, 4], help="pupil margins, px (default 2 3 4)")
    g.add_argument("--borders", type=int, nargs="+", default=[2, 1, 0], help="crop borders, px (default 2 1 0)")
    g.add_argument("--magnitude", type=float, default=10.0, help="guide-star magnitude (default 10)")
    g.add_argument("--draws", type=int, default=200,
                   help="noisy frames per case (default 200; 0: light fractions only, no calibration)")
    g.add_argument("--json", metavar="PATH", help="write the rows (one object per case) here")


def _robustness_parser(sub) -> None:
    r = sub.add_parser("robustness", help="Strehl under DM misregistration, WFS pupil shift and NCPA, per system",
                       description="Closed loop at one magnitude with one perturbation at a time: DM grid shift "
                       "(actuator pitches) and rotation (degrees), WFS pupil shift on the detector (pixels), and a "
                       "static science-path NCPA (nm rms) compensated by the controller's zeropoint; reconstructors, "
                       "basis and M2C stay nominal. Resumable: runs already in OUT/runs are kept.")
    _shared(r, out="robustness", systems="cnn-unmod,linear-mod,linear-unmod", frames=2000, models=True,
            workers=True)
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
    r.add_argument("--json", help="table as JSON (default OUT/robustness.json)")
    r.add_argument("--png", help="figure (default OUT/robustness.png)")


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rtc eval", description="Evaluations of the reconstructors, open and closed "
                                "loop.", epilog="environment: RTC_LOG_LEVEL (default INFO)")
    sub = p.add_subparsers(dest="what", required=True)
    for add in (_dynamic_range_parser, _closed_loop_parser, _budget_parser, _noise_parser, _geometry_parser,
                _robustness_parser):
        add(sub)
    return p


def _dynamic_range(a: argparse.Namespace):
    from rtc.offline.eval_open_loop import run_dynamic_range

    return run_dynamic_range(a.sim, a.out, rms=a.rms, magnitudes=a.magnitudes, draws=a.draws,
                             psd_index=a.psd_index, out_of_band=a.out_of_band, seed=a.seed, model=a.model,
                             linear_unmod=a.linear_unmod, linear_mod=a.linear_mod, cnn=not a.no_cnn,
                             plot=not a.no_plot, progress=not a.quiet)


def _backend(a: argparse.Namespace):
    from rtc.offline.runs import Backend

    return Backend(workers=a.workers, dask=a.dask, scheduler=a.scheduler)


def _closed_loop(a: argparse.Namespace):
    from rtc.offline.closed_loop import SweepConfig
    from rtc.offline.eval_report import EvalUsageError, split_systems
    from rtc.offline.eval_sweeps import (
        parse_gains_at,
        parse_pairs,
        parse_seeing,
        run_closed_loop,
    )

    held_out = bool(a.tune_seeds or a.report_seeds)
    if held_out and a.seeds is not None:
        raise EvalUsageError("--seeds, or --tune-seeds with --report-seeds, not both")
    # held out: the config records every seed that ran, tuning seeds first
    seeds = tuple(dict.fromkeys(a.tune_seeds + a.report_seeds)) if held_out else tuple(a.seeds or (1, 2))
    cfg = SweepConfig(sim=a.sim, systems=split_systems(a.systems), magnitudes=tuple(a.magnitudes),
                      seeing=parse_seeing(a.seeing), seeds=seeds, gains=tuple(a.gains),
                      gains_at=parse_gains_at(a.gains_at), high_order_factors=tuple(a.ho_factors),
                      controlled=tuple(a.controlled), frame_rates=tuple(a.frame_rates), mmse=tuple(a.mmse),
                      frames=a.frames,
                      settle=a.settle, models_dir=a.models, tune_seeds=tuple(a.tune_seeds),
                      report_seeds=tuple(a.report_seeds), pairs=parse_pairs(a.pairs))
    return run_closed_loop(cfg, a.out, progress=not a.quiet, backend=_backend(a))


def _budget(a: argparse.Namespace):
    from rtc.offline.budget import run_budget

    return run_budget(a.sim, a.out, systems=a.systems, magnitude=a.magnitude, seed=a.seed, gain=a.gain,
                      gains_from=a.gains_from, frames=a.frames, settle=a.settle, models=a.models,
                      progress=not a.quiet, predictor=a.predictor, wind_m_s=a.wind)


def _noise(a: argparse.Namespace):
    from rtc.offline.eval_open_loop import run_noise

    return run_noise(a.sim, a.out, magnitude=a.magnitude, rms=a.rms, draws=a.draws, noise_draws=a.noise_draws,
                     models=a.models, progress=not a.quiet)


def _geometry(a: argparse.Namespace):
    from rtc.offline.eval_open_loop import run_geometry

    return run_geometry(a.sim, margins=a.margins, borders=a.borders, magnitude=a.magnitude, draws=a.draws,
                        json_path=a.json, progress=not a.quiet)


def _robustness(a: argparse.Namespace):
    from rtc.offline.eval_report import split_systems
    from rtc.offline.eval_sweeps import run_robustness
    from rtc.offline.robustness import RobustnessConfig

    cfg = RobustnessConfig(sim=a.sim, systems=split_systems(a.systems), magnitude=a.magnitude, seeds=tuple(a.seeds),
                           gains=tuple(a.gains), dm_shift=tuple(a.dm_shifts), dm_rotation=tuple(a.rotations),
                           wfs_shift=tuple(a.wfs_shifts), ncpa=tuple(a.ncpa), ncpa_index=a.ncpa_index,
                           og_compensation=a.og_compensation, og_iterations=a.og_iterations, og_eps_nm=a.og_eps,
                           og_maps=a.og_maps, og_noisy=a.og_noisy, og_tracking=a.og_tracking,
                           track_probes=a.track_probes, track_amplitude_nm=a.track_amplitude,
                           track_window=a.track_window, frames=a.frames, settle=a.settle, models_dir=a.models)
    return run_robustness(cfg, a.out, json_path=a.json, png=a.png, progress=not a.quiet, backend=_backend(a))


HANDLERS: dict[str, Callable] = {"dynamic-range": _dynamic_range, "closed-loop": _closed_loop, "budget": _budget,
                                 "noise": _noise, "geometry": _geometry, "robustness": _robustness}


def main(argv: list[str] | None = None) -> int:
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help -> 0, usage error -> 2
        return int(exc.code or 0)
    from conftree import ConfigError
    from engines import EngineError
    from rtc.errors import RtcError
    from rtc.offline.eval_report import EvalUsageError

    try:
        report = HANDLERS[args.what](args)
    except EvalUsageError as exc:
        print(f"rtc eval {args.what}: {exc}", file=sys.stderr)
        return 2
    except (ConfigError, EngineError, RtcError, OSError, ValueError) as exc:
        print(f"rtc eval {args.what}: {exc}", file=sys.stderr)
        return 1
    print(report.text)
    wrote = report.save()
    if wrote:
        print(wrote)
    return 0


if __name__ == "__main__":
    sys.exit(main())
