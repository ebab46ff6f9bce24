"""The operator's tools in the daemon's own loop, on a synthetic plant whose optical gain, disturbance and engine
mismatch are known (:mod:`tests.rtc.daemon.loop.tool_plant`): the optical-gain tracker recovers the gain and its
compensation restores the designed modal gains and the NCPA offset; ``gains optimise`` refuses a short ring,
changes nothing on a dry run and sets the factors otherwise; a predictor fitted through ``predictor fit`` beats
persistence on an AR(2) disturbance and then closes the loop better than the integrator; a hand-over whose
step passes the bound is refused with the numbers, and the bumpless one's largest DM step is the mismatch's
1/ramp_frames share where the plain one makes the full step."""

from __future__ import annotations

import numpy as np
import pytest

from rtc.errors import ParamError, RtcError
from streams import Stream
from tests.rtc.daemon.loop.tool_plant import Plant, ar2, mismatched_engine, null_frame


@pytest.fixture
def plant(loop_config):
    made = []

    def make(**sections):
        p = Plant(loop_config, **sections)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


def test_the_og_tracker_in_the_daemon_recovers_a_known_optical_gain(plant):
    p = plant(controller={"gain": 0.4},
              og_tracking={"enabled": True, "probes": 3, "window": 200, "amplitude_nm": 5.0})
    p.gains = np.linspace(0.8, 0.5, p.n)  # linear in the mode index: what the tracker interpolates exactly
    zp = np.array([20.0, 0, 0, 0, 0, -20.0], np.float32)  # the NCPA offsets the loop must reach
    assert p.loop.set_param("zeropoint", p.loop.params.validate("zeropoint", zp))
    assert p.loop.set_param("loop", True)
    rng = np.random.default_rng(1)
    d = ar2(0.995, 0.02, 10.0, 3000, p.n, rng)
    resid = p.run(d, 0.3, rng)
    og = p.loop.og_state()
    assert og["tracking"] and og["windows"] >= 14 and not og["recommend_open"]
    # stated tolerance: every mode's optical gain within 3 % of the plant's
    np.testing.assert_allclose(og["optical_gains"], p.gains, rtol=0.03)
    # the designed modal gains restored (gain_factors = 1 / g) and the offset reached, not overshot by 1 / g
    np.testing.assert_allclose(p.loop.param_value("gain_factors") * p.gains, 1.0, rtol=0.03)
    np.testing.assert_allclose(p.loop.controller.zeropoint, p.gains * zp, rtol=0.03, atol=1e-6)
    np.testing.assert_allclose(resid[-1000:, [0, 5]].mean(axis=0), zp[[0, 5]], atol=2.0)
    # published: the stream <loop>_og and an og_window event per window
    s = Stream.open(p.loop.name("og"))
    try:
        np.testing.assert_allclose(s.array, og["optical_gains"], rtol=1e-3)
    finally:
        s.close()
    events = [e for t, e in p.loop.events if e.get("kind") == "og_window"]
    assert len(events) == og["windows"] and events[-1]["optical_gains"].shape == (p.n,)
    assert p.loop.status()["og"]["tracking"]
    # og off: no dither, the designed gain factors and zeropoint back
    assert p.call("og", action="off")["tracking"] is False
    np.testing.assert_array_equal(p.loop.param_value("gain_factors"), 1.0)
    np.testing.assert_array_equal(p.loop.param_value("zeropoint"), zp)
    before = p.loop.og_state()["windows"]
    p.run(d[:400], 0.3, rng)
    assert p.loop.og_state()["windows"] == before and p.loop.kernel.probe is None


