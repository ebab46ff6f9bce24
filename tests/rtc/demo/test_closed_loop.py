"""End to end, as `rtc demo` runs it: the simulated bench and the daemon as separate processes on streams, in
lockstep on the small config with a fixed seed. Closing the loop must raise the Strehl well above open loop, for
the shipped CNN on the unmodulated pyramid and for the linear reconstructor on the modulated one."""

from __future__ import annotations

import numpy as np
import pytest

from rtc.demo.run import Case, open_loop_reference, run_case
from rtc.paths import MODELS_DIR as MODELS

FRAMES = 600
SEED = 3

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def open_loop():
    ref = open_loop_reference(FRAMES, SEED)
    return float(np.median(ref["strehl"][len(ref["strehl"]) // 3:]))


@pytest.mark.parametrize("case", [
    Case("cnn-unmodulated", False, MODELS / "small_cnn_fp32.onnx", gain=0.5),
    Case("linear-modulated", True, MODELS / "small_linear_mod.npz", gain=0.5),
], ids=lambda c: c.label)
def test_closing_the_loop_raises_the_strehl_well_above_open_loop(case, open_loop, tmp_path, monkeypatch):
    monkeypatch.delenv("MILK_SHM_DIR", raising=False)
    res = run_case(case, frames=FRAMES, seed=SEED, magnitude=8.0, out=tmp_path, timeout=300)
    assert res.sim_returncode == 0 and res.daemon_returncode == 0
    settled = [s for f, s in zip(res.frames, res.strehl) if f >= FRAMES // 2]
    assert len(settled) > 10, "the science stream was not followed"
    closed = float(np.median(settled))
    assert closed > max(0.3, 3 * open_loop), f"closed-loop Strehl {closed:.3f} vs open loop {open_loop:.3f}"
    assert res.latency["frames"] >= FRAMES - 5 and res.latency["missed_frames"] == 0
