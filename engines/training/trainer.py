"""Training loop: chunked dataset -> Adam on the relative-RMS loss -> checkpoints -> summary.

Where it sits: ``rtc train`` builds a :class:`CnnReconstructor` (linear path from the calibrated R) and a
:class:`ChunkDataset`, then calls :func:`train`; ``rtc export CHECKPOINT`` turns the best checkpoint into ONNX.

Behaviour: a seeded validation split per chunk (same samples on resume); epoch 0 is a validation pass of the
model as built (the linear reconstructor alone), so the summary shows what the CNN adds; chunks are visited in a
seeded random order and shuffled inside (block shuffle keeps memory-mapped reads sequential); the linear path can
be frozen for the first epochs; ``checkpoint_last.pt`` after every epoch (resume continues from it),
``checkpoint_best.pt`` on a new best validation loss; one progress line on stderr every ``log_every_s``.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
import torch

from conftree import bounds
from engines.metadata import ModelMetadata
from engines.training.data import ChunkDataset
from engines.training.loss import relative_rms_loss
from engines.training.model import CnnReconstructor

__all__ = ["TrainConfig", "load_checkpoint", "train"]


@dataclass(frozen=True)
class TrainConfig:
    """Trainer settings (a conftree section, e.g. ``[train]`` of the ``rtc train`` config)."""

    epochs: int = field(default=10, metadata=bounds(1, 100000))
    batch_size: int = field(default=64, metadata=bounds(1, 65536))
    lr: float = field(default=1e-3, metadata=bounds(0.0, 1.0, lo_open=True))
    lr_min: float = field(default=1e-5, metadata=bounds(0.0, 1.0))
    weight_decay: float = field(default=0.0, metadata=bounds(0.0, 1.0))
    val_fraction: float = field(default=0.1, metadata=bounds(0.0, 0.9, lo_open=True))
    freeze_linear_epochs: int = field(default=0, metadata=bounds(0, 100000))
    squared_loss: bool = False
    eps_nm: float = field(default=1e-3, metadata=bounds(0.0, 1.0, lo_open=True))
    seed: int = 0
    threads: int = field(default=2, metadata=bounds(1, 256))
    log_every_s: float = field(default=5.0, metadata=bounds(0.0, 3600.0))


def _split(ds: ChunkDataset, cfg: TrainConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for (x, _), rec in zip(ds.chunks, ds.manifest["chunks"], strict=True):
        perm = np.random.default_rng([cfg.seed, rec["index"]]).permutation(len(x))
        n_val = max(1, int(round(len(x) * cfg.val_fraction)))
        out.append((np.sort(perm[n_val:]), np.sort(perm[:n_val])))
    return out


def _evaluate(model: CnnReconstructor, ds: ChunkDataset, split, cfg: TrainConfig) -> float:
    model.eval()
    total, n = 0.0, 0
    with torch.no_grad():
        for (x, y), (_, val) in zip(ds.chunks, split, strict=True):
            for s in range(0, len(val), 1024):
                idx = val[s:s + 1024]
                xb, yb = torch.from_numpy(np.asarray(x[idx])), torch.from_numpy(np.asarray(y[idx]))
                total += float(relative_rms_loss(model(xb), yb, cfg.eps_nm, cfg.squared_loss)) * len(idx)
                n += len(idx)
    return total / max(n, 1)


def _save(path: Path, model: CnnReconstructor, opt, epoch: int, history: list, cfg: TrainConfig,
          metadata: ModelMetadata | None, data_hash: str) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"model_config": model.config, "valid_mask": model.valid_mask, "state_dict": model.state_dict(),
                "optimizer": opt.state_dict(), "epoch": epoch, "history": history, "train_config": asdict(cfg),
                "metadata": None if metadata is None else metadata.to_json(), "data_hash": data_hash,
                "linear_truncation_error": model.linear.truncation_error}, tmp)
    tmp.replace(path)


def load_checkpoint(path: str | Path) -> tuple[CnnReconstructor, ModelMetadata | None, dict]:
    """Rebuild the model saved by :func:`train`.

    Returns
    -------
    model : CnnReconstructor (eval mode)
    metadata : ModelMetadata or None
        As given to :func:`train`, with ``training_data_hash`` filled in.
    checkpoint : dict
        Everything saved (epoch, history, train_config, ...).
    """
    ckpt = torch.load(str(path), map_location="cpu", weights_only=False)
    model = CnnReconstructor.from_config(ckpt["model_config"], ckpt["valid_mask"])
    model.load_state_dict(ckpt["state_dict"])
    model.linear.truncation_error = ckpt.get("linear_truncation_error", 0.0)
    model.eval()
    meta = None if ckpt.get("metadata") is None else ModelMetadata.from_json(ckpt["metadata"], str(path))
    return model, meta, ckpt


def train(model: CnnReconstructor, dataset: ChunkDataset | str | Path, config: TrainConfig, out_dir: str | Path, *,
          metadata: ModelMetadata | None = None, resume: bool = True, progress: TextIO | None = sys.stderr) -> dict:
    """Train ``model`` in place; write checkpoints to ``out_dir``; return a summary.

    Parameters
    ----------
    model : CnnReconstructor
        Freshly built (linear path = R) or to be overwritten by a resumed checkpoint.
    dataset : ChunkDataset or its directory
    config : TrainConfig
    out_dir : str or Path
        ``checkpoint_last.pt``, ``checkpoint_best.pt``, ``summary.json``.
    metadata : ModelMetadata, optional
        Stored in the checkpoints (``training_data_hash`` replaced by the dataset hash) for ``rtc export``.
    resume : bool
        Continue from ``out_dir/checkpoint_last.pt`` if it exists.
    progress : text stream or None
        Where progress lines go.

    Returns
    -------
    dict
        ``epochs_run``, ``val_loss_initial`` (model as built: the linear reconstructor), ``best_val_loss``,
        ``best_epoch``, ``history`` (per epoch: train_loss, val_loss, lr, wall_s), ``frames_per_s``,
        ``n_train``, ``n_val``, ``data_hash``, ``checkpoint_best``, ``checkpoint_last``.
    """
    import json

    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    ds = dataset if isinstance(dataset, ChunkDataset) else ChunkDataset(dataset)
    if tuple(ds.input_shape) != tuple(model.input_shape) or ds.n_modes != model.n_modes:
        raise ValueError(f"dataset {ds.input_shape}->{ds.n_modes} does not match model "
                         f"{model.input_shape}->{model.n_modes}")
    if metadata is not None:
        metadata = ModelMetadata(metadata.input_shape, metadata.n_modes, metadata.basis_id, ds.hash,
                                 metadata.code_version, metadata.precision, metadata.kind, metadata.preprocess,
                                 dict(metadata.extra))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    last, best = out / "checkpoint_last.pt", out / "checkpoint_best.pt"
    split = _split(ds, config)
    n_train = sum(len(t) for t, _ in split)
    n_val = sum(len(v) for _, v in split)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history: list[dict] = []
    start = 1
    if resume and last.exists():
        ckpt = torch.load(str(last), map_location="cpu", weights_only=False)
        model.load_state_dict(ckpt["state_dict"])
        opt.load_state_dict(ckpt["optimizer"])
        history, start = ckpt["history"], ckpt["epoch"] + 1
        _log(progress, f"resumed from {last} at epoch {start}")
    if not history:
        v0 = _evaluate(model, ds, split, config)
        history.append({"epoch": 0, "train_loss": None, "val_loss": v0, "lr": 0.0, "wall_s": 0.0})
        _log(progress, f"epoch 0 (model as built) val loss {v0:.4f} on {n_val} frames")
    best_val = min(h["val_loss"] for h in history)
    frames, t_train = 0, 0.0
    for epoch in range(start, config.epochs + 1):
        lr = config.lr_min + 0.5 * (config.lr - config.lr_min) * (1 + math.cos(math.pi * (epoch - 1) / config.epochs))
        for g in opt.param_groups:
            g["lr"] = lr
        for p in model.linear.parameters():
            p.requires_grad_(epoch > config.freeze_linear_epochs)
        model.train()
        rng = np.random.default_rng([config.seed, epoch])
        t0 = t_log = time.perf_counter()
        loss_sum, seen = 0.0, 0
        for c in rng.permutation(len(ds.chunks)):
            x, y = ds.chunks[c]
            tr = split[c][0]
            xc, yc = torch.from_numpy(np.asarray(x[tr])), torch.from_numpy(np.asarray(y[tr]))
            order = torch.from_numpy(rng.permutation(len(tr)))
            for s in range(0, len(tr), config.batch_size):
                b = order[s:s + config.batch_size]
                loss = relative_rms_loss(model(xc[b]), yc[b], config.eps_nm, config.squared_loss)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                loss_sum += float(loss.detach()) * len(b)
                seen += len(b)
                if progress is not None and time.perf_counter() - t_log > config.log_every_s:
                    t_log = time.perf_counter()
                    rate = seen / (t_log - t0)
                    _log(progress, f"epoch {epoch}/{config.epochs} [{seen}/{n_train}] loss {loss_sum / seen:.4f} "
                                   f"{rate:.0f} frames/s eta {(n_train - seen) / rate:.0f} s")
        dt = time.perf_counter() - t0
        frames, t_train = frames + seen, t_train + dt
        val = _evaluate(model, ds, split, config)
        history.append({"epoch": epoch, "train_loss": loss_sum / max(seen, 1), "val_loss": val, "lr": lr,
                        "wall_s": dt})
        _log(progress, f"epoch {epoch}/{config.epochs} train {loss_sum / max(seen, 1):.4f} val {val:.4f} "
                       f"lr {lr:.2e} {dt:.1f} s")
        _save(last, model, opt, epoch, history, config, metadata, ds.hash)
        if val < best_val or not best.exists():
            best_val = min(best_val, val)
            _save(best, model, opt, epoch, history, config, metadata, ds.hash)
    best_h = min(history, key=lambda h: h["val_loss"])
    summary = {"epochs_run": len(history) - 1, "val_loss_initial": history[0]["val_loss"],
               "best_val_loss": best_h["val_loss"], "best_epoch": best_h["epoch"], "history": history,
               "frames_per_s": frames / t_train if t_train else None, "n_train": n_train, "n_val": n_val,
               "data_hash": ds.hash, "checkpoint_best": str(best), "checkpoint_last": str(last)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _log(stream: TextIO | None, line: str) -> None:
    if stream is not None:
        print(f"[train] {line}", file=stream, flush=True)
