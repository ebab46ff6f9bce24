"""``rtc train`` end to end on a tiny config (fake bench): data -> calibration -> training -> loadable ONNX."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftree import ConfigError
from engines import load_engine
from rtc.cli.train import main
from rtc.offline.train import run_training
from rtc.offline.train_config import DEFAULT_CONFIG, load_train_config
from tests.rtc.offline.fake_bench import make_fake_bench

TINY = [
    "data.n_samples=300", "data.chunk_size=100", "train.epochs=1", "train.batch_size=32", "train.log_every_s=0.0",
    "model.widths=[4, 8]", "model.head_level=1", "model.head_channels=2", "export.n_validation_frames=16",
    "workers=1",
]


def test_shipped_config_loads_and_set_overrides_it():
    cfg = load_train_config(DEFAULT_CONFIG, ["train.epochs=3", "data.seed=7"])
    assert cfg.name == "small" and cfg.train.epochs == 3 and cfg.data.seed == 7
    with pytest.raises(ConfigError, match="train.epoch"):
        load_train_config(DEFAULT_CONFIG, ["train.epoch=3"])


def test_tiny_run_end_to_end_writes_loadable_onnx(tmp_path):
    cfg = load_train_config(DEFAULT_CONFIG, TINY)
    summary = run_training(cfg, out_dir=tmp_path / "run", progress=False, bench_factory=make_fake_bench)
    assert summary["train"]["epochs_run"] == 1 and summary["data"]["n_samples"] == 300
    for prec in ("fp32", "fp16"):
        eng = load_engine(summary["export"]["files"][prec], provider="cpu")
        assert eng.input_shape == (4, 12, 12) and eng.n_modes == 12
        assert eng.metadata.training_data_hash == summary["data"]["hash"]
        assert eng.metadata.basis_id == "fake-12"
        y = eng.run(np.zeros((4, 12, 12), np.float32))
        assert np.abs(y).max() < 1e-3  # a flat wavefront reconstructs to zero
    assert summary["export"]["errors"]["ort_fp32_vs_torch"] < 1e-4
    assert load_engine(tmp_path / "run" / "linear_unmod.npz").metadata.extra["sensor"] == "unmodulated"
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["data"]["hash"] == summary["data"]["hash"]
    # a rerun resumes: data chunks kept, training continues from the last checkpoint (already done)
    again = run_training(cfg, out_dir=tmp_path / "run", progress=False, bench_factory=make_fake_bench)
    assert again["data"]["hash"] == summary["data"]["hash"] and again["train"]["epochs_run"] == 1


def test_cli_usage_errors_exit_2(capsys):
    assert main(["--help"]) == 0
    assert main([str(DEFAULT_CONFIG), "--set", "nonsense"]) == 2
    assert main([str(DEFAULT_CONFIG), "--set", "data.n_samples=0"]) == 2


def test_magaox_config_loads():
    cfg = load_train_config(DEFAULT_CONFIG.with_name("train_magaox.toml"))
    assert cfg.sim.name == "magaox" and cfg.model.rank == 256
