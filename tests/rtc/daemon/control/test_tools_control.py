"""The operator's tools through the client and ``rtc ctl`` against a running daemon (loop thread, control server,
a camera at ~200 Hz): og on/off/status, gains optimise, predictor fit/on/off/status, shadow load/off/status (its
skip count rising when it is too slow for the frame period), handover; refusals carry the reason."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rtc.cli import ctl
from rtc.client import CommandRefused, LoopClient, ParamRefused, SwapRefused
from streams import Stream
from tests._util import wait_until as _wait
from tests.rtc.daemon.control.test_server import _linear, run_daemon

TOOLS = {"modal_gains": {"pol_ring_frames": 300}, "og_tracking": {"probes": 2, "window": 40}}


@pytest.fixture
def tools_daemon(loop_config, camera, kit):
    yield from run_daemon(loop_config, camera, kit, **TOOLS)


@pytest.fixture
def client(tools_daemon):
    loop, call, cfg = tools_daemon
    with LoopClient(cfg.control.endpoint, cfg.control.telemetry_endpoint, timeout=10.0) as c:
        yield loop, c, cfg


def test_og_on_off_and_status_through_the_client(client):
    loop, c, cfg = client
    assert c.og("status") == {"og": None} and c.status()["og"] is None
    assert c.loop(True)  # the tracker dithers and estimates while the loop is closed
    on = c.og("on")
    assert on["tracking"] and on["applied"] and on["probes"] == [0, 5] and on["window"] == 40
    assert _wait(lambda: c.og("status")["og"]["windows"] >= 2, 10.0)
    st = c.og("status")["og"]
    assert st["tracking"] and st["optical_gains"].shape == (6,) and st["last_window"]["probes"][0]["mode"] == 0
    # a flat wavefront without a plant: the sensor never sees the dither, every probe is held, with the reason
    assert st["held"] and "probes held" in st["last_window"]["hold_reason"]
    s = Stream.open(loop.name("og"))  # created at `og on`
    try:
        assert s.shape == (6,) and s.cnt0 >= 1
    finally:
        s.close()
    assert c.status()["og"]["tracking"]
    assert c.og("off") == {"tracking": False, "applied": True}
    assert c.og("status")["og"]["tracking"] is False and loop.kernel.og is None
    with pytest.raises(CommandRefused, match="og: field 'action' must be"):
        c.og("maybe")


def test_gains_optimise_through_the_client(client):
    loop, c, cfg = client
    with pytest.raises(ParamRefused, match="keeps 300"):
        c.gains_optimise(400)
    with pytest.raises(ParamRefused, match="fewer than a Welch segment"):
        c.gains_optimise(100)
    assert _wait(lambda: c.status()["pol_ring"]["held"] >= 300, 15.0)
    before = c.get("gain_factors")
    dry = c.gains_optimise(300, dry_run=True)
    assert dry["dry_run"] and not dry["applied"] and len(dry["table"]) == 6
    assert set(dry["table"][0]) >= {"mode", "old_gain", "new_gain", "expected_residual_nm"}
    np.testing.assert_array_equal(c.get("gain_factors"), before)
    done = c.gains_optimise(300)
    assert done["applied"]
    after = c.get("gain_factors")
    np.testing.assert_allclose(after, done["gain_factors"])
    assert not np.array_equal(after, before)


def test_predictor_fit_on_off_status_through_the_client(client):
    loop, c, cfg = client
    st = c.predictor("status")["predictor"]
    assert st == {"enabled": False, "fitted": False, "driven": 0, "summary": None, "table": None}
    assert _wait(lambda: c.status()["pol_ring"]["held"] >= 300, 15.0)
    fit = c.predictor("fit")
    assert fit["installed"] and fit["frames"] == 300 and len(fit["table"]) == 6
    # a flat wavefront: nothing to predict, every mode falls back to the integrator, with the reason
    assert fit["summary"]["driven"] == 0 and all(r["method"] == "integrator" and r["reason"] for r in fit["table"])
    assert c.predictor("on")["enabled"] and c.status()["predictor"]["enabled"]
    assert c.predictor("off") == {"enabled": False, "applied": True, "fitted": True, "driven": 0}
    with pytest.raises(ParamRefused, match="too few"):
        c.predictor("fit", frames=20)


def test_shadow_load_status_off_and_a_handover_through_the_client(client, tmp_path):
    loop, c, cfg = client
    assert c.shadow("status") == {"shadow": None}
    with pytest.raises(SwapRefused, match="shadow refused: .*no such file"):
        c.shadow("load", tmp_path / "missing.npz")
    with pytest.raises(CommandRefused, match="handover refused: no shadow engine"):
        c.handover()
    other = _linear(tmp_path / "other.npz", loop.engine, scale=2.0)
    first = loop.engine
    rep = c.shadow("load", other)
    assert rep["loaded"] and rep["reference_max_err_nm"] < 1e-3
    assert _wait(lambda: c.shadow("status")["shadow"]["runs"] >= 70, 10.0)
    sh = c.shadow("status")["shadow"]
    assert sh["engine"] == str(other) and sh["rms_diff_nm"].shape == (6,) and sh["skipped"] == 0
    s = Stream.open(loop.name("modeval_shadow"))
    try:
        assert s.cnt0 >= 1 and s.shape == (6,)
    finally:
        s.close()
    summary = c.status()["shadow"]  # the summary; the per-mode agreement in `shadow status` and the telemetry
    assert summary["runs"] >= 70 and "rms_diff_nm" not in summary and "correlation_median" in summary
    tel = loop.telemetry()["shadow"]
    assert tel["rms_diff_nm"].shape == (6,)
    ho = c.handover(bumpless=False)
    assert ho["switched"] and ho["engine"] == str(other) and ho["predicted_step_um"] < 1e-6  # y = 0: no mismatch
    assert c.status()["engine"] == str(other) and c.shadow("status")["shadow"]["engine"] != str(other)
    assert loop.shadow.engine is first  # the old primary is the shadow now
    assert _wait(lambda: loop.shadow.runs >= 70, 10.0)
    back = c.handover()  # bumpless (the config's default): the ramp is skipped while the loop is open
    assert back["switched"] and back["bumpless"] and loop.engine is first
    assert c.shadow("off")["applied"] and c.shadow("status") == {"shadow": None}


def test_the_shadow_is_skipped_and_counted_when_it_would_make_the_loop_miss_its_next_frame(client):
    loop, c, cfg = client
    assert c.shadow("load", cfg.engine.path)["loaded"]
    assert _wait(lambda: c.shadow("status")["shadow"]["runs"] >= 10, 10.0)
    sh = loop.shadow
    real = sh.engine.run

    def slow(x, out=None):  # 30 ms: six camera periods
        time.sleep(0.03)
        return real(x, out=out)
    sh.engine.run = slow
    runs0 = sh.runs
    assert _wait(lambda: c.shadow("status")["shadow"]["skipped"] >= 40, 15.0)
    st = c.shadow("status")["shadow"]
    assert st["cost_us"] > 5000 and st["runs"] - runs0 < 10  # learnt it is slow, then skipped
    n = loop.timer.frames
    assert _wait(lambda: loop.timer.frames > n + 20, 5.0)  # the loop keeps its frames meanwhile
    sh.engine.run = real


def test_rtc_ctl_prints_the_tools_tables(client, capsys, tmp_path):
    loop, c, cfg = client
    ep = ["--endpoint", cfg.control.endpoint]
    assert ctl.main([*ep, "loop", "on"]) == 0
    assert ctl.main([*ep, "og", "on"]) == 0
    assert _wait(lambda: c.og("status")["og"]["windows"] >= 1, 10.0)
    capsys.readouterr()
    assert ctl.main([*ep, "og", "status"]) == 0
    out = capsys.readouterr().out
    assert "tracking on" in out and "amplitude (nm)" in out
    assert _wait(lambda: c.status()["pol_ring"]["held"] >= 300, 15.0)
    assert ctl.main([*ep, "gains", "optimise", "--frames", "300", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "old gain" in out and "new gain" in out and "expected residual (nm)" in out and "dry run" in out
    assert ctl.main([*ep, "gains", "optimise", "--frames", "9999"]) == 1
    assert "keeps 300" in capsys.readouterr().err
    assert ctl.main([*ep, "predictor", "fit"]) == 0
    out = capsys.readouterr().out
    assert "persistence (nm)" in out and "driven=" in out and "installed=True" in out
    assert ctl.main([*ep, "predictor", "status"]) == 0
    assert ctl.main([*ep, "shadow", "load"]) == 2
    assert ctl.main([*ep, "handover", "--no-bumpless"]) == 1
    assert "no shadow engine" in capsys.readouterr().err
    assert ctl.main([*ep, "shadow", "load", str(cfg.engine.path)]) == 0
    assert _wait(lambda: c.shadow("status")["shadow"]["runs"] >= 5, 10.0)
    capsys.readouterr()
    assert ctl.main([*ep, "shadow", "status"]) == 0
    assert "rms difference (nm)" in capsys.readouterr().out
    assert ctl.main([*ep, "--json", "og", "off"]) == 0
    # zero --tools: integrator 0 and the tools as the config starts them (ring emptied, fit forgotten)
    assert c.status()["predictor"]["fitted"]
    assert ctl.main([*ep, "zero", "--tools"]) == 0
    st = c.status()
    assert st["pol_ring"]["held"] < 100 and not st["predictor"]["fitted"]


def test_a_fit_travels_as_arrays_and_a_bad_one_is_refused_with_the_key(client):
    loop, c, cfg = client
    c.loop(True)
    assert _wait(lambda: c.status()["pol_ring"]["held"] >= 300, 15.0)
    fitted = c.predictor("fit")
    report = loop.kernel.predictor.report
    wire = report.to_wire()
    c.zero(tools=True)
    assert not c.status()["predictor"]["fitted"]
    reply = c.call("predictor", action="install", fit=wire)
    assert reply["installed"] and reply["applied"] and reply["summary"] == fitted["summary"]
    got = loop.kernel.predictor.report
    assert got.method == report.method and np.array_equal(got.coefficients, report.coefficients)
    bad = {**wire, "coefficients": wire["coefficients"][:, :1]}
    with pytest.raises(CommandRefused, match="fit.coefficients: shape"):
        c.call("predictor", action="install", fit=bad)
    with pytest.raises(CommandRefused, match="keys missing"):
        c.call("predictor", action="install", fit={"method": wire["method"]})