def test_gains_optimise_refuses_a_short_ring_changes_nothing_on_a_dry_run_and_sets_the_factors(plant):
    p = plant(controller={"gain": 0.1}, modal_gains={"pol_ring_frames": 2048})
    assert p.loop.set_param("loop", True)
    rng = np.random.default_rng(2)
    d = ar2(0.99, 0.3, 10.0, 6000, p.n, rng)
    p.run(d[:1000], 0.5, rng)
    with pytest.raises(ParamError, match="the POL ring holds 1000 frames, 2048 asked"):
        p.call("gains", action="optimise", frames=2048)
    with pytest.raises(ParamError, match="keeps 2048"):
        p.call("gains", action="optimise", frames=4096)
    p.run(d[1000:2100], 0.5, rng)
    before = p.loop.param_value("gain_factors")
    dry = p.call("gains", action="optimise", frames=2048, dry_run=True)
    assert dry["dry_run"] and not dry["applied"] and len(dry["table"]) == p.n
    np.testing.assert_array_equal(p.loop.param_value("gain_factors"), before)  # nothing changed
    rows = dry["table"]
    assert all(r["new_gain"] > r["old_gain"] for r in rows)  # 0.1 is far too low for this disturbance
    assert dry["expected_residual_nm"] < 0.7 * dry["expected_residual_old_nm"]
    plain = np.std(p.run(d[2100:4000], 0.5, rng)[-1500:], axis=0)
    done = p.call("gains", action="optimise", frames=2048)
    assert done["applied"] and not done["dry_run"] and done["clipped_modes"] == []
    np.testing.assert_allclose(p.loop.param_value("gain_factors"), done["gain_factors"])
    np.testing.assert_allclose(p.loop.controller.effective("gain_mult"), [r["new_gain"] for r in done["table"]],
                               rtol=1e-3)
    tuned = np.std(p.run(d[4000:6000], 0.5, rng)[-1500:], axis=0)
    assert np.all(tuned < 0.7 * plain)  # the loop with the optimised gains leaves less residual


def test_a_predictor_fitted_through_the_daemon_beats_persistence_and_the_integrator(plant):
    p = plant(controller={"gain": 0.5}, modal_gains={"pol_ring_frames": 4096})
    assert p.loop.set_param("loop", True)
    rng = np.random.default_rng(5)
    d = ar2(0.99, 0.3, 10.0, 7500, p.n, rng)  # 10 nm at ~100 Hz of a 2 kHz loop
    integ = p.run(d[:4200], 0.5, rng)
    fit = p.call("predictor", action="fit", frames=4096)
    assert fit["installed"] and not fit["enabled"] and fit["frames"] == 4096
    for row in fit["table"]:  # stated margin on the held-out quarter: under half of persistence's error
        assert row["method"] == "ls" and row["stable"]
        assert row["err_predictor_nm"] < 0.5 * row["err_persistence_nm"]
        assert row["err_predictor_nm"] < row["err_integrator_nm"]
    assert fit["summary"]["driven"] == p.n
    assert p.call("predictor", action="on") == {"enabled": True, "applied": True, "fitted": True, "driven": p.n}
    pred = p.run(d[4200:7500], 0.5, rng)
    before, after = np.std(integ[1200:], axis=0), np.std(pred[300:], axis=0)
    assert np.all(after < 0.6 * before)  # stated margin: the closed loop's residual under 60 % of the integrator's
    assert p.loop.predictor_state()["summary"]["driven"] == p.n
    assert p.call("predictor", action="off")["enabled"] is False
    assert p.loop.predictor_state()["driven"] == 0


def _two_engines(p, tmp_path, offset_nm):
    """The plant's frames carry ``b``: the kit engine reads nothing there, engine B reads ``offset_nm``."""
    b = null_frame(p.engine)
    p.b = 50.0 * b
    return mismatched_engine(tmp_path / "b.npz", p.engine, np.asarray(offset_nm) / 50.0, b)


def _dm_steps(p, first: int) -> np.ndarray:
    dm = np.array(p.dm[first:])
    return np.abs(np.diff(dm, axis=0)).max(axis=(1, 2))


MISMATCH = np.array([20.0, -15.0, 0.0, 10.0, 5.0, -8.0])  # y_B - y_A, nm


