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

Under torchrun (``dist``, see :mod:`engines.training.distributed`) every rank runs this function: rank 0 checks
the data directory first, then each rank simulates chunks ``rank, rank + world, ...`` (chunk i is seeded by
``SeedSequence([seed, i])`` whichever rank makes it, so the data set is the single-process one), rank 0 checks
them all and writes the manifest; rank 0 calibrates while the others wait and then read its
``linear_unmod.npz``; all ranks train (DDP) from the same initial weights (``train.seed``); rank 0 exports.
``out_dir`` must be one directory seen by every rank (a shared filesystem across nodes).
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


def _dataset(ctx: Any, directory: Path, cfg: TrainRunConfig, fresh: bool, progress: bool, factory: Any) -> dict:
    """Generate or resume the data set; under DDP each rank makes its share of the chunks."""
    from engines.training import load_manifest
    from rtc.offline.datagen import generate_dataset

    kw = {"sim": cfg.sim.name, "workers": cfg.workers, "bench_factory": factory}
    if not ctx.enabled:
        return generate_dataset(directory, cfg.data, overwrite=fresh, progress=progress, **kw)
    if ctx.is_main:  # the description check (and a --fresh clean-up) happens before any rank writes a chunk
        generate_dataset(directory, cfg.data, overwrite=fresh, progress=False, chunk_indices=[], **kw)
    ctx.barrier()
    mine = list(range(ctx.rank, cfg.data.n_chunks, ctx.world_size))
    if ctx.is_main:
        log.info("data: %d chunks over %d ranks (chunk i on rank i mod %d); the bar shows rank 0's share",
                 cfg.data.n_chunks, ctx.world_size, ctx.world_size)
    generate_dataset(directory, cfg.data, progress=progress and ctx.is_main, chunk_indices=mine, **kw)
    ctx.barrier()
    manifest = None
    if ctx.is_main:  # re-checks every chunk's hash, then writes the manifest
        manifest = generate_dataset(directory, cfg.data, progress=False, **kw)
    ctx.barrier()
    return manifest if ctx.is_main else load_manifest(directory)


def _calibrate(cfg: TrainRunConfig, out: Path, params: Any, basis_id: str, factory: Any, progress: bool) -> dict:
    """Push-pull calibrations into ``out/linear_{unmod,mod}.npz``; returns their summary."""
    from rtc.offline.calibrate import SimBackend, calibrate, save_calibration

    bench = factory(cfg.sim.name, None, cfg.sim.seed)
    linear = {}
    for modulated in (False, True) if cfg.calibration.modulated_baseline else (False,):
        # the unmodulated R must use the training data's constants; the modulated one gets its own reference
        # (with the same zero border: both sensors see the same pixels)
        res = calibrate(SimBackend(bench, modulated, border=params.border),
                        amplitude_nm=cfg.calibration.amplitude_nm or None,
                        cutoff=cfg.calibration.cutoff, preprocess=None if modulated else params,
                        progress=progress, extra={"sim": cfg.sim.name})
        key = "mod" if modulated else "unmod"
        path = save_calibration(out / f"linear_{key}.npz", res, basis_id=basis_id)
        linear[key] = {"file": str(path), "n_kept": res.n_kept, "amplitude_nm": res.amplitude_nm,
                       "condition_number": float(res.singular_values[0] / res.singular_values[res.n_kept - 1])}
    return linear


def run_training(cfg: TrainRunConfig, *, out_dir: str | Path | None = None, fresh: bool = False,
                 progress: bool = True, bench_factory: Any = None, dist: Any = None) -> dict[str, Any]:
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
    dist : engines.training.distributed.DistContext, optional
        This process's rank under torchrun; default a single process.

    Returns
    -------
    dict
        The summary (also ``<out>/summary.json``); on ranks other than 0 only ``out_dir``, ``rank`` and
        ``train`` (the trainer's summary).
    """
    import numpy as np
    import torch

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
    from engines.training.distributed import SINGLE
    from rtc.offline.datagen import sim_bench

    ctx = dist or SINGLE
    factory = bench_factory or sim_bench
    out = Path(out_dir or cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t = t_start = time.perf_counter()

    manifest = _dataset(ctx, out / "data", cfg, fresh, progress, factory)
    t = _stage(timings, "data", t)

    params = PreprocessParams.from_dict(manifest["preprocess"])
    linear = _calibrate(cfg, out, params, manifest["basis_id"], factory, progress) if ctx.is_main else {}
    ctx.barrier()  # the other ranks wait for rank 0's calibration
    t = _stage(timings, "calibrate", t)

    shape = tuple(manifest["input_shape"])
    mask = input_valid_mask(shape, params.border)
    with np.load(out / "linear_unmod.npz") as z:  # R over the valid pixels, as saved (float32, C order)
        if not np.array_equal(z["valid_index"], np.flatnonzero(mask.ravel())):
            raise ValueError(f"{out / 'linear_unmod.npz'}: valid pixels differ from the data set's")
        R = np.array(z["control_matrix"])
    ds = ChunkDataset(out / "data")
    m = cfg.model
    x_samples = None
    if m.rank:
        x_samples = np.asarray(ds.chunks[0][0][: m.rank_samples])
    torch.manual_seed(cfg.train.seed)  # the same initial weights on every rank and in every rerun
    model = CnnReconstructor(shape, R, mask, rank=m.rank or None, x_samples=x_samples, widths=m.widths,
                             head_level=m.head_level, head_channels=m.head_channels,
                             residual_scale_nm=m.residual_scale_nm)
    meta = ModelMetadata(input_shape=shape, n_modes=int(manifest["n_modes"]), basis_id=manifest["basis_id"],
                         training_data_hash=manifest["hash"], code_version=code_version(), precision="fp32",
                         kind="cnn", preprocess=params,
                         extra={"sim": cfg.sim.name, "n_samples": manifest["n_samples"],
                                "sensor": "modulated" if cfg.data.modulated else "unmodulated",
                                "linear_path": "exact R" if not m.rank else f"rank {m.rank}"})
    ckpt_dir = out / "checkpoints"
    if fresh and ckpt_dir.exists() and ctx.is_main:
        shutil.rmtree(ckpt_dir)
    ctx.barrier()
    train_summary = train(model, ds, cfg.train, ckpt_dir, metadata=meta, resume=not fresh,
                          progress=sys.stderr if progress else None, dist=ctx)
    t = _stage(timings, "train", t)
    if not ctx.is_main:
        return {"out_dir": str(out), "rank": ctx.rank, "train": train_summary}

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
