"""Simulated time: the loop delay seen in a step response, late commands, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from sim_hw import Timeline, build_bench, load_sim_config


def _quiet_bench(delay=1.5, substeps=2):
    cfg = load_sim_config("small", {"atmosphere": {"enabled": False}, "camera": {"model": "noiseless"},
                                    "timing": {"loop_delay_frames": delay, "substeps": substeps}})
    return build_bench(cfg)


def _step_response(delay, substeps=2, n=6, step_from=1):
    bench = _quiet_bench(delay, substeps)
    tl = Timeline(bench)
    poke = bench.dm.flat()
    poke[7, 7] = 0.05                                    # 50 nm surface, 100 nm OPD peak
    full = bench.dm.opd_nm(poke)[bench.mask].max()
    seen = []
    for k in range(n):
        f = tl.next_frame()
        seen.append(f.residual_opd_nm[bench.mask].max() / full)
        # The "controller" answers every frame; the frame-`step_from` answer is the step.
        tl.submit(poke if k >= step_from else bench.dm.flat(), from_frame=k)
    return np.round(seen, 6), tl


def test_command_appears_one_and_a_half_frames_after_mid_exposure():
    seen, tl = _step_response(1.5)
    # Computed from frame 1 (centre 1.5 T) -> applied at 3.0 T: frames 0-2 flat, frame 3 fully stepped.
    assert list(seen) == [0, 0, 0, 1, 1, 1]
    assert tl.late_commands == 0


def test_one_frame_delay_steps_halfway_through_an_exposure():
    seen, _ = _step_response(1.0)
    # Applied at 2.5 T: half of exposure 2 sees it.
    assert list(seen) == [0, 0, 0.5, 1, 1, 1]


def test_two_and_a_half_frames_with_four_substeps():
    seen, _ = _step_response(2.5, substeps=4)
    assert list(seen) == [0, 0, 0, 0, 1, 1]


def test_zero_delay_commands_arrive_late_and_are_counted():
    seen, tl = _step_response(0.0)
    # Due at mid-exposure of the frame already integrated: applied from the next frame on.
    assert list(seen) == [0, 0, 1, 1, 1, 1]
    assert tl.late_commands == 6


def test_fixed_seed_gives_identical_frames():
    cfg = load_sim_config("small")
    runs = []
    for _ in range(2):
        tl = Timeline(build_bench(cfg, seed=5))
        runs.append(np.stack([tl.next_frame().raw for _ in range(4)]))
    assert np.array_equal(runs[0], runs[1])
    other = Timeline(build_bench(cfg, seed=6)).next_frame().raw
    assert not np.array_equal(runs[0][0], other)


def test_intensity_integration_agrees_with_opd_averaging():
    base = {"camera": {"model": "noiseless"}}
    a = Timeline(build_bench(load_sim_config("small", base), seed=2))
    b = Timeline(build_bench(load_sim_config("small", {**base, "timing": {"integrate": "intensity"}}), seed=2))
    fa, fb = a.next_frame().raw, b.next_frame().raw
    assert np.abs(fa - fb).max() < 0.02 * fa.max()


def test_frame_times_and_residual_rms():
    bench = build_bench(load_sim_config("small"), seed=0)
    tl = Timeline(bench)
    f0, f1 = tl.next_frame(), tl.next_frame()
    assert (f0.index, f1.index) == (0, 1)
    assert f1.t_center_s == pytest.approx(1.5 / 2000)
    assert 200 < f0.residual_rms_nm < 5000                       # open loop, D/r0 ~ 20 at 875 nm
    assert f0.raw.shape == (48, 48) and f0.raw.dtype == np.float32