def test_a_handover_whose_step_passes_the_bound_is_refused_with_the_numbers(plant, tmp_path):
    p = plant(controller={"gain": 0.4}, handover={"max_step_um": 0.01, "ramp_frames": 2})
    b_path = _two_engines(p, tmp_path, MISMATCH)
    rng = np.random.default_rng(3)
    d = np.tile(rng.normal(0, 20, p.n), (400, 1))
    assert p.loop.set_param("loop", True)
    p.run(d[:100], 0.01, rng)
    with pytest.raises(RtcError, match="no shadow engine"):
        p.call("handover")
    assert p.call("shadow", action="load", path=str(b_path))["loaded"]
    p.run(d[:20], 0.01, rng)
    with pytest.raises(RtcError, match="the shadow has run 20 frames"):
        p.call("handover")
    p.run(d[:100], 0.01, rng)
    engine, shadow = p.loop.engine, p.loop.shadow
    for bumpless in (False, True):
        with pytest.raises(RtcError, match=r"handover refused: an actuator would step by [0-9.]+ um in one frame .* "
                                           r"over handover.max_step_um = 0.01 um; the engines differ by"):
            p.call("handover", bumpless=bumpless)
        assert p.loop.engine is engine and p.loop.shadow is shadow and p.loop.kernel.ramp is None
    p.run(d[:5], 0.01, rng)
    assert p.loop.engine is engine  # and the loop runs on, on its engine


def test_a_bumpless_handover_steps_the_dm_by_the_mismatch_share_of_one_ramp_frame(plant, tmp_path, capsys):
    """A -> B plain, B -> A bumpless, A -> B bumpless (two linear engines with a known mismatch); the numbers
    are printed (pytest -s)."""
    ramp = 20
    p = plant(controller={"gain": 0.4}, handover={"max_step_um": 10.0, "ramp_frames": ramp})
    b_path = _two_engines(p, tmp_path, MISMATCH)
    rng = np.random.default_rng(0)
    d = np.tile(rng.normal(0, 20, p.n), (300, 1))  # a static aberration, converged on before each switch
    assert p.loop.set_param("loop", True)
    p.run(d[:200], 0.01, rng)
    assert p.call("shadow", action="load", path=str(b_path))["loaded"]
    p.run(d[:100], 0.01, rng)
    total = float(np.max(np.abs(p.loop.m2c.astype(np.float64) @ MISMATCH)))  # the DM's whole move, gain 1 loop
    labels = [p.loop.engine_label]
    lines = []
    for bumpless in (False, True, True):
        first = len(p.dm) - 5
        noise = _dm_steps(p, first)[:4].max()
        r = p.call("handover", bumpless=bumpless)
        assert r["switched"] and r["bumpless"] is bumpless
        p.run(d[:200], 0.01, rng)
        labels.append(p.loop.engine_label)
        steps = _dm_steps(p, first)
        largest = float(steps.max())
        lines.append(f"{'bumpless' if bumpless else 'plain   '}: largest DM step {largest:.5f} um, predicted "
                     f"{r['predicted_step_um']:.5f} um; whole move {total:.5f} um, its 1/{ramp} share "
                     f"{total / ramp:.5f} um; steps before the switch {noise:.2e} um")
        np.testing.assert_allclose(r["total_move_um"], total, rtol=0.02)
        measured = p.loop.last_handover  # the daemon's own watch of the posted DM: the same largest step
        assert measured["bumpless"] is bumpless and measured["frames_watched"] == ramp + 100
        np.testing.assert_allclose(measured["max_step_um"], largest, rtol=1e-4, atol=3 * noise)
        assert measured["typical_step_um"] < 0.05 * largest
        # the switch's own first-frame step against the engine left (the shadow on that frame): gain x mismatch
        # plain, the 1/ramp share of the whole move bumpless: what was predicted
        np.testing.assert_allclose(measured["switch_step_um"], 0.4 * total if not bumpless else total / ramp,
                                   rtol=0.03)
        np.testing.assert_allclose(measured["switch_step_um"], r["predicted_step_um"], rtol=0.03)
        if bumpless:
            assert largest <= total / ramp + 3 * noise
            assert largest >= 0.95 * total / ramp  # it moves at that rate (not slower)
            np.testing.assert_allclose(r["predicted_step_um"], total / ramp, rtol=0.02)
        else:  # the full step: gain x the mismatch through the M2C at the first update
            np.testing.assert_allclose(largest, 0.4 * total, rtol=0.03)
            np.testing.assert_allclose(r["predicted_step_um"], largest, rtol=0.03)
        # and the loop settled on the new engine's zero: its reconstruction back to ~0
        assert np.abs(p.loop.modeval).max() < 0.1
        p.run(d[:100], 0.01, rng)
    assert labels[0] == labels[2] != labels[1] == labels[3] == str(b_path)
    with capsys.disabled():
        print("\nhandover between two engines differing by", MISMATCH, "nm (gain 0.4, 2-frame delay):")
        print("\n".join(lines))


