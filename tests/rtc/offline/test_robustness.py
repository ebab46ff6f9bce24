"""Robustness evaluation: NCPA on the science path only, the zeropoint compensates it, the CLI end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rtc.offline.loopsim import oracle_reconstructor, simulate
from rtc.offline.robustness import RobustnessConfig, choose, ncpa_map, table


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))


@pytest.fixture(scope="module")
def still_bench(tmp_path_factory):
    """Small bench with no turbulence and a noiseless camera: only the NCPA and the loop act."""
    import os

    os.environ.setdefault("UPWFS_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "upwfs-cache"))
    from sim_hw import build_bench, load_sim_config

    cfg = load_sim_config("small", {"atmosphere": {"enabled": False}, "camera": {"model": "noiseless"}})
    return build_bench(cfg, seed=1)


def _tilt_free_rms(opd: np.ndarray, mask: np.ndarray) -> float:
    """rms after removing piston and tip-tilt (which move the PSF, not its peak)."""
    y, x = np.indices(opd.shape)
    a = np.stack([np.ones(mask.sum()), x[mask], y[mask]], axis=1)
    v = opd[mask].astype(np.float64)
    return float(np.sqrt(np.mean((v - a @ np.linalg.lstsq(a, v, rcond=None)[0]) ** 2)))


def test_ncpa_is_on_the_science_path_only(still_bench):
    bench = still_bench
    n = bench.modes.n_modes
    oracle = oracle_reconstructor(bench, n)
    seen: dict[str, list[np.ndarray]] = {"plain": [], "ncpa": []}

    def recording(name):
        def reconstruct(frame):
            seen[name].append(frame.raw.copy())
            return oracle(frame)
        return reconstruct

    ncpa = ncpa_map(bench, 150.0, 3.0, seed=1)
    plain = simulate(bench, False, recording("plain"), n, gain=0.0, frames=30, settle=0, strehl_every=5)
    aberr = simulate(bench, False, recording("ncpa"), n, gain=0.0, frames=30, settle=0, strehl_every=5,
                     science_opd_nm=ncpa)
    assert all(np.array_equal(a, b) for a, b in zip(seen["plain"], seen["ncpa"]))   # the WFS never sees it
    assert plain.strehl_long == pytest.approx(1.0, abs=1e-3)
    sigma = _tilt_free_rms(ncpa, bench.mask)
    expect = np.exp(-(2 * np.pi * sigma / bench.cfg.science.wavelength_nm) ** 2)
    assert expect < 0.95 and aberr.strehl_long == pytest.approx(expect, abs=0.01)
    assert np.median(aberr.resid_rms_nm) == pytest.approx(150.0, rel=1e-3)     # the science-path residual


def test_zeropoint_makes_the_loop_cancel_the_ncpa(still_bench):
    bench = still_bench
    n = bench.modes.n_modes
    ncpa = ncpa_map(bench, 100.0, 3.0, seed=2)
    coeffs = bench.modes.project(ncpa)
    oob = np.sqrt(100.0**2 - coeffs @ coeffs)
    kw = dict(gain=0.5, leak=0.0, frames=120, settle=60, science_opd_nm=ncpa)
    without = simulate(bench, False, oracle_reconstructor(bench, n), n, **kw)
    with_zp = simulate(bench, False, oracle_reconstructor(bench, n), n, zeropoint=-coeffs, record=True, **kw)
    assert np.median(without.resid_rms_nm) == pytest.approx(100.0, rel=0.01)   # the loop holds the WFS flat
    assert np.median(with_zp.resid_rms_nm) == pytest.approx(oob, rel=0.05)     # only the out-of-band part left
    assert np.median(with_zp.resid_rms_nm) < 0.5 * np.median(without.resid_rms_nm)
    assert with_zp.strehl_long > without.strehl_long + 0.05
    assert np.allclose(with_zp.meas_modes[-1], -coeffs, atol=0.05)         # converged to modeval = zeropoint


def test_no_zeropoint_and_no_ncpa_is_the_plain_loop(still_bench):
    bench = still_bench
    n = bench.modes.n_modes
    zeros = np.zeros(n, np.float32)
    a = simulate(bench, False, oracle_reconstructor(bench, n), n, gain=0.4, frames=40, settle=10)
    b = simulate(bench, False, oracle_reconstructor(bench, n), n, gain=0.4, frames=40, settle=10, zeropoint=zeros,
                 science_opd_nm=np.zeros((bench.n, bench.n), np.float32))
    assert a.resid_rms_nm == b.resid_rms_nm and a.strehl_long == b.strehl_long


def _run(system, kind, value, gain, strehl, closes=True):
    return {"system": system, "kind": kind, "value": value, "seed": 1, "gain": gain, "strehl_long": strehl,
            "residual_nm": 100.0, "diverged": False, "closes": closes}


def test_the_best_gain_is_chosen_per_case_and_zero_is_the_shared_nominal_run():
    cfg = RobustnessConfig(systems=("cnn-unmod",), gains=(0.3, 0.5), dm_shift=(0.0, 0.2), dm_rotation=(),
                           wfs_shift=(), ncpa=(0.0,))
    runs = {f"cnn-unmod_nominal0_s1_g{g:g}": _run("cnn-unmod", "nominal", 0.0, g, s) for g, s in ((0.3, 0.7),
                                                                                                   (0.5, 0.8))}
    runs |= {f"cnn-unmod_dm_shift0.2_s1_g{g:g}": _run("cnn-unmod", "dm_shift", 0.2, g, s, closes=False)
             for g, s in ((0.3, 0.4), (0.5, 0.3))}
    rows = choose(cfg, runs)
    assert [(r["kind"], r["value"], r["gain"], r["unit"]) for r in rows] == [
        ("dm_shift", 0.0, 0.5, "pitch"), ("dm_shift", 0.2, 0.3, "pitch"), ("ncpa", 0.0, 0.5, "nm")]
    assert "*" in table(rows) and "0.800" in table(rows)


def test_config_problems_are_named():
    assert RobustnessConfig().problems() == []
    assert "systems" in RobustnessConfig(systems=("banana",)).problems()[0]
    assert "dm_rotation" in RobustnessConfig(dm_rotation=(90.0,)).problems()[0]
    assert "give --gains" in RobustnessConfig(magnitude=9.5).problems()[0]
    assert RobustnessConfig(magnitude=9.5, gains=(0.4,)).problems() == []


def test_cli_runs_end_to_end_and_writes_the_documented_keys(tmp_path):
    from rtc.cli.eval import main

    jpath, png = tmp_path / "r.json", tmp_path / "r.png"
    argv = ["robustness", "--systems", "cnn-unmod", "--dm-shifts", "0", "0.3", "--rotations", "--wfs-shifts",
            "--ncpa", "50", "--frames", "200", "--settle", "50", "--workers", "1", "--out", str(tmp_path / "o"),
            "--json", str(jpath), "--png", str(png), "--quiet"]
    assert main(argv) == 0
    rows = json.loads(jpath.read_text())
    assert [(r["kind"], r["value"]) for r in rows] == [("dm_shift", 0.0), ("dm_shift", 0.3), ("ncpa", 50.0)]
    keys = {"system", "kind", "value", "unit", "magnitude", "seed", "gain", "strehl_long", "strehl_short",
            "residual_nm", "diverged"}
    assert all(keys <= set(r) for r in rows)
    assert rows[0]["gain"] == 0.7 and rows[0]["strehl_long"] > 0.3                   # the README's gain, closed
    assert rows[2]["ncpa_oob_nm"] > 0 and rows[2]["residual_nm"] > rows[0]["residual_nm"]
    assert rows[2]["offset_reached"] > 0.3 and "offset_error_nm" in rows[2]
    assert not any(k.startswith("og_") for r in rows for k in r)        # no optical-gain runs unless asked
    assert png.stat().st_size > 10000
    assert len(list((tmp_path / "o" / "runs").glob("*.json"))) == 3


def test_cli_og_compensation_adds_compensated_ncpa_rows(tmp_path):
    from rtc.cli.eval import main

    jpath, png = tmp_path / "r.json", tmp_path / "r.png"
    argv = ["robustness", "--systems", "cnn-unmod", "--dm-shifts", "--rotations", "--wfs-shifts", "--ncpa", "0", "50",
            "--og-compensation", "--og-iterations", "1", "--og-maps", "2", "--og-eps", "15", "--og-noisy",
            "--frames", "200", "--settle", "50",
            "--workers", "1", "--out", str(tmp_path / "o"), "--json", str(jpath), "--png", str(png), "--quiet"]
    assert main(argv) == 0
    rows = json.loads(jpath.read_text())
    assert [(r["value"], r["og_compensation"]) for r in rows] == [(0.0, False), (0.0, True), (50.0, False),
                                                                  (50.0, True)]
    plain, comp = rows[2], rows[3]
    assert "og_gains" not in plain and len(comp["og_gains"]) == 140 and len(comp["og_history"]) == 1
    # the CNN under-reads at the closed-loop working point (README: optical gain below 1)
    assert 0.2 < comp["og_min"] <= comp["og_mean"] < 1.0 and comp["og_maps"] == 2
    assert comp["og_noisy"] and comp["og_eps_nm"] == 15.0
    assert {"offset_reached", "offset_error_nm", "ncpa_oob_nm"} <= set(comp)
    assert rows[1]["strehl_long"] == rows[0]["strehl_long"]            # zero NCPA: the one shared nominal run
    assert len(list((tmp_path / "o" / "runs").glob("*.json"))) == 3
    assert png.stat().st_size > 10000


def test_table_marks_compensated_rows_with_their_gain():
    rows = [{**_run("linear-mod", "ncpa", 50.0, 0.7, s), "unit": "nm", "og_compensation": og}
            for s, og in ((0.57, False), (0.71, True))]
    rows[1] |= {"og_mean": 0.773}
    text = table(rows)
    assert "ncpa 50 nm x OG" in text and "g 0.77" in text and "0.570" in text and "0.710" in text


@pytest.mark.parametrize("argv", [["--systems", "banana"], ["--frames", "10", "--settle", "20"],
                                  ["--rotations", "90"], ["--magnitude", "9.5"], ["--ncpa", "-5"],
                                  ["--workers", "0"], ["--dm-shifts", "x"], ["--og-eps", "0"],
                                  ["--og-iterations", "0"]])
def test_cli_usage_errors_exit_2(argv, tmp_path):
    from rtc.cli.eval import main

    assert main(["robustness", "--out", str(tmp_path), *argv]) == 2
