"""``rtc sim``: run the simulated MagAO-X bench on streams (camera, DM, science camera, truth).

Thin command-line layer over :class:`sim_hw.process.SimProcess`; SIGTERM and SIGINT end the run after the
current frame, with every stream left consistent (never half-written).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from conftree import ConfigError, parse_overrides

from .config import config_names, load_sim_config
from .errors import SimError

__all__ = ["main"]

log = logging.getLogger(__name__)


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc sim", usage="rtc sim [CONFIG] [options]  |  rtc sim m2c [CONFIG] --out PATH.npz",
        description="Run the simulated MagAO-X bench: writes the camera, science and truth streams and applies "
                    "the DM stream (created flat if missing). 'rtc sim m2c CONFIG --out PATH' writes the "
                    "config's modes-to-command matrix (a loop config's dm.m2c) instead; see rtc sim m2c --help.",
        epilog="environment: MILK_SHM_DIR (stream directory), UPWFS_CACHE_DIR (modal-basis cache), "
               "UPWFS_SIM_THREADS (threads over the modulation points, default 1; same frames), "
               "RTC_LOG_LEVEL. Shipped configs: " + ", ".join(config_names()),
    )
    p.add_argument("config", nargs="?", default="small", help="config name or TOML path (default: small)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: one frame per DM update, exact loop timing; realtime: wall-clock cadence")
    p.add_argument("--seed", type=int, default=None, help="seed of screens and noise (default: config's)")
    mod = p.add_mutually_exclusive_group()
    mod.add_argument("--modulated", dest="modulated", action="store_true", default=None,
                     help="modulated pyramid (radius wfs.modulation_lambda_over_d)")
    mod.add_argument("--unmodulated", dest="modulated", action="store_false", help="unmodulated pyramid")
    p.add_argument("--magnitude", type=float, default=None, help="guide-star magnitude (default: config's)")
    p.add_argument("--frames", type=int, default=None, help="stop after N frames")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds of simulated time")
    p.add_argument("--no-truth", action="store_true", help="do not write the simtruth stream")
    p.add_argument("--settle", type=int, default=0, metavar="N",
                   help="start the science camera's long exposure at frame N (the loop's convergence left out)")
    p.add_argument("--summary", metavar="PATH", help="at the end, write the run's summary (on-axis long-exposure "
                   "Strehl, pointing, tip-tilt and high-order residuals from --settle on, and the conditions) as "
                   "JSON to PATH")
    p.add_argument("--wait-reader", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for camera readers before the first frame")
    p.add_argument("--readers", type=int, default=1, metavar="N",
                   help="with --wait-reader: how many camera readers to wait for (default 1)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set atmosphere.r0_m=0.12 (repeatable; TOML literal)")
    return p




def _build_m2c_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc sim m2c",
        description="Write the modes-to-command matrix of a simulator config, the file a loop config's dm.m2c "
                    "names: (n_act*n_act, n_modes) float32, µm of DM surface per nm of modal coefficient, with "
                    "the basis id the config's models carry (rtc run refuses an M2C of another basis).",
        epilog="example: rtc sim m2c small --out engines/models/small_m2c.npz (the shipped one). "
               "environment: UPWFS_CACHE_DIR (modal-basis cache). Shipped configs: " + ", ".join(config_names()))
    p.add_argument("config", nargs="?", default="small", help="config name or TOML path (default: small)")
    p.add_argument("--out", required=True, help="output .npz (keys m2c, basis_id, config, n_act)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value (as for rtc sim; the basis depends on telescope, dm, modes)")
    return p


def m2c_main(argv: list[str]) -> int:
    """``rtc sim m2c CONFIG --out PATH``; returns 0 ok, 1 failure, 2 usage or config error."""
    args = _build_m2c_parser().parse_args(argv)
    if not args.out.endswith(".npz"):
        print(f"rtc sim m2c: --out {args.out!r} must end in .npz", file=sys.stderr)
        return 2
    try:
        cfg = load_sim_config(args.config, parse_overrides(args.set))
        from .simbench import build_bench

        modes = build_bench(cfg).modes
    except ConfigError as exc:
        print(f"rtc sim m2c: config error: {exc}", file=sys.stderr)
        return 2
    import numpy as np

    n_act = modes.dm.n_act
    try:
        np.savez(args.out, m2c=modes.m2c.astype(np.float32), basis_id=np.array(modes.basis_id),
                 config=np.array(cfg.name), n_act=np.array(n_act))
    except OSError as exc:
        print(f"rtc sim m2c: cannot write {args.out}: {exc}", file=sys.stderr)
        return 1
    print(f"{args.out}: M2C of {cfg.name!r}, {n_act}x{n_act} actuators x {modes.n_modes} modes, "
          f"basis {modes.basis_id}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``rtc sim``; returns 0 ok, 1 failure, 2 usage."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "m2c":
        return m2c_main(argv[1:])
    args = _build_parser().parse_args(argv)
    if args.frames is not None and args.frames < 1:
        print("rtc sim: --frames must be >= 1", file=sys.stderr)
        return 2
    if args.settle < 0 or (args.frames is not None and args.settle >= args.frames):
        print(f"rtc sim: --settle must be >= 0 and below --frames, got {args.settle}", file=sys.stderr)
        return 2
    try:
        cfg = load_sim_config(args.config, parse_overrides(args.set))
    except ConfigError as exc:
        print(f"rtc sim: config error: {exc}", file=sys.stderr)
        return 2
    from .process import SimProcess  # streams only when actually running

    try:
        proc = SimProcess(cfg, clock=args.clock, seed=args.seed, modulated=args.modulated,
                          magnitude=args.magnitude, truth=not args.no_truth, wait_reader_s=args.wait_reader,
                          wait_readers=args.readers, settle=args.settle)
    except ConfigError as exc:
        print(f"rtc sim: config error: {exc}", file=sys.stderr)
        return 2
    old = {s: signal.signal(s, proc.request_stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        log.info("rtc sim: %s, %s clock, %s sensor", cfg.name, args.clock,
                 "modulated" if proc.modulated else "unmodulated")
        stats = proc.run(frames=args.frames, duration_s=args.duration)
    except (SimError, OSError) as exc:
        print(f"rtc sim: {exc}", file=sys.stderr)
        return 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    log.info("rtc sim: done: %d frames (%.3f s simulated) in %.1f s wall; DM updates %d, timeouts %d, "
             "overruns %d, late commands %d, DM stream incidents %d", stats.frames, stats.sim_s, stats.wall_s,
             stats.dm_updates, stats.dm_timeouts, stats.overruns, stats.late_commands, stats.dm_problems)
    if args.summary:
        import json

        summary = proc.summary(stats)
        Path(args.summary).write_text(json.dumps(summary, indent=1) + "\n")
        log.info("rtc sim: on-axis long-exposure Strehl %.4f over %d frames from frame %d (summary: %s)",
                 summary["strehl_long"], summary["frames"], args.settle, args.summary)
    return 0
