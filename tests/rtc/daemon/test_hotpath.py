"""The trimmed hot path against the reference one: the same modeval, modecmd and DM command, bit for bit.

Shipped small models (CNN and linear) on realistic simulator frames (``rtc.bench.hotpath.sim_frames``); the
zero-copy read's retry path with a writer that overwrites the frame while the loop uses it.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtc.bench.hotpath import bench_loop, sim_frames
from streams import Stream

N_FRAMES = 40


@pytest.fixture(scope="module")
def frames():
    return {False: sim_frames(False, N_FRAMES, 20.0, 5.0, seed=3), True: sim_frames(True, N_FRAMES, 20.0, 5.0, seed=3)}


@pytest.fixture
def pair(shm, tmp_path):
    """Factory: (loops, cams) for one case and the given variants, streams open, loop closed."""
    made = []

    def make(case, variants):
        loops = [bench_loop(case, v, tmp_path, 1000) for v in variants]
        cams = []
        for lp in loops:
            cams.append(Stream.create(lp.cfg.input.stream, (48, 48), np.float32))
            lp.open_streams()
            lp.controller.loop_on()
            made.append((lp, cams[-1]))
        return loops, cams

    yield make
    for lp, cam in made:
        lp.shutdown()
        cam.close()


def _outputs(lp):
    st = lp.streams
    return (lp.modeval.copy(), lp.controller.cmd.copy(), st["modecmd"].array.copy(), st["dm"].array.copy(),
            lp.dm.loop_cmd.copy(), lp.controller.limit_hits.copy(), lp.last_input())


@pytest.mark.parametrize("case", ["linear", "cnn"])
def test_trimmed_equals_reference_bit_for_bit(pair, frames, case):
    (ref, trim), (cref, ctrim) = pair(case, ["reference", "trimmed"])
    imgs = frames[case == "linear"]
    offset = np.random.default_rng(1).normal(0, 0.05, ref.dm.others[-1].shape).astype(np.float32)
    for k in range(2 * N_FRAMES):  # twice round: the integrator has built up a command
        if k in (10, 30):  # an operator's offset channel changes: summed into the DM the same way
            for lp in (ref, trim):
                lp.dm.others[-1].write(offset * (k // 10))
        for lp, cam in ((ref, cref), (trim, ctrim)):
            cam.write(imgs[k % N_FRAMES])
            assert lp.step()
        a, b = _outputs(ref), _outputs(trim)
        for x, y in zip(a, b):
            assert x.tobytes() == y.tobytes(), f"frame {k}: trimmed differs from reference"
    assert np.abs(ref.controller.cmd).max() > 1.0  # the loop was closed and integrating
    assert ref.controller.closed and trim.controller.closed
    assert trim.waiter.reader.overwrites == 0


def test_folded_linear_equals_reference_to_float32_roundoff(pair, frames):
    (ref, fold), (cref, cfold) = pair("linear", ["reference", "folded"])
    assert fold._bound[3] is None  # bound at the first frame
    imgs = frames[True]
    worst = 0.0
    for k in range(N_FRAMES):
        for lp, cam in ((ref, cref), (fold, cfold)):
            cam.write(imgs[k])
            assert lp.step()
        scale = float(np.abs(ref.modeval).max())
        worst = max(worst, float(np.abs(ref.modeval - fold.modeval).max()) / scale)
    assert fold._bound[3] is not None  # the folded map was used
    assert 0.0 < worst < 1e-4, worst  # not bitwise (other summation order), within float32 round-off


def _overwriting(loop, cam, new_frames):
    """Make the loop's preprocessing write ``new_frames`` to the camera (one per call) while it reads."""
    real = loop.pre.run
    todo = list(new_frames)

    def run(raw, out):
        res = real(raw, out)
        if todo:
            cam.write(todo.pop(0))  # the writer overwrites the frame the loop is using
        return res

    loop.pre.run = run


@pytest.mark.parametrize("overwrites", [1, 2])
def test_an_overwritten_frame_is_taken_again_then_copied(pair, frames, overwrites):
    (ref, trim), (cref, ctrim) = pair("linear", ["reference", "trimmed"])
    imgs = frames[True]
    for lp, cam in ((ref, cref), (trim, ctrim)):  # a first frame each, in step
        cam.write(imgs[0])
        assert lp.step()
    _overwriting(trim, ctrim, imgs[1:1 + overwrites])
    ctrim.write(imgs[5])
    assert trim.step()
    assert trim.waiter.reader.overwrites == overwrites
    assert trim.last_cnt0 == ctrim.cnt0  # the outputs are of the newest frame, the one used
    # the reference, given the frame the trimmed loop ended on: the same outputs
    cref.write(imgs[overwrites])
    assert ref.step()
    for x, y in zip(_outputs(ref), _outputs(trim)):
        assert x.tobytes() == y.tobytes()
    assert trim.streams["dm"].array.tobytes() == ref.streams["dm"].array.tobytes()


def test_onnx_bound_buffer_runs_as_run(frames):
    from engines import load_engine
    from rtc.paths import MODELS_DIR

    eng = load_engine(MODELS_DIR / "small_cnn_fp32.onnx", provider="cpu", precision="fp32", threads=1, warmup=2)
    rng = np.random.default_rng(0)
    x = rng.normal(0, 1, eng.input_shape).astype(np.float32)
    want = eng.run(x.copy())
    eng.input_buffer[...] = x
    got = np.empty(eng.n_modes, np.float32)
    eng.run_bound(got)
    assert got.tobytes() == want.tobytes()
    assert eng.input_buffer.shape == tuple(eng.input_shape) and eng.input_buffer.dtype == np.float32


def test_rtc_bench_hotpath_runs_and_writes_one_row_per_variant(tmp_path, monkeypatch, capsys):
    from rtc.cli.bench import main

    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))  # the benchmark replaces it; restored after the test
    out = tmp_path / "hp.json"
    assert main(["hotpath", "--frames", "60", "--warmup", "10", "--block", "20", "--sim-frames", "10",
                 "--engines", "linear", "--variants", "trimmed,folded", "--json", str(out)]) == 0
    import json

    rows = json.loads(out.read_text())
    assert [r["variant"] for r in rows] == ["reference", "trimmed", "folded"]  # the baseline is always run
    for r in rows:
        assert r["frames"] == 60 and r["last_trip"] == "" and r["loop_closed"] and r["errors"] == 0
        assert 0 < r["pre+control+post"]["median_us"] <= r["pre+control+post"]["p99_us"]
        assert r["machine"]["cpu"] and "loadavg_1min" in r
    assert rows[0]["ratio"] == 1.0
    text = capsys.readouterr().out
    assert text.startswith("machine: ") and "pre+ctl+post" in text
    assert main(["hotpath", "--engines", "nope"]) == 2
