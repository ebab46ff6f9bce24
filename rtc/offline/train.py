"""The training pipeline: simulated training data -> linear calibration -> CNN training -> ONNX export.

Where it sits: the orchestration of the training side. Stages (each resumable, each timed in the summary):

1. ``data``: :func:`rtc.offline.datagen.generate_dataset` into ``<out>/data`` (valid chunks are kept on a rerun);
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

import json
import logging
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from rtc.offline.train_config import TrainRunConfig

__all__ = ["run_training"]

log = logging.getLogger(__name__)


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
    from engines.metadata import code_version
    from engines.preprocess import input_valid_mask
    from engines.training import (
        ChunkDataset,
        CnnReconstructor,
        export_onnx,
        load_checkpoint,
        train,
    )
    from rtc.offline.calibrate import (
        SimBackend,
        calibrate,
        save_calibration,
    )
    from rtc.offline.datagen import generate_dataset, sim_bench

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
