"""The pieces behind ``rtc eval``'s handlers: the report (JSON before figures, the ``wrote`` line), argument
checks and text forms, titles, the open-loop cases (calibration fallback) and the noise table."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest

from rtc.offline.eval_report import (
    EvalReport,
    EvalUsageError,
    Figure,
    check_arguments,
    rates_text,
    split_systems,
)
from rtc.offline.eval_sweeps import (
    closed_loop_problems,
    closed_loop_title,
    parse_gains_at,
    parse_seeing,
    robustness_title,
)


def test_save_writes_the_json_before_the_figures_and_names_what_it_wrote(tmp_path):
    seen = []

    def draw(p):
        seen.append(json.loads((tmp_path / "sub" / "r.json").read_text()))  # the numbers are on disk already
        p.write_bytes(b"png")

    figs = (Figure(tmp_path / "a.png", draw), Figure(tmp_path / "b.png", draw))
    rep = EvalReport("t", {"x": [1, 2]}, tmp_path / "sub" / "r.json", figs)
    assert rep.save() == f"wrote {tmp_path / 'sub' / 'r.json'} and {tmp_path / 'a.png'} and {tmp_path / 'b.png'}"
    assert seen == [{"x": [1, 2]}] * 2 and (tmp_path / "b.png").read_bytes() == b"png"
    assert rep.to_json() == json.dumps({"x": [1, 2]}, indent=1)


def test_save_without_matplotlib_notes_it_or_raises_and_silent_figures_are_not_named(tmp_path):
    def no_mpl(p):
        raise ImportError("matplotlib")

    path = tmp_path / "r.json"
    assert EvalReport("t", [], path, (Figure(tmp_path / "a.png", no_mpl),)).save() == (
        f"wrote {path} (no PNG: matplotlib not installed)")
    assert EvalReport("t", [], path, (Figure(tmp_path / "a.png", no_mpl),), name_figures=False).save() == (
        f"wrote {path}")
    with pytest.raises(ImportError):
        EvalReport("t", [], path, (Figure(tmp_path / "a.png", no_mpl),), needs_matplotlib=True).save()
    assert json.loads(path.read_text()) == []  # written before the figure failed
    assert EvalReport("t", [1], None).save() == ""  # not asked: nothing written


def test_argument_helpers():
    with pytest.raises(EvalUsageError, match="^a; b$"):
        check_arguments(["a", "", "b"])
    check_arguments([])
    assert split_systems("linear-mod,,cnn-unmod,") == ("linear-mod", "cnn-unmod")
    assert split_systems(["a", ""]) == ("a",)
    assert rates_text([0.0, None, 1000.0, 2500.5]) == "the config's rate, the config's rate, 1000 Hz, 2500.5 Hz"


def test_seeing_and_gains_at_text_forms_and_their_problems():
    from rtc.offline.closed_loop import SweepConfig

    assert parse_seeing(["0.16:1", "0.1:2:50"]) == ((0.16, 1.0), (0.1, 2.0, 50.0))
    assert parse_seeing(["0.16:x"]) == ((),)
    assert parse_gains_at(["4:0.7,0.9", "14:0.05"]) == ((4.0, (0.7, 0.9)), (14.0, (0.05,)))
    ((m, gs),) = parse_gains_at(["4"])
    assert math.isnan(m) and gs == ()
    ok = SweepConfig()
    assert closed_loop_problems(ok, workers=2) == []
    for bad, workers in ((SweepConfig(systems=("banana",)), 1), (SweepConfig(seeing=parse_seeing(["0.16"])), 1),
                         (SweepConfig(gains_at=parse_gains_at(["4:x"])), 1), (SweepConfig(frames=10, settle=20), 1),
                         (SweepConfig(controlled=(0.0,)), 1), (SweepConfig(frame_rates=(0.5,)), 1), (ok, 0)):
        (msg,) = closed_loop_problems(bad, workers)
        assert msg.startswith("bad arguments (systems ")
    assert "['banana']" in closed_loop_problems(SweepConfig(systems=("banana",)))[0]


def test_titles_say_what_ran():
    from rtc.offline.closed_loop import SweepConfig
    from rtc.offline.robustness import RobustnessConfig

    one = closed_loop_title(SweepConfig(sim="small", frames=100, settle=20, seeds=(1, 2)))
    assert one == ("Closed loop, small config, lockstep at the config's rate, 100 frames (20 settling), seeds 1, 2\n"
                   "best per point of: loop gain; high-order factor (linear + modulated: 1, 1.5)")
    assert "MMSE regularisation (linear: 0, 0.1)" in closed_loop_title(SweepConfig(mmse=(0.0, 0.1)))
    assert "high-order" not in closed_loop_title(SweepConfig(systems=("cnn-unmod",)))
    two = closed_loop_title(SweepConfig(frame_rates=(0.0, 1000.0), controlled=(1.0, 0.5)))
    assert "lockstep," in two and "frame rate (the config's rate, 1000 Hz)" in two
    assert "fraction of modes controlled (1, 0.5)" in two
    cfg = RobustnessConfig(seeds=(3,), gains=(0.3, 0.5), og_tracking=True, track_probes=4)
    title = robustness_title(cfg, [{"r0_m": 0.12}])
    assert title.startswith("Robustness, small config, magnitude 8, r0 0.12 m at 500 nm, seed 3, 2000 frames")
    assert "gain: best of 0.3, 0.5 per case" in title and "(4 modes dithered" in title and "dashed" not in title
    assert "r0 nan m" in robustness_title(RobustnessConfig(), []) and "per system, the best" in robustness_title(
        RobustnessConfig(), [])


def test_noise_table_gives_each_cell_its_ratio_to_the_unmodulated_linear_case():
    from rtc.offline.eval_open_loop import noise_text

    case = {"noise_nm": [10.0], "response": [1.0], "response_noisy": [0.9], "noise_referred_nm": [11.0]}
    res = {"working_point_rms_nm": [50.0],
           "cases": [{"case": "unmod+cnn", **{k: [2 * v[0]] for k, v in case.items()}},
                     {"case": "unmod+linear", **case}]}
    lines = noise_text(res).splitlines()
    assert len(lines) == 8 and lines[0].lstrip().startswith("noise, working point nm |")
    assert lines[1].split("|")[1].strip() == "20 (2.00x)" and lines[1].split("|")[2].strip() == "10 (1.00x)"
    assert lines[1].split("|")[0].strip() == "50.0"


def test_linear_case_calibrates_a_missing_default_loads_a_present_one_and_refuses_a_missing_named_one(
        tmp_path, monkeypatch):
    from engines import load_engine
    from rtc.offline.calibrate import SimBackend, calibrate, save_calibration
    from rtc.offline.eval_cases import linear_case
    from tests.rtc.offline.fake_bench import FakeBench

    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))  # where the fallback calibration goes
    bench = FakeBench()
    models = tmp_path / "models"
    models.mkdir()
    eng, src = linear_case(None, "fake_linear_mod.npz", bench, "fake", True, progress=False, models_dir=models)
    assert Path(src).name == "fake_linear_mod.npz" and Path(src).is_relative_to(tmp_path / "tmp")
    ref = {m: load_engine(save_calibration(tmp_path / f"{m}.npz", calibrate(SimBackend(bench, m), progress=False),
                                           basis_id="fake-12")) for m in (False, True)}
    a = np.zeros(12)
    a[5] = 2.0
    x = SimBackend(bench, True).sensor.sense(a, math.nan, np.random.default_rng(1))  # mode 5 seen, modulated
    assert np.linalg.norm(eng.run(x) - a) < 0.03 * 2.0                   # reconstructed: a working calibration
    assert np.allclose(eng.run(x), ref[True].run(x), atol=1e-5)        # of the modulated pyramid
    assert not np.allclose(eng.run(x), ref[False].run(x), atol=1e-2)
    shipped = models / "fake_linear_unmod.npz"
    shipped.write_bytes((tmp_path / "False.npz").read_bytes())
    eng, src = linear_case(None, shipped.name, bench, "fake", False, progress=False, models_dir=models)
    assert src == str(shipped) and np.allclose(eng.run(x), ref[False].run(x))
    with pytest.raises(FileNotFoundError, match="no such linear reconstructor"):
        linear_case(str(models / "typo.npz"), shipped.name, bench, "fake", False, progress=False, models_dir=models)
