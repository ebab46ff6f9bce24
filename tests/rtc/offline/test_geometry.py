"""`rtc eval geometry`: where the pyramid's light goes, per pupil margin and engine crop border."""

from __future__ import annotations

import json

import pytest

from rtc.cli.eval import main as eval_main
from rtc.offline.geometry import measure_geometry


@pytest.fixture(scope="module")
def rows():
    return measure_geometry("small", (2,), (2, 0), magnitude=10.0, draws=4, progress=False)


def _row(rows, sensor, border):
    return next(r for r in rows if r["sensor"] == sensor and r["border_px"] == border)


def test_the_unmodulated_pyramid_loses_its_diffracted_light_to_the_zero_border(rows):
    u2, u0 = _row(rows, "unmodulated", 2), _row(rows, "unmodulated", 0)
    m2, m0 = _row(rows, "modulated", 2), _row(rows, "modulated", 0)
    # the unmodulated pupil edges ring into the gaps: a 2-px border takes ~1/4 of its light, ~1/20 of the modulated
    assert u2["light_on_engine"] < 0.85 < 0.9 < m2["light_on_engine"]
    assert u0["light_on_engine"] == pytest.approx(u0["light_on_detector"]) and u0["light_on_engine"] > 0.97
    assert m0["light_on_engine"] == pytest.approx(m0["light_on_detector"])
    for r in rows:
        assert 0 < r["light_on_engine"] <= r["light_on_detector"] <= 1.0 + 1e-6
        assert r["pupil_px"] == 20 and r["noise_nm"] > 0


def test_noise_ratios_refer_to_the_first_geometry_of_each_sensor(rows):
    assert _row(rows, "unmodulated", 2)["noise_ratio"] == 1.0 == _row(rows, "modulated", 2)["noise_ratio"]
    # the unmodulated pyramid is the more sensitive one at any border
    for b in (2, 0):
        assert _row(rows, "unmodulated", b)["noise_nm"] < _row(rows, "modulated", b)["noise_nm"]


def test_cli_prints_the_table_and_writes_one_object_per_case(tmp_path, capsys):
    path = tmp_path / "geometry.json"
    assert eval_main(["geometry", "--margins", "3", "--borders", "1", "--draws", "2", "--quiet",
                      "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "on engine" in out and "unmodulated" in out
    cases = json.loads(path.read_text())
    assert [(c["margin_px"], c["border_px"], c["sensor"]) for c in cases] == [(3, 1, "unmodulated"),
                                                                              (3, 1, "modulated")]
    assert {"light_on_detector", "light_on_engine", "noise_nm", "noise_ratio", "pupil_px"} <= set(cases[0])
    assert eval_main(["geometry", "--draws", "1"]) == 2
    assert eval_main(["geometry", "--margins", "2", "--borders", "0", "--draws", "0", "--quiet", "--json",
                      str(path)]) == 0                                # light fractions only: no calibration
    light_only = json.loads(path.read_text())
    assert light_only[0]["noise_nm"] is None and light_only[0]["light_on_engine"] > 0.97
    assert eval_main(["geometry", "--margins", "11", "--draws", "2", "--quiet"]) == 1   # pupil too small: named
    assert "wfs.pupil_margin_px" in capsys.readouterr().err
