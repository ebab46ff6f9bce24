"""``rtc train`` end to end on a tiny config (fake bench): data -> calibration -> training -> loadable ONNX, and
the same under torchrun with 2 gloo processes (this module is also that run's worker, see the end)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftree import ConfigError
from engines import load_engine
from rtc.cli.train import main
from rtc.offline.train import run_training
from rtc.offline.train_config import DEFAULT_CONFIG, load_train_config
from rtc.paths import SOURCE_ROOT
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


def test_cli_refuses_a_bad_device_or_torchrun_environment_before_any_work(tmp_path, monkeypatch, capsys):
    import torch

    out = tmp_path / "run"
    if not torch.cuda.is_available():
        assert main([str(DEFAULT_CONFIG), "--out", str(out), "--set", "train.device=cuda", "--quiet"]) == 2
        assert "no GPU" in capsys.readouterr().err
    assert main([str(DEFAULT_CONFIG), "--set", "train.device=tpu"]) == 2  # not one of the choices
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    assert main([str(DEFAULT_CONFIG), "--out", str(out), "--quiet"]) == 2  # torchrun's variables half set
    assert "MASTER_ADDR" in capsys.readouterr().err
    assert not out.exists() and not torch.distributed.is_initialized()


def test_magaox_config_loads():
    cfg = load_train_config(DEFAULT_CONFIG.with_name("train_magaox.toml"))
    assert cfg.sim.name == "magaox" and cfg.model.rank == 256


def test_chunk_shards_make_the_single_process_data_set(tmp_path):
    from rtc.offline.datagen import generate_dataset
    from rtc.offline.errors import DatagenError

    cfg = load_train_config(DEFAULT_CONFIG, TINY).data
    whole = generate_dataset(tmp_path / "whole", cfg, workers=1, progress=False, bench_factory=make_fake_bench)
    for share in ([2], [0], [1]):  # ranks finishing in any order
        assert generate_dataset(tmp_path / "shards", cfg, workers=1, progress=False, bench_factory=make_fake_bench,
                                chunk_indices=share) is None
    assert not (tmp_path / "shards" / "manifest.json").exists()
    merged = generate_dataset(tmp_path / "shards", cfg, workers=1, progress=False, bench_factory=make_fake_bench)
    assert merged["hash"] == whole["hash"] and merged["n_samples"] == 300
    with pytest.raises(DatagenError, match="chunk_indices"):
        generate_dataset(tmp_path / "shards", cfg, progress=False, bench_factory=make_fake_bench, chunk_indices=[3])


def _torchrun(n: int, args: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(SOURCE_ROOT)}
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(n),
           "-m", "tests.rtc.offline.test_train", *args]
    return subprocess.run(cmd, cwd=SOURCE_ROOT, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_rtc_train_under_torchrun_matches_one_process_and_resumes(tmp_path, capsys):
    import torch

    from engines.training import load_checkpoint
    from engines.training.distributed import state_sha256

    sets = [a for s in [*TINY, "train.epochs=2", "train.threads=1"] for a in ("--set", s)]
    assert main([str(DEFAULT_CONFIG), "--out", str(tmp_path / "one"), *sets, "--quiet"],
                bench_factory=make_fake_bench) == 0
    assert not torch.distributed.is_initialized()  # a plain run never sets up torch.distributed
    capsys.readouterr()
    proc = _torchrun(2, [str(DEFAULT_CONFIG), "--out", str(tmp_path / "two"), *sets])
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert json.loads(proc.stdout)["world_size"] == 2  # one brief, from rank 0
    assert proc.stderr.count("[train] epoch 2/2 train") == 1  # progress from rank 0 only
    one, two = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("one", "two"))
    assert two["data"]["hash"] == one["data"]["hash"]  # sharded generation = the single-process data set
    for name in ("linear_unmod.npz", "linear_mod.npz"):  # rank 0's calibration, the same as a single process
        a, b = (np.load(tmp_path / d / name) for d in ("one", "two"))
        assert np.array_equal(a["control_matrix"], b["control_matrix"]), name
    t = two["train"]
    assert t["world_size"] == 2 and t["rank_batch"] == [16, 16]
    assert t["rank_weights_sha256"] == [t["weights_sha256"]] * 2  # both ranks end bit-identical
    model, _, ckpt = load_checkpoint(t["checkpoint_last"])
    assert state_sha256(model) == t["weights_sha256"] and ckpt["epoch"] == 2  # rank 0's checkpoint
    # float32 + Adam: the 1- and 2-rank runs differ by summation order only, but Adam turns round-off on
    # near-zero gradients into ~lr steps (tests/engines/test_distributed.py holds the float64 equality test), so
    # here the gate is on what the runs produce: the validation loss per epoch within 0.5 % (measured: 3e-5)
    for h1, h2 in zip(one["history"], two["history"], strict=True):
        assert h2["val_loss"] == pytest.approx(h1["val_loss"], rel=5e-3), (one["history"], two["history"])
    assert load_engine(two["export"]["files"]["fp16"], provider="cpu").metadata.training_data_hash == \
        one["data"]["hash"]

    sets3 = [a if a != "train.epochs=2" else "train.epochs=3" for a in sets]
    again = _torchrun(2, [str(DEFAULT_CONFIG), "--out", str(tmp_path / "two"), *sets3])
    assert again.returncode == 0, again.stderr[-4000:]
    assert again.stderr.count("resumed from") == 1 and "epoch 3/3 train" in again.stderr
    t3 = json.loads((tmp_path / "two" / "summary.json").read_text())["train"]
    assert t3["epochs_run"] == 3 and t3["rank_weights_sha256"] == [t3["weights_sha256"]] * 2


if __name__ == "__main__":  # the torchrun worker of the test above: `rtc train` with the fake bench
    sys.exit(main(sys.argv[1:], bench_factory=make_fake_bench))


@pytest.mark.parametrize("name", ["train_small", "train_small_faint", "train_elt_toy"])
def test_shipped_training_configs_load_and_match_the_models_they_made(name):
    import dataclasses

    from rtc.paths import MODELS_DIR

    cfg = load_train_config(DEFAULT_CONFIG.with_name(f"{name}.toml"))
    record = json.loads((MODELS_DIR / f"{cfg.name}_models.json").read_text())
    assert f"rtc/configs/{name}.toml" in record["reproduce"]
    assert record["config"]["data"] == json.loads(json.dumps(dataclasses.asdict(cfg.data)))
    cnn = load_engine(MODELS_DIR / f"{cfg.name}_cnn_fp32.onnx", provider="cpu", precision="fp32")
    assert cnn.metadata.preprocess.border == cfg.data.border_px == 0
    assert cnn.metadata.basis_id.startswith(f"{cfg.sim.name}-")


def test_the_bright_and_faint_small_cnns_share_their_preprocessing():
    from rtc.paths import MODELS_DIR

    bright, faint = (load_engine(MODELS_DIR / f, provider="cpu", precision="fp32")
                     for f in ("small_cnn_fp32.onnx", "small_faint_cnn_fp32.onnx"))
    assert bright.metadata.preprocess.to_dict() == faint.metadata.preprocess.to_dict()
    assert bright.metadata.basis_id == faint.metadata.basis_id
