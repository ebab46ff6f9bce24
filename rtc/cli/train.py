"""``rtc train [CONFIG]``: simulated training data -> linear calibration -> CNN training -> ONNX export.

Where it sits: parses the command line, loads :mod:`rtc.offline.train_config`, joins torchrun's process group
when launched by it (:func:`engines.training.distributed.init`; none without ``WORLD_SIZE``), runs
:func:`rtc.offline.train.run_training` and, with ``--ship DIR``, :func:`rtc.offline.ship.ship` (rank 0 only).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import Any

from conftree import ConfigError
from rtc.offline.train_config import DEFAULT_CONFIG, load_train_config
from rtc.paths import SOURCE_ROOT

__all__ = ["main"]


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc train",
        description="Generate simulated training data, calibrate the linear reconstructors, train the CNN "
        "(relative-RMS loss) and export it to ONNX FP32/FP16. Every stage resumes.",
        epilog="environment: RTC_LOG_LEVEL (default INFO), UPWFS_CACHE_DIR (modal-basis cache). Several "
        "processes: torchrun --nproc-per-node N -m rtc.cli train ... (one GPU or a share of the CPU cores each; "
        "train.batch_size stays the global batch; see the README).",
    )
    p.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG),
                   help=f"training config TOML (default {DEFAULT_CONFIG.relative_to(SOURCE_ROOT)})")
    p.add_argument("--out", help="run directory (default: the config's out_dir)")
    p.add_argument("--workers", type=int, help="data-generation processes (default: the config's, 2)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set train.epochs=2 (repeatable)")
    p.add_argument("--fresh", action="store_true", help="discard checkpoints instead of resuming")
    p.add_argument("--ship", metavar="DIR", help="copy the models into DIR as <name>_* and write <name>_models.json")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--dist-backend", choices=("auto", "gloo", "nccl"), default="auto",
                   help="under torchrun: auto = NCCL when training on GPUs, else gloo")
    p.add_argument("--dist-timeout", type=float, default=3600.0, metavar="S",
                   help="under torchrun: seconds a rank waits for the others (e.g. for rank 0's calibration)")
    return p


def main(argv: list[str] | None = None, *, bench_factory: Any = None) -> int:
    """``bench_factory`` (Python callers only): stand-in simulated bench, see :func:`run_training`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = _build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help -> 0, usage error -> 2
        return int(exc.code or 0)
    sets = list(args.set)
    if args.workers is not None:
        sets.append(f"workers={args.workers}")
    try:
        cfg = load_train_config(args.config, sets)
    except ConfigError as exc:
        print(f"rtc train: {exc}", file=sys.stderr)
        return 2
    from engines import EngineError
    from engines.training.distributed import exit_rank, init, shutdown
    from rtc.errors import RtcError
    from rtc.offline.ship import ship
    from rtc.offline.train import run_training

    try:
        ctx = init(cfg.train.device, backend=args.dist_backend, timeout_s=args.dist_timeout)
    except (ValueError, RuntimeError) as exc:
        print(f"rtc train: {exc}", file=sys.stderr)
        return 2
    who = f"rtc train (rank {ctx.rank}/{ctx.world_size})" if ctx.enabled else "rtc train"
    if not ctx.is_main:
        logging.getLogger().setLevel(logging.WARNING)  # rank 0 reports the stages
    try:
        summary = run_training(cfg, out_dir=args.out, fresh=args.fresh, progress=not args.quiet,
                               bench_factory=bench_factory, dist=ctx)
        if args.ship and ctx.is_main:
            canonical = f"rtc train {args.config} --fresh --ship {args.ship}"
            ran_as = ("" if not ctx.enabled else f"torchrun ({ctx.world_size} processes) ") + "rtc train " + \
                " ".join(argv)
            ship(summary, args.ship, cfg.name, canonical, ran_as=ran_as, progress=not args.quiet)
        ctx.barrier()  # every rank done before any tears its gloo pairs down
    except (RtcError, EngineError, ConfigError, OSError, ValueError, RuntimeError) as exc:
        print(f"{who}: {exc}", file=sys.stderr)
        return 1
    finally:
        shutdown(ctx)
    if not ctx.is_main:
        return exit_rank(ctx, 0)
    brief = {"out_dir": summary["out_dir"], "data_hash": summary["data"]["hash"],
             "val_rel_rms_linear_only": summary["train"]["val_loss_initial"],
             "val_rel_rms_best": summary["train"]["best_val_loss"], "best_epoch": summary["train"]["best_epoch"],
             "export_errors": summary["export"]["errors"], "files": summary["export"]["files"],
             "world_size": summary["train"]["world_size"], "timings_s": summary["timings_s"]}
    print(json.dumps(brief, indent=1))
    return exit_rank(ctx, 0)



if __name__ == "__main__":
    sys.exit(main())
