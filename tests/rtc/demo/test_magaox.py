"""The MagAO-X loop configs run through the daemon as shipped: a short lockstep run of each of the three
systems against `rtc sim magaox` (the demo's own case runner), with the shipped MagAO-X models. Skipped only
while those models are not in engines/models (they come from the MagAO-X training run)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rtc.demo.cases import SYSTEMS, make_case
from rtc.demo.run import open_loop_reference, run_case
from rtc.paths import MODELS_DIR

FRAMES = 60
SETTLE = 20
SEED = 1
MODELS = ("magaox_cnn_fp32.onnx", "magaox_linear_mod.npz", "magaox_linear_unmod.npz", "magaox_m2c.npz")
_missing = [m for m in MODELS if not (MODELS_DIR / m).is_file()]

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(bool(_missing), reason=f"MagAO-X models not shipped yet: engines/models/"
                                                        f"{', '.join(_missing)} absent")]


def run_magaox_cases(out: Path, models: Path | None = None, engines: dict | None = None) -> dict:
    """Each system for FRAMES lockstep frames; {label: CaseResult}. ``models``/``engines``: stand-ins."""
    results = {}
    for s in SYSTEMS.values():
        case = make_case("magaox", s, models=models, engine=(engines or {}).get(s.key))
        results[s.label] = run_case(case, frames=FRAMES, seed=SEED, magnitude=8.0, out=out, timeout=900,
                                    settle=SETTLE, quiet=True)
    return results


def test_the_magaox_configs_run_through_the_daemon_and_the_cnn_closes(tmp_path, monkeypatch):
    monkeypatch.delenv("MILK_SHM_DIR", raising=False)
    results = run_magaox_cases(tmp_path)
    ol = open_loop_reference("magaox", FRAMES, SEED, SETTLE)
    for label, res in results.items():
        assert not res.failure, f"{label}: {res.failure}"
        assert res.sim_returncode == 0 and res.daemon_returncode == 0, label
        assert res.latency["frames"] >= FRAMES - 2 and res.latency["missed_frames"] == 0, label
        assert res.daemon_status["n_modes"] == 1563 and res.daemon_status["n_act"] == 50, label
        assert res.psf_count >= 2, label
    cnn = results["cnn-unmodulated"]
    assert not cnn.trips, cnn.trips
    assert cnn.resid_rms_nm[-1] < 0.5 * float(np.median(ol["resid_rms_nm"])), (cnn.resid_rms_nm, ol["resid_rms_nm"])
