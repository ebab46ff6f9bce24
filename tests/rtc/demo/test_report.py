"""What the demo reports about a case (rtc.demo.report): what the loop did, one long-exposure number, and
figures that draw from the same numbers. Synthetic case results, no processes."""

from __future__ import annotations

import numpy as np
import pytest

from rtc.demo.report import outcome, summarise, summary, table
from rtc.demo.run import CaseResult

OL = {"frames": list(range(0, 400, 10)), "strehl": [0.07] * 40, "resid_rms_nm": [900.0] * 40, "strehl_long": 0.05,
      "psf_long": None,
      "conditions": {"config": "small", "r0_m": 0.16, "r0_wavelength_nm": 500.0, "layers": 7, "wind_m_s": 14.2,
                     "frame_rate_hz": 2000.0, "science_wavelength_nm": 1600.0, "lambda_over_d_per_px": 0.5,
                     "loop_delay_frames": 1.5, "modulation_lambda_over_d": 3.0}}


def _result(resid: list[float], settle: int = 100, label: str = "cnn-unmodulated", seed: int = 0) -> CaseResult:
    rng = np.random.default_rng(seed)
    res = CaseResult(label, settle=settle)
    for i, r in enumerate(resid):
        f = 10 * i
        res.frames.append(f)
        res.resid_rms_nm.append(r)
        res.strehl.append(float(np.exp(-(2 * np.pi * r / 1600) ** 2)))
        if f >= settle:
            psf = rng.random((16, 16)) * 0.01
            psf[8, 8] = res.strehl[-1]
            res.psf_sum = psf if res.psf_sum is None else res.psf_sum + psf
            res.psf_count += 1
            res.long_frames.append(f)
            res.strehl_long.append(float(res.psf_sum[8, 8] / res.psf_count))
    return res


def test_outcome_says_closed_tripped_diverged_or_failed():
    assert outcome(_result([800] + [100] * 39), 900)[0] == "closed"
    word, text = outcome(_result([800] + [400 * 1.05 ** i for i in range(39)]), 900)
    assert word == "diverged" and "without tripping" in text
    assert outcome(_result([800] + [600] * 39), 900)[0] == "not closed"
    res = _result([800] * 40)
    res.trips = [{"time_s": 0.0, "frame": 123, "reason": "DM saturation: 50 actuators at stroke"},
                 {"time_s": 1.0, "frame": 200, "reason": "x"}]
    word, text = outcome(res, 900)
    assert word == "tripped @123" and "frame 123: DM saturation" in text and "+1 more" in text
    res.failure = "the daemon exited with code 1"
    assert outcome(res, 900) == ("failed", "the daemon exited with code 1")


def test_one_long_exposure_number_in_the_row_the_table_and_summary():
    res = _result([800] + [100 + 10 * np.sin(i) for i in range(39)])
    row = summarise(res, OL, "CNN + unmodulated pyramid")
    assert row["strehl_long"] == res.strehl_long[-1] == pytest.approx(res.long_psf[8, 8], rel=1e-12)
    assert row["strehl_short"] == pytest.approx(np.median([s for f, s in zip(res.frames, res.strehl) if f >= 100]))
    text = table([row], OL, "header")
    line = next(ln for ln in text.splitlines() if ln.startswith("cnn-unmodulated "))
    assert line.split()[2] == f"{res.strehl_long[-1]:.3f}"
    js = summary({"magnitude": 8.0, "seed": 1, "frames": 400, "settle": 100}, OL, [row], [res])
    assert js["cases"][0]["strehl_long"] == js["strehl_vs_time"]["cnn-unmodulated"]["strehl_long"][-1]
    assert [k for k in js["cases"][0] if "long" in k and "strehl" in k] == ["strehl_long"]
    assert js["strehl_vs_time"]["cnn-unmodulated"]["t_ms"][:3] == [0.0, 5.0, 10.0]


def test_figures_are_written_with_the_conditions(tmp_path):
    pytest.importorskip("matplotlib")
    from rtc.demo.figures import conditions_title, figures

    res = [_result([800] + [100] * 39), _result([800] + [300] * 39, label="linear-modulated", seed=1)]
    ol = dict(OL, psf_long=np.full((16, 16), 1e-3))
    settings = {"magnitude": 8.0, "seed": 1, "frames": 400, "settle": 100}
    written = figures(tmp_path, res, ol, settings, {"cnn-unmodulated": "CNN", "linear-modulated": "linear"})
    assert written == [str(tmp_path / "strehl_vs_time.png"), str(tmp_path / "psfs.png")]
    assert all((tmp_path / n).stat().st_size > 10_000 for n in ("strehl_vs_time.png", "psfs.png"))
    title = conditions_title(settings, OL["conditions"])
    for part in ("magnitude 8", "seed 1", "r0 = 16 cm at 500 nm", "wind 14.2 m/s"):
        assert part in title


def test_progress_survives_frames_that_arrive_before_it_first_looks(monkeypatch, capsys):
    """Several science frames already collected when the progress loop first runs (a fast machine): the rate is
    only printed once time has passed since the first one (this was a division by zero in `rtc demo`)."""
    from rtc.demo import run as demo_run

    class Proc:
        def __init__(self, polls):
            self.polls, self.returncode = list(polls), None

        def poll(self):
            return self.polls.pop(0) if self.polls else 0

    clock = iter([100.0, 100.0, 106.0, 106.0, 112.0, 112.0])
    monkeypatch.setattr(demo_run.time, "monotonic", lambda: next(clock, 120.0))
    res = demo_run.CaseResult("cnn")
    res.frames, res.strehl, res.resid_rms_nm = [10, 20, 30], [0.5, 0.6, 0.7], [100.0, 90.0, 80.0]
    sim = Proc([None, None, None])
    daemon = Proc([None] * 10)

    def grow():  # the follower thread keeps adding science frames
        res.frames.append(res.frames[-1] + 10)
        res.strehl.append(0.7)
        res.resid_rms_nm.append(80.0)

    monkeypatch.setattr(demo_run.time, "sleep", lambda s: grow())
    assert demo_run._progress("cnn", sim, daemon, res, 1000, 600.0, quiet=False) == ""
    err = capsys.readouterr().err
    assert "frames/s" in err and "ETA" in err  # printed once time had passed, with a finite rate
