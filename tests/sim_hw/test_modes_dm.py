"""Deformable mirror and modal basis: influence functions, stroke, orthonormality, M2C, cache, bad counts."""

from __future__ import annotations

import numpy as np
import pytest

from conftree import ConfigError
from sim_hw import DeformableMirror, build_modal_basis, load_sim_config
from sim_hw.modes import cache_dir, fourier_candidates
from sim_hw.pupils import elt_toy_pupil, petal_masks


def test_influence_function_has_the_configured_crosstalk():
    cfg = load_sim_config("small", {"dm": {"n_act": 10}}).dm
    dm = DeformableMirror(cfg, 650, 6.5)     # 1 cm pixels: actuators 5 and 6 sit on pixels 357 and 422
    cmd = dm.flat()
    cmd[5, 5] = 1.0
    prof = dm.profiles[:, 5]
    assert prof.argmax() == 357
    assert prof[422] == pytest.approx(0.15, rel=1e-6)
    surf = dm.surface_um(cmd)
    assert surf.max() == pytest.approx(1.0, rel=1e-5)
    assert dm.opd_nm(cmd).max() == pytest.approx(2000.0, rel=1e-5)


def test_stroke_limit_clips_and_counts(small_bench):
    dm = small_bench.dm
    cmd = dm.flat()
    cmd[3, 3], cmd[4, 4] = 10.0, -10.0
    dm.surface_um(cmd)
    assert dm.clipped == 2
    assert np.abs(dm.clip(cmd)).max() == pytest.approx(dm.stroke_um)


def test_modes_are_orthonormal_on_the_pupil(small_bench):
    modes = small_bench.modes
    assert modes.n_modes == 140
    ph = modes.phase[:, modes.mask].astype(np.float64)
    gram = ph @ ph.T / modes.mask.sum()
    assert np.abs(gram - np.eye(modes.n_modes)).max() < 1e-4
    assert np.abs(ph.mean(axis=1)).max() < 5e-3       # orthogonal to the DM-fitted piston: nearly piston-free


def test_m2c_reproduces_the_modes_on_the_dm(small_bench):
    modes, dm = small_bench.modes, small_bench.dm
    a = np.random.default_rng(0).normal(0, 0.5, modes.n_modes).astype(np.float32)
    opd = dm.opd_nm(modes.m2c @ a) * modes.mask
    assert dm.clipped == 0
    assert np.abs(opd - modes.opd_nm(a)).max() < 1e-3 * np.abs(opd).max()
    assert np.allclose(modes.project(opd), a, atol=1e-3)
    assert np.abs(modes.c2m @ modes.m2c - np.eye(modes.n_modes)).max() < 1e-3


def test_lowest_modes_are_tip_and_tilt(small_bench):
    f = small_bench.modes.frequencies
    assert sorted(map(tuple, np.abs(f[:4]))) == [(0, 1), (0, 1), (1, 0), (1, 0)]
    assert len(fourier_candidates(2.0)) == 2 * 6       # |k| <= 2 in a half plane: 6 frequencies, cos + sin


def test_too_many_modes_is_a_config_error_naming_the_key(small_bench):
    cfg = load_sim_config("small", {"modes": {"n_modes": 500}})
    with pytest.raises(ConfigError, match=r"modes\.n_modes"):
        build_modal_basis(cfg, small_bench.dm, small_bench.pupil)


def test_slow_builds_are_cached_and_reloaded(small_bench, monkeypatch, tmp_path):
    import sim_hw.modes as md

    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path))
    times = iter([0.0, 10.0])                                   # pretend the build took 10 s
    monkeypatch.setattr(md.time, "perf_counter", lambda: next(times))
    cfg = load_sim_config("small")
    first = build_modal_basis(cfg, small_bench.dm, small_bench.pupil)
    assert cache_dir() == tmp_path and len(list(tmp_path.glob("modes-*.npz"))) == 1
    again = build_modal_basis(cfg, small_bench.dm, small_bench.pupil)   # from disk: no timer calls left
    assert np.array_equal(first.m2c, again.m2c)


def test_petal_modes_come_first_for_the_elt_toy():
    cfg = load_sim_config("elt_toy")
    n = cfg.wfs.n_pupil
    pupil = elt_toy_pupil(n)
    dm = DeformableMirror(cfg.dm, n, 6.5)
    modes = build_modal_basis(cfg, dm, pupil)
    petals = petal_masks(n)
    # The first five modes live in the span of the (DM-fitted) petal pistons: nearly flat within each petal.
    ph = modes.phase[:5]
    for p in petals:
        sel = p & modes.mask
        within = ph[:, sel].std(axis=1)
        assert np.all(within < 0.6 * np.abs(ph[:, modes.mask]).max(axis=1))
    assert np.isnan(modes.frequencies[:5]).all()
