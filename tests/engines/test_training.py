"""Chunk format, a short training run lowering the validation loss, resume, checkpoint -> export."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from engines.preprocess import input_valid_mask
from engines.training import (
    ChunkDataset,
    CnnReconstructor,
    TrainConfig,
    completed_chunks,
    finalize_dataset,
    load_checkpoint,
    train,
    write_chunk,
)
from tests.engines.conftest import N_MODES, SHAPE, tiny_metadata


def make_dataset(root, rng, n_chunks=2, n=192):
    """A saturating 'sensor': x = sin(A y) (pyramid-like), y with rms log-uniform 1-80 nm; R = pinv(A) (small-signal)."""
    mask = input_valid_mask(SHAPE)
    n_valid = int(mask.sum())
    A = np.random.default_rng(0).standard_normal((n_valid, N_MODES)) / 60.0
    for c in range(n_chunks):
        y = rng.standard_normal((n, N_MODES))
        y *= (10 ** rng.uniform(0, np.log10(80), n) / np.linalg.norm(y, axis=1))[:, None]
        x = np.zeros((n, *SHAPE), np.float32)
        x.reshape(n, -1)[:, mask.ravel()] = np.sin(y @ A.T)
        write_chunk(root, c, x, y.astype(np.float32), rms_nm=np.linalg.norm(y, axis=1))
    finalize_dataset(root, {"input_shape": list(SHAPE), "n_modes": N_MODES, "basis_id": "test-basis-v1"})
    return np.linalg.pinv(A).astype(np.float32), mask


def test_chunk_format_and_hash(tmp_path, rng):
    make_dataset(tmp_path, rng)
    ds = ChunkDataset(tmp_path)
    assert len(ds) == 384 and completed_chunks(tmp_path) == {0, 1}
    assert ds.hash.startswith("sha256:") and ds.aux("rms_nm").shape == (384,)
    h = ds.hash
    write_chunk(tmp_path, 1, np.zeros((2, *SHAPE), np.float32), np.zeros((2, N_MODES), np.float32))
    assert finalize_dataset(tmp_path, {"input_shape": list(SHAPE), "n_modes": N_MODES, "basis_id": "x"})["hash"] != h


@pytest.mark.slow
def test_short_training_lowers_validation_loss_and_resumes(tmp_path, rng):
    R, mask = make_dataset(tmp_path / "data", rng)
    torch.manual_seed(0)
    model = CnnReconstructor(SHAPE, R, mask, widths=(8, 16), head_level=1, head_channels=4, residual_scale_nm=20.0)
    cfg = TrainConfig(epochs=4, batch_size=16, lr=3e-3, val_fraction=0.25, threads=1, log_every_s=0.0)
    log = io.StringIO()
    s = train(model, tmp_path / "data", cfg, tmp_path / "run", metadata=tiny_metadata(), progress=log)
    assert s["best_val_loss"] < 0.9 * s["val_loss_initial"], s["history"]
    assert "[train] epoch 1/4" in log.getvalue()
    restored, meta, ckpt = load_checkpoint(s["checkpoint_last"])
    assert ckpt["epoch"] == 4 and meta.training_data_hash == s["data_hash"]
    x = torch.zeros(3, *SHAPE).normal_()
    with torch.no_grad():
        assert torch.allclose(restored(x), model.eval()(x), atol=1e-4)
    s2 = train(model, tmp_path / "data", TrainConfig(**{**cfg.__dict__, "epochs": 5}), tmp_path / "run",
               progress=log)
    assert s2["epochs_run"] == 5 and "resumed" in log.getvalue()


def test_rtc_export_cli_writes_validated_files(tmp_path, rng, capsys):
    from rtc.cli.export import main

    R, mask = make_dataset(tmp_path / "data", rng, n_chunks=1, n=32)
    model = CnnReconstructor(SHAPE, R, mask, widths=(4, 8), head_level=1, head_channels=2)
    cfg = TrainConfig(epochs=1, batch_size=16, threads=1)
    s = train(model, tmp_path / "data", cfg, tmp_path / "run", metadata=tiny_metadata(), progress=None)
    assert main([s["checkpoint_best"], "--out", str(tmp_path / "onnx"), "--data", str(tmp_path / "data")]) == 0
    from engines import load_engine

    eng = load_engine(tmp_path / "onnx", provider="cpu")
    assert eng.metadata.training_data_hash == s["data_hash"] and eng.metadata.extra["checkpoint_epoch"] == 1
    assert main([str(tmp_path / "missing.pt"), "--out", str(tmp_path / "x")]) == 2
