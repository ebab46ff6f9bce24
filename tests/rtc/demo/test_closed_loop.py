"""End to end, as a user runs it: `rtc demo` on the small config (the simulated bench and the daemon as separate
processes on streams, lockstep, fixed seed), short runs of the three systems. The CNN on the unmodulated pyramid
and the linear reconstructor on the modulated one must raise the Strehl well above open loop; the linear
reconstructor on the unmodulated pyramid must be reported for what it does (it runs through, and does worse than
the CNN on the same sensor); the table, the curves and summary.json must carry one long-exposure number."""

from __future__ import annotations

import contextlib
import io
import json
import os

import numpy as np
import pytest

from rtc.cli import demo as demo_cli

FRAMES = 300
SETTLE = 60
SEED = 3

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    saved = os.environ.pop("MILK_SHM_DIR", None)
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            code = demo_cli.main(["--frames", str(FRAMES), "--settle", str(SETTLE), "--seed", str(SEED),
                                  "--out", str(out), "--quiet"])
    finally:
        if saved is not None:
            os.environ["MILK_SHM_DIR"] = saved
    summary = json.loads((out / "summary.json").read_text())
    return code, buf.getvalue(), summary, out


def _row(summary: dict, case: str) -> dict:
    return next(r for r in summary["cases"] if r["case"] == case)


def test_all_three_systems_ran_through_their_shipped_configs(demo_run):
    code, _, summary, out = demo_run
    assert code == 0
    assert [r["case"] for r in summary["cases"]] == ["cnn-unmodulated", "linear-modulated", "linear-unmodulated"]
    for r in summary["cases"]:
        assert r["outcome"] != "failed", r["outcome_detail"]
        assert r["sim_returncode"] == 0 and r["daemon_returncode"] == 0
        assert r["frames_processed"] >= FRAMES - 5 and r["missed_frames"] == 0
        # the demo reads the science stream as it goes: a few frames may pass unread on a busy machine
        assert r["long_exposure_psfs"] > 10 and r["science_frames_missed"] <= 0.05 * r["long_exposure_psfs"]
    assert summary["settings"]["loop_configs"]["linear-unmodulated"]["shipped"].endswith("small_linear_unmod.toml")
    assert (out / "cnn-unmodulated" / "loop.toml").read_text().startswith("# small_cnn.toml with overrides")


@pytest.mark.parametrize("case", ["cnn-unmodulated", "linear-modulated"])
def test_closing_the_loop_raises_the_strehl_well_above_open_loop(demo_run, case):
    _, _, summary, _ = demo_run
    r, ol = _row(summary, case), summary["open_loop"]
    assert r["outcome"] == "closed", r["outcome_detail"]
    assert r["strehl_short"] > max(0.3, 3 * ol["strehl_short"]), (r["strehl_short"], ol["strehl_short"])
    assert r["strehl_long"] > 3 * ol["strehl_long"]
    assert r["resid_rms_nm"] < 0.5 * ol["resid_rms_nm"]


def test_the_linear_unmodulated_baseline_is_reported_for_what_it_does(demo_run):
    _, text, summary, _ = demo_run
    r, cnn = _row(summary, "linear-unmodulated"), _row(summary, "cnn-unmodulated")
    assert r["outcome"] in ("closed", "not closed", "diverged") or r["outcome"].startswith("tripped @")
    assert r["outcome_detail"] in text
    assert r["strehl_long"] < cnn["strehl_long"]    # same sensor, same turbulence: the CNN's gain
    if r["outcome"].startswith("tripped"):
        assert r["trips"] and r["trips"][0]["reason"] in r["outcome_detail"]


def test_one_long_exposure_number_in_table_curve_and_summary(demo_run):
    _, text, summary, _ = demo_run
    assert "strehl_long" in summary["definitions"]
    for r in summary["cases"]:
        curve = summary["strehl_vs_time"][r["case"]]
        assert r["strehl_long"] == curve["strehl_long"][-1]
        line = next(ln for ln in text.splitlines() if ln.startswith(r["case"] + " "))
        assert line.split()[2] == f"{r['strehl_long']:.3f}"
        assert [k for k in r if "strehl_long" in k] == ["strehl_long"]
        assert summary["settings"]["settle"] == SETTLE and curve["long_frames"][0] >= SETTLE
        assert np.allclose(curve["t_ms"], np.asarray(curve["frames"]) / 2.0)  # ms at 2 kHz


def test_the_figures_and_psfs_are_written(demo_run):
    pytest.importorskip("matplotlib")
    _, _, summary, out = demo_run
    for name in ("psfs.png", "strehl_vs_time.png", *(f"psf_{r['case']}.npy" for r in summary["cases"])):
        assert (out / name).stat().st_size > 1000, name
    psf = np.load(out / "psf_cnn-unmodulated.npy")
    h = psf.shape[0] // 2  # the long exposure on the optical axis: the cut-out's centre
    assert psf[h, h] == pytest.approx(_row(summary, "cnn-unmodulated")["strehl_long"], rel=1e-6)


def test_hil_replays_the_recorded_case_bit_exact_and_says_how_many_outputs_it_compared(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("MILK_SHM_DIR", raising=False)
    frames = 100
    code = demo_cli.main(["--only", "cnn", "--frames", str(frames), "--seed", str(SEED), "--hil", "--quiet",
                          "--out", str(tmp_path)])
    text = capsys.readouterr().out
    for stream in ("aol0_modeval", "dm00disp01"):
        line = next(ln for ln in text.splitlines() if ln.startswith(f"HIL cnn-unmodulated {stream}: compared"))
        assert f"compared {frames} outputs of {frames} recorded {stream} frames" in line, line
    assert text.count("PASS") == 2 and code == 0, text


def test_a_daemon_that_dies_is_reported_and_the_demo_neither_crashes_nor_hangs(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("MILK_SHM_DIR", raising=False)
    bad = tmp_path / "broken.onnx"
    bad.write_bytes(b"not an onnx model")
    code = demo_cli.main(["--only", "cnn", "--frames", "50", "--engine", f"cnn={bad}", "--quiet",
                          "--out", str(tmp_path / "out"), "--timeout", "120"])
    captured = capsys.readouterr()
    assert code == 1
    row = json.loads((tmp_path / "out" / "summary.json").read_text())["cases"][0]
    assert row["outcome"] == "failed" and row["outcome_detail"].startswith("the daemon exited with code 1")
    assert "broken.onnx" in row["outcome_detail"]           # the daemon's own reason, not just an exit code
    assert row["outcome_detail"] in captured.out


def test_the_lockstep_latencies_and_the_open_loop_strehl_are_explained(demo_run):
    """A lockstep run's latencies are not the daemon's real-time ones; an open-loop Strehl of a few per cent is a
    speckle's peak: the table and its notes say both, and summary.json defines them."""
    _, text, summary, _ = demo_run
    header = next(line for line in text.splitlines() if line.startswith("case "))
    assert "lockstep p50 us" in header and "DM lat" not in header
    assert "not the real-time latency" in text and "rtc bench loop" in text
    assert "speckle" in text
    assert "lockstep" in summary["definitions"]["latency"]
    assert "speckle" in summary["definitions"]["strehl_short_open_loop"]
