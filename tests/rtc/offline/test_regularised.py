"""The MMSE-style linear reconstructor of the sweeps: exact on noiseless data without regularisation, shrinking
noise the more the prior says a mode is weak, and a cached engine file the sweep loads like the shipped one."""

from __future__ import annotations

import numpy as np
import pytest

from rtc.offline.closed_loop import RunSpec
from rtc.offline.regularised import regularised_matrix


def _system(seed: int = 0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(300, 12))                       # interaction: pixels x modes
    r0 = np.linalg.pinv(d)                               # the shipped least-squares reconstructor
    ref = rng.uniform(0.2, 1.0, 300)                     # flat-wavefront intensity per pixel
    prior = np.geomspace(100.0, 0.01, 12)                # turbulence variance falls with the mode index
    return d, r0, ref, prior


def test_without_regularisation_it_inverts_the_interaction_exactly():
    d, r0, ref, prior = _system()
    r = regularised_matrix(r0, ref, prior, 0.0)
    np.testing.assert_allclose(r @ d, np.eye(12), atol=1e-5)


def test_regularisation_shrinks_the_weak_modes_first():
    d, r0, ref, prior = _system()
    noise = np.random.default_rng(1).normal(size=(300, 2000))
    spread = [np.std(regularised_matrix(r0, ref, prior, a) @ noise, axis=1) for a in (0.0, 0.1, 1.0)]
    assert np.all(spread[1] <= spread[0] + 1e-9) and np.all(spread[2] <= spread[1] + 1e-9)
    kept = spread[2] / spread[0]
    assert kept[-1] < 0.1 * kept[0]                      # the weakest mode is shrunk far more than the strongest
    with pytest.raises(ValueError, match="alpha"):
        regularised_matrix(r0, ref, prior, -1.0)


def test_the_sweep_engine_is_a_cached_file_with_the_shipped_metadata(tmp_path, monkeypatch):
    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path))
    from rtc.offline.closed_loop import load_system, system_path
    from sim_hw import build_bench, load_sim_config

    bench = build_bench(load_sim_config("small"), 3)
    plain = load_system("linear-mod", "small")
    reg = load_system("linear-mod", "small", mmse=1.0, bench=bench)
    assert reg.path.parent == tmp_path / "mmse" and reg.path != system_path("linear-mod", "small")
    assert reg.metadata.basis_id == plain.metadata.basis_id and reg.n_modes == plain.n_modes
    assert np.array_equal(reg.valid_index, plain.valid_index)
    x = np.random.default_rng(0).normal(size=plain.input_shape).astype(np.float32)
    assert np.linalg.norm(reg.run(x)) < 0.8 * np.linalg.norm(plain.run(x))  # noise shrinks
    mtime = reg.path.stat().st_mtime_ns
    assert load_system("linear-mod", "small", mmse=1.0, bench=bench).path.stat().st_mtime_ns == mtime  # cached
    assert load_system("linear-mod", "small", mmse=0.0, bench=bench).path == plain.path


def test_a_run_key_names_the_regularisation_only_when_there_is_one():
    base = RunSpec("linear-mod", 14.0, 0.16, 1.0, 5, 0.1)
    assert "_a" not in base.key  # the keys of earlier sweeps still resume
    assert RunSpec("linear-mod", 14.0, 0.16, 1.0, 5, 0.1, mmse=0.1).key == base.key + "_a0.1"