def test_gains_optimised_under_the_og_tracker_become_the_designed_factors_it_compensates(plant):
    p = plant(controller={"gain": 0.2}, modal_gains={"pol_ring_frames": 2048},
              og_tracking={"enabled": True, "probes": 2, "window": 200})
    p.gains = np.full(p.n, 0.6)
    assert p.loop.set_param("loop", True)
    rng = np.random.default_rng(4)
    p.run(ar2(0.99, 0.3, 10.0, 2500, p.n, rng), 0.5, rng)
    g = p.loop.kernel.optical_gains.copy()
    np.testing.assert_allclose(g, 0.6, rtol=0.03)
    done = p.call("gains", action="optimise", frames=2048)
    assert done["applied"] and done["compensated"]
    # the designed factors are the chosen effective gains over gain x mult; the controller runs them / g
    np.testing.assert_allclose(p.loop.kernel.base_factors, done["gain_factors"])
    new_gain = np.array([r["new_gain"] for r in done["table"]])
    np.testing.assert_allclose(done["gain_factors"], new_gain * g / 0.2, rtol=1e-3)
    np.testing.assert_allclose(p.loop.controller.effective("gain_mult"), new_gain, rtol=1e-3)


def test_the_tracker_opens_a_loop_that_runs_away(plant):
    p = plant(controller={"gain": 1.3, "limit_nm": 1e6}, safety={"max_modes_at_limit": 6},
              og_tracking={"enabled": True, "probes": 2, "window": 40, "open_after": 2, "apply_gains": False})
    assert p.loop.set_param("loop", True)
    rng = np.random.default_rng(6)
    p.run(rng.normal(0, 1.0, (400, p.n)), 0.1, rng)  # gain 1.3 with a 2-frame delay: unstable
    assert not p.loop.controller.closed
    assert p.loop.last_trip.startswith("og tracker: loop running away") and "2 windows in a row" in p.loop.last_trip
    assert not p.loop.og_state()["recommend_open"]  # the tracker starts afresh with the loop opened


def test_a_shadow_from_the_config_runs_from_the_start_and_may_be_refused_a_handover(plant, kit):
    p = plant(shadow={"path": str(kit.engine_path), "may_switch": False})
    assert p.loop.shadow is not None and p.loop.shadow.label == str(kit.engine_path)
    assert p.loop.set_param("loop", True)
    rng = np.random.default_rng(7)
    p.run(rng.normal(0, 5.0, (100, p.n)), 0.1, rng)
    sh = p.call("shadow", action="status")["shadow"]
    assert sh["runs"] == 100 and sh["rms_diff_nm_total"] < 1e-3 and sh["correlation_median"] > 0.999
    s = Stream.open(p.loop.name("modeval_shadow"))
    try:
        np.testing.assert_allclose(s.array, p.loop.modeval, atol=1e-4)
    finally:
        s.close()
    with pytest.raises(RtcError, match="may not be switched to"):
        p.call("handover")
