"""ELT toy: the petal-segmented DM (petal pistons are DM degrees of freedom) and the low-wind-effect petal pistons."""

from __future__ import annotations

import numpy as np
import pytest

from conftree import ConfigError
from sim_hw import build_bench, load_sim_config
from sim_hw.pupils import petal_masks


@pytest.fixture(scope="module", params=[False, True], ids=["continuous", "segmented"])
def bench(request):
    return build_bench(load_sim_config("elt_toy", {"dm": {"segmented": request.param}}))


def test_a_petal_step_is_a_dm_degree_of_freedom_only_on_the_segmented_mirror(bench):
    pm = petal_masks(bench.n, 6.5)
    step = (pm[0].astype(float) - pm[3])[bench.mask]
    infl = bench.dm.influence(bench.mask)
    fit, *_ = np.linalg.lstsq(infl, step, rcond=None)
    rel = np.linalg.norm(step - infl @ fit) / np.linalg.norm(step)
    if bench.cfg.dm.segmented:
        assert rel < 1e-4                      # exact: a segment's actuators sum to a rigid piston
    else:
        assert rel > 0.05                      # a continuous DM smears the step across the spider


def test_a_segmented_actuator_moves_its_own_petal_only_and_modes_stay_exact():
    b = build_bench(load_sim_config("elt_toy"))            # the shipped config: segmented
    assert b.cfg.dm.segmented and b.dm.segments is not None
    pm = petal_masks(b.n, 6.5)
    cmd = np.zeros((14, 14), np.float32)
    cmd[3, 9] = 1.0
    surf = b.dm.surface_um(cmd)
    moved = [bool(np.abs(surf[pm[k]]).max() > 0) for k in range(6)]
    assert sum(moved) == 1
    np.testing.assert_allclose(b.dm.influence(b.mask)[:, 3 * 14 + 9], surf[b.mask], atol=1e-6)
    modes = b.modes
    a = np.random.default_rng(0).normal(0.0, 10.0, modes.n_modes).astype(np.float32)
    opd = b.dm.opd_nm((modes.m2c @ a).reshape(14, 14))
    np.testing.assert_allclose(opd[b.mask], modes.opd_nm(a)[b.mask], atol=1e-3)
    ph = modes.phase[:, b.mask]
    np.testing.assert_allclose(ph @ ph.T / b.mask.sum(), np.eye(modes.n_modes), atol=1e-5)
    for i in range(5):                          # the first five modes are pure petal pistons
        x = modes.phase[i]
        flat = sum(pm[k] * x[pm[k] & b.mask].mean() for k in range(6))
        assert np.mean(((x - flat)[b.mask]) ** 2) < 1e-3 * np.mean(x[b.mask] ** 2)


def test_lwe_petal_pistons_have_the_configured_rms_and_no_global_piston():
    b = build_bench(load_sim_config("elt_toy", {"atmosphere": {"lwe_petal_rms_nm": 80.0}}))
    t = np.linspace(0.0, 300.0, 30001)
    p = np.array([b.atmosphere.petal_pistons_nm(ti) for ti in t])
    assert np.abs(p.sum(axis=1)).max() < 1e-9
    assert np.sqrt(np.mean(p**2)) == pytest.approx(80.0, rel=0.1)
    pm = petal_masks(b.n, 6.5)
    plain = build_bench(load_sim_config("elt_toy"))
    diff = b.atmosphere.opd_nm(1.0) - plain.atmosphere.opd_nm(1.0)       # same screens, plus the pistons
    for k in range(6):
        np.testing.assert_allclose(diff[pm[k]], b.atmosphere.petal_pistons_nm(1.0)[k], atol=1e-3)
    with pytest.raises(ConfigError, match="atmosphere.lwe_petal_rms_nm"):
        load_sim_config("small", {"atmosphere": {"lwe_petal_rms_nm": 50.0}})
    with pytest.raises(ConfigError, match="dm.segmented"):
        load_sim_config("small", {"dm": {"segmented": True}})
