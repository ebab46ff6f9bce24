"""``rtc train [CONFIG]``: simulated training data -> linear calibration -> CNN training -> ONNX export.

Where it sits: the orchestration of the training side. Stages (each resumable, each timed in the summary):

1. ``data``: :func:`rtc.datagen.generate_dataset` into ``<out>/data`` (valid chunks are kept on a rerun);
2. ``calibrate``: push-pull on the unmodulated pyramid with the dataset's own preprocessing constants ->
   ``<out>/linear_unmod.npz`` (the CNN's linear path ``R``, and the unmod+linear baseline); the modulated
   baseline ``<out>/linear_mod.npz`` too when ``calibration.modulated_baseline``;
3. ``train``: :func:`engines.training.train` (relative-RMS loss, validation split, checkpoints, resume) into
   ``<out>/checkpoints``; epoch 0 in its history is the linear reconstructor alone;
4. ``export``: best checkpoint -> ``<out>/export/model_fp32.onnx`` and ``model_fp16.onnx`` with ORT-vs-torch
   and FP16-vs-FP32 validation on held-out frames;
5. ``summary``: ``<out>/summary.json`` (also printed). ``--ship DIR`` copies the models into DIR as
   ``<name>_cnn_fp32.onnx``, ``<name>_cnn_fp16.onnx``, ``<name>_linear_unmod.npz``, ``<name>_linear_mod.npz``,
   runs the dynamic-range evaluation and writes ``<name>_models.json`` (metrics + the reproducing command).

Config: a TOML file of :class:`TrainRunConfig` (``rtc/configs/train_small.toml`` is the default); ``--set
train.epochs=2`` overrides one dotted key. Relative ``out_dir`` is relative to the current directory.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from conftree import ConfigError, bounds
from engines.training.trainer import TrainConfig
from rtc.datagen import DatagenConfig

__all__ = ["TrainRunConfig", "run_training", "main"]

log = logging.getLogger(__name__)

DEFAULT_CONFIG = Path(__file__).with_name("configs") / "train_small.toml"


@dataclass(frozen=True)
class SimSection:
    """``[sim]``: which simulated bench makes the data."""

    name: str = "small"
    """sim_hw config name or TOML path."""
    seed: int = field(default=0, metadata=bounds(0))
    """Bench seed (atmosphere/noise streams; the optics do not depend on it)."""


@dataclass(frozen=True)
class CalibrationSection:
    """``[calibration]``: the linear reconstructors."""

    cutoff: float = field(default=1e-3, metadata=bounds(0.0, 1.0, lo_open=True))
    """Relative truncated-SVD cutoff."""
    amplitude_nm: float = field(default=0.0, metadata=bounds(0.0))
    """Push-pull amplitude, nm OPD; 0 = per-sensor default (0.01 rad unmodulated, 0.03 rad modulated)."""
    modulated_baseline: bool = True
    """Also calibrate the modulated pyramid (the mod+linear baseline)."""


@dataclass(frozen=True)
class ModelSection:
    """``[model]``: the CNN (engines.training.CnnReconstructor)."""

    rank: int = field(default=0, metadata=bounds(0))
    """Low-rank linear path; 0 keeps R exactly (right for the small config: 140 x 1600 is cheap)."""
    rank_samples: int = field(default=2000, metadata=bounds(1))
    """Training frames used to choose the low-rank subspace (when rank > 0)."""
    widths: tuple[int, ...] = (8, 16, 32, 64)
    """U-Net channels per level (len - 1 stride-2 downsamplings; P must divide by 2^(len-1))."""
    head_level: int = field(default=1, metadata=bounds(0))
    """Decoder level the dense head reads (0 = full resolution)."""
    head_channels: int = field(default=16, metadata=bounds(1))
    """Channels of the 1x1 conv before the dense head."""
    residual_scale_nm: float = field(default=10.0, metadata=bounds(0.0, lo_open=True))


@dataclass(frozen=True)
class ExportSection:
    """``[export]``: ONNX files."""

    fp16: bool = True
    int8: bool = False
    n_validation_frames: int = field(default=256, metadata=bounds(1))
    """Frames (from the dataset's last chunk) for the ORT/FP16 validation."""


@dataclass(frozen=True)
class TrainRunConfig:
    """The whole ``rtc train`` config."""

    name: str = "small"
    """Prefix of the shipped files (``<name>_cnn_fp16.onnx``...)."""
    out_dir: str = "runs/train_small"
    """Run directory (data, checkpoints, export, summary)."""
    workers: int = field(default=2, metadata=bounds(1, 256))
    """Data-generation processes."""
    sim: SimSection = field(default_factory=SimSection)
    data: DatagenConfig = field(default_factory=DatagenConfig)
    calibration: CalibrationSection = field(default_factory=CalibrationSection)
    model: ModelSection = field(default_factory=ModelSection)
    train: TrainConfig = field(default_factory=TrainConfig)
    export: ExportSection = field(default_factory=ExportSection)


def load_train_config(path: str | Path, sets: list[str] | None = None) -> TrainRunConfig:
    """Read a TrainRunConfig TOML; ``sets`` are ``dotted.key=TOML-value`` overrides.

    Raises
    ------
    conftree.ConfigError
        Unknown key, bad value or malformed ``--set``.
    """
    import conftree

    overrides = conftree.parse_overrides(sets or [])
    return conftree.load(TrainRunConfig, path, overrides)


def _stage(timings: dict, name: str, t0: float) -> float:
    now = time.perf_counter()
    timings[name] = round(now - t0, 2)
    log.info("stage %s done in %.1f s", name, now - t0)
    return now


def run_training(cfg: TrainRunConfig, *, out_dir: str | Path | None = None, fresh: bool = False,
                 progress: bool = True, bench_factory: Any = None) -> dict[str, Any]:
    """Run all stages; returns (and writes) the summary.

    Parameters
    ----------
    cfg : TrainRunConfig
    out_dir : path, optional
        Overrides ``cfg.out_dir``.
    fresh : bool
        Discard checkpoints (and a dataset of a different config) instead of resuming.
    progress : bool
        Progress bars / trainer lines on stderr.
    bench_factory : callable, optional
        ``factory(sim, overrides, seed) -> bench`` (tests); default sim_hw.

    Returns
    -------
    dict
        The summary (also ``<out>/summary.json``).
    """
    import numpy as np

    from engines import ModelMetadata, PreprocessParams, load_engine
    from engines.training import CnnReconstructor, ChunkDataset, export_onnx, load_checkpoint, train
    from rtc.calibrate import SimBackend, calibrate, code_version, input_valid_mask, save_calibration
    from rtc.datagen import generate_dataset, sim_bench

    factory = bench_factory or sim_bench
    out = Path(out_dir or cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t = t_start = time.perf_counter()

    manifest = generate_dataset(out / "data", cfg.data, sim=cfg.sim.name, workers=cfg.workers, overwrite=fresh,
                                progress=progress, bench_factory=factory)
    t = _stage(timings, "data", t)

    params = PreprocessParams.from_dict(manifest["preprocess"])
    bench = factory(cfg.sim.name, None, cfg.sim.seed)
    amp = cfg.calibration.amplitude_nm or None
    linear = {}
    for modulated in (False, True) if cfg.calibration.modulated_baseline else (False,):
        # the unmodulated R must use the training data's constants; the modulated one gets its own reference
        res = calibrate(SimBackend(bench, modulated), amplitude_nm=amp, cutoff=cfg.calibration.cutoff,
                        preprocess=None if modulated else params, progress=progress,
                        extra={"sim": cfg.sim.name})
        key = "mod" if modulated else "unmod"
        path = save_calibration(out / f"linear_{key}.npz", res, basis_id=manifest["basis_id"])
        linear[key] = {"file": str(path), "n_kept": res.n_kept, "amplitude_nm": res.amplitude_nm,
                       "condition_number": float(res.singular_values[0] / res.singular_values[res.n_kept - 1])}
        if not modulated:
            unmod = res
    t = _stage(timings, "calibrate", t)

    shape = tuple(manifest["input_shape"])
    mask = input_valid_mask(shape, params.border)
    R = unmod.control_matrix[:, mask.ravel()]
    ds = ChunkDataset(out / "data")
    m = cfg.model
    x_samples = None
    if m.rank:
        x_samples = np.asarray(ds.chunks[0][0][: m.rank_samples])
    model = CnnReconstructor(shape, R, mask, rank=m.rank or None, x_samples=x_samples, widths=m.widths,
                             head_level=m.head_level, head_channels=m.head_channels,
                             residual_scale_nm=m.residual_scale_nm)
    meta = ModelMetadata(input_shape=shape, n_modes=int(manifest["n_modes"]), basis_id=manifest["basis_id"],
                         training_data_hash=manifest["hash"], code_version=code_version(), precision="fp32",
                         kind="cnn", preprocess=params,
                         extra={"sim": cfg.sim.name, "n_samples": manifest["n_samples"],
                                "linear_path": "exact R" if not m.rank else f"rank {m.rank}"})
    ckpt_dir = out / "checkpoints"
    if fresh and ckpt_dir.exists():
        shutil.rmtree(ckpt_dir)
    train_summary = train(model, ds, cfg.train, ckpt_dir, metadata=meta, resume=not fresh,
                          progress=sys.stderr if progress else None)
    t = _stage(timings, "train", t)

    best, best_meta, _ = load_checkpoint(train_summary["checkpoint_best"])
    x_last, _ = ds.chunks[-1]
    x_val = np.array(x_last[-cfg.export.n_validation_frames:], dtype=np.float32)  # a writable copy
    report = export_onnx(best, best_meta or meta, out / "export", x_val=x_val, fp16=cfg.export.fp16,
                         int8=cfg.export.int8)
    for prec, path in report["files"].items():
        load_engine(path, provider="cpu", spin=False)  # the daemon's loader must accept what we wrote
    t = _stage(timings, "export", t)
    timings["total"] = round(t - t_start, 2)

    summary = {
        "config": _plain(cfg),
        "out_dir": str(out),
        "data": {"dir": str(out / "data"), "n_samples": manifest["n_samples"], "hash": manifest["hash"],
                 "basis_id": manifest["basis_id"], "n_modes": manifest["n_modes"],
                 "input_shape": manifest["input_shape"], "image_norm": params.image_norm},
        "linear": linear,
        "train": {k: v for k, v in train_summary.items() if k != "history"},
        "history": train_summary["history"],
        "export": report,
        "timings_s": timings,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def _plain(cfg: TrainRunConfig) -> dict:
    import conftree

    return conftree.to_dict(cfg)


def ship(summary: dict, dest: str | Path, name: str, command: str, *, ran_as: str = "",
         progress: bool = True) -> dict:
    """Copy the run's models into ``dest`` as ``<name>_*`` files, evaluate them, write ``<name>_models.json``.

    Returns
    -------
    dict
        The ``<name>_models.json`` content.
    """
    from engines import load_engine
    from rtc.datagen import sim_bench
    from rtc.evaluate import DynamicRangeConfig, EvalCase, dynamic_range, summary_table

    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    out = Path(summary["out_dir"])
    files = {f"{name}_cnn_fp32.onnx": Path(summary["export"]["files"]["fp32"]),
             f"{name}_linear_unmod.npz": out / "linear_unmod.npz"}
    if "fp16" in summary["export"]["files"]:
        files[f"{name}_cnn_fp16.onnx"] = Path(summary["export"]["files"]["fp16"])
    if (out / "linear_mod.npz").exists():
        files[f"{name}_linear_mod.npz"] = out / "linear_mod.npz"
    for target, src in files.items():
        shutil.copyfile(src, dest / target)
    sim = summary["config"]["sim"]["name"]
    bench = sim_bench(sim, None, summary["config"]["sim"]["seed"])
    cases = [EvalCase("unmod+cnn", load_engine(dest / f"{name}_cnn_fp32.onnx", provider="cpu", spin=False), False,
                      f"{name}_cnn_fp32.onnx"),
             EvalCase("unmod+linear", load_engine(dest / f"{name}_linear_unmod.npz"), False,
                      f"{name}_linear_unmod.npz")]
    if f"{name}_cnn_fp16.onnx" in files:  # ORT CPU runs it in fp32: this measures the fp16 weight rounding
        cases.append(EvalCase("unmod+cnn-fp16", load_engine(dest / f"{name}_cnn_fp16.onnx", provider="cpu",
                                                            spin=False), False, f"{name}_cnn_fp16.onnx"))
    if f"{name}_linear_mod.npz" in files:
        cases.append(EvalCase("mod+linear", load_engine(dest / f"{name}_linear_mod.npz"), True,
                              f"{name}_linear_mod.npz"))
    dr = dynamic_range(bench, cases, DynamicRangeConfig(), progress=progress)
    doc = {
        "reproduce": command,
        "ran_as": ran_as or command,
        "note": "--out only chooses the run directory; every stage is seeded (data: SeedSequence([seed, chunk]); "
                "training: torch seed + seeded splits/order), so a rerun reproduces the metrics, not "
                "necessarily the bits (torch CPU kernels are not bit-deterministic across thread schedules)",
        "files": {k: {"bytes": (dest / k).stat().st_size} for k in files},
        "config": summary["config"],  # every setting of the run (the TOML after --set overrides)
        "data": summary["data"],
        "validation": {
            "val_rel_rms_linear_only": summary["train"]["val_loss_initial"],
            "val_rel_rms_best": summary["train"]["best_val_loss"],
            "best_epoch": summary["train"]["best_epoch"],
            "export_errors": summary["export"]["errors"],
        },
        "linear": {k: {kk: vv for kk, vv in v.items() if kk != "file"} for k, v in summary["linear"].items()},
        "timings_s_this_invocation": summary["timings_s"],
        "train_wall_s": round(sum(h["wall_s"] for h in summary["history"]), 1),
        "train_history": [{k: (round(v, 5) if isinstance(v, float) else v) for k, v in h.items()}
                          for h in summary["history"]],
        "dynamic_range": {"rms_nm": dr["rms_nm"], "magnitudes": dr["magnitudes"],
                          "median": {f"{r['case']}@{r['magnitude'] or 'noiseless'}": r["rel_error_median"]
                                     for r in dr["cases"]}},
    }
    (dest / f"{name}_models.json").write_text(json.dumps(doc, indent=1))
    for mag in dr["magnitudes"]:
        print(summary_table(dr, mag) + "\n")
    return doc


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtc train",
        description="Generate simulated training data, calibrate the linear reconstructors, train the CNN "
        "(relative-RMS loss) and export it to ONNX FP32/FP16. Every stage resumes.",
        epilog="environment: RTC_LOG_LEVEL (default INFO), UPWFS_CACHE_DIR (modal-basis cache)",
    )
    p.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG),
                   help=f"training config TOML (default {DEFAULT_CONFIG.relative_to(Path(__file__).parents[1])})")
    p.add_argument("--out", help="run directory (default: the config's out_dir)")
    p.add_argument("--workers", type=int, help="data-generation processes (default: the config's, 2)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set train.epochs=2 (repeatable)")
    p.add_argument("--fresh", action="store_true", help="discard checkpoints instead of resuming")
    p.add_argument("--ship", metavar="DIR", help="copy the models into DIR as <name>_* and write <name>_models.json")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def main(argv: list[str] | None = None) -> int:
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
    from rtc.errors import RtcError

    try:
        summary = run_training(cfg, out_dir=args.out, fresh=args.fresh, progress=not args.quiet)
        if args.ship:
            canonical = f"rtc train {args.config} --fresh --ship {args.ship}"
            ship(summary, args.ship, cfg.name, canonical, ran_as="rtc train " + " ".join(argv),
                 progress=not args.quiet)
    except (RtcError, EngineError, ConfigError, OSError, ValueError) as exc:
        print(f"rtc train: {exc}", file=sys.stderr)
        return 1
    brief = {"out_dir": summary["out_dir"], "data_hash": summary["data"]["hash"],
             "val_rel_rms_linear_only": summary["train"]["val_loss_initial"],
             "val_rel_rms_best": summary["train"]["best_val_loss"], "best_epoch": summary["train"]["best_epoch"],
             "export_errors": summary["export"]["errors"], "files": summary["export"]["files"],
             "timings_s": summary["timings_s"]}
    print(json.dumps(brief, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
