"""DDP training (engines.training.distributed + trainer): rank shares, no process group for one process, and a
2-process gloo run under torchrun that ends with identical weights on both ranks, equal to a 1-process run.

The module is also the torchrun worker: ``python -m torch.distributed.run --nproc-per-node 2 -m
tests.engines.test_distributed DATA OUT`` trains the tiny model on DATA and writes ``OUT/rank{R}.pt``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from engines.training import CnnReconstructor, TrainConfig, train
from engines.training.distributed import SINGLE, exit_rank, init, share, shutdown, state_sha256
from tests.engines.conftest import SHAPE, tiny_metadata

ROOT = Path(__file__).resolve().parents[2]
# batch 13 over 144 training frames per chunk: uneven shares (7/6) and a last batch of 1 frame, where rank 1
# has an empty share; the linear path frozen in epoch 1 makes DDP rebuild its wrapper for epoch 2
CFG = TrainConfig(epochs=2, batch_size=13, lr=3e-3, val_fraction=0.25, freeze_linear_epochs=1, threads=1,
                  log_every_s=0.0, device="cpu")


def _model(data: Path) -> CnnReconstructor:
    """The same initial weights in every process; float64, so round-off does not hide a wrong update (below)."""
    z = np.load(data / "linear.npz")
    torch.manual_seed(0)
    return CnnReconstructor(SHAPE, z["R"], z["mask"], widths=(4, 8), head_level=1, head_channels=2,
                            residual_scale_nm=20.0).double()


def _worker(data: Path, out: Path) -> None:
    ctx = init("cpu")
    try:
        model = _model(data)
        s = train(model, data, CFG, out / "run", metadata=tiny_metadata(), dist=ctx, progress=sys.stderr)
        torch.save({"state_dict": model.state_dict(), "summary": s, "rank": ctx.rank,
                    "world": ctx.world_size}, out / f"rank{ctx.rank}.pt")
        ctx.barrier()  # every rank done before any tears its gloo pairs down
    finally:
        shutdown(ctx)
    exit_rank(ctx, 0)  # as `rtc train` ends a rank: no interpreter teardown of torch's threads


@pytest.mark.parametrize("n, world", [(13, 2), (1, 2), (0, 3), (10, 3), (128, 1)])
def test_shares_tile_the_batch_and_differ_by_at_most_one(n, world):
    bounds = [share(n, r, world) for r in range(world)]
    assert bounds[0][0] == 0 and bounds[-1][1] == n
    assert all(a[1] == b[0] for a, b in zip(bounds, bounds[1:]))
    sizes = [hi - lo for lo, hi in bounds]
    assert max(sizes) - min(sizes) <= 1 and sizes == sorted(sizes, reverse=True)


def test_no_world_size_means_no_process_group(monkeypatch):
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    assert init("cpu") is SINGLE and not torch.distributed.is_initialized()
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert init("cpu") is SINGLE and not torch.distributed.is_initialized()
    assert SINGLE.sum([1.5, 2]) == [1.5, 2.0] and SINGLE.gather("a") == ["a"] and SINGLE.broadcast(3) == 3
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(ValueError, match="WORLD_SIZE"):
        init("cpu")


@pytest.mark.slow
def test_two_gloo_ranks_end_identical_and_match_one_process(tmp_path, rng):
    from tests.engines.test_training import make_dataset

    data = tmp_path / "data"
    R, mask = make_dataset(data, rng)
    np.savez(data / "linear.npz", R=R, mask=mask)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "tests.engines.test_distributed", str(data), str(tmp_path)]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert proc.stderr.count("[train] epoch 2/2 train") == 1  # rank 0 alone prints
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    assert (r0["world"], r1["world"]) == (2, 2)
    for k, v in r0["state_dict"].items():
        assert torch.equal(v, r1["state_dict"][k]), k  # DDP: bit-identical on every rank
    assert r0["summary"]["rank_weights_sha256"] == [r0["summary"]["weights_sha256"]] * 2
    assert r0["summary"]["rank_batch"] == [7, 6]

    model = _model(data)
    w_init = {k: v.clone() for k, v in model.state_dict().items()}
    one = train(model, data, CFG, tmp_path / "single", metadata=tiny_metadata(), progress=None)
    assert one["world_size"] == 1 and one["weights_sha256"] == state_sha256(model)
    # Same global batches in the same order, and DDP's average of the share-weighted losses is the global batch
    # mean, so the two runs differ only by summation order. In float32 that round-off (~1e-7) is not a usable
    # gate: Adam's first steps on near-zero gradients are ~lr * sign(g), and over 2 epochs two float32 runs
    # differing only in torch's thread count already drift apart by 1e-3..1e-2 of the training change. In
    # float64 the round-off is ~1e-16 and the measured 1-vs-2-rank difference is ~2e-10 of the change, while an
    # unweighted share loss (the bug this guards against) gives 0.3: the gate is 1e-6 of the change.
    w1 = model.state_dict()
    floats = [k for k, v in w1.items() if v.is_floating_point()]
    moved = sum(float((w1[k] - w_init[k]).norm() ** 2) for k in floats) ** 0.5
    diff = sum(float((w1[k] - r0["state_dict"][k]).norm() ** 2) for k in floats) ** 0.5
    assert moved > 0.1 and diff < 1e-6 * moved, (diff, moved)
    for k in set(w1) - set(floats):
        assert torch.equal(w1[k], r0["state_dict"][k]), k
    assert np.isclose(one["best_val_loss"], r0["summary"]["best_val_loss"], rtol=1e-9, atol=0)
    assert [h["epoch"] for h in one["history"]] == [0, 1, 2]
    assert (tmp_path / "run" / "checkpoint_last.pt").exists()  # written by rank 0


if __name__ == "__main__":
    _worker(Path(sys.argv[1]), Path(sys.argv[2]))
