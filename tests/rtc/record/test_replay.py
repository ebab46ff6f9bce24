"""Replay: bit-exact round trip with counters and times, timing modes, lockstep HIL check through an echo daemon."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from rtc.cli import replay as replay_cli
from rtc.record.check import compare_outputs
from rtc.record.errors import ReplayError
from rtc.record.recorder import Recorder, RecorderConfig
from rtc.record.replay import OutputCapture, Replayer, parse_stream_map, parse_timing
from rtc.record.session import Session
from streams import Stream, StreamReader

from .conftest import wait_for_line

SHAPE = (4, 6, 6)


def _frames(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((n, *SHAPE)).astype(np.float32)


def _record_process(record_cli, names, out):
    p = record_cli([*names, "--out", str(out), "--quiet"])
    wait_for_line(p, "recording")
    return p


def _seen(rec: Recorder, counts: list[int], timeout: float = 10.0) -> None:
    """Wait until each stream's recorder has received ``counts[i]`` frames (lockstep with the recorder)."""
    deadline = time.monotonic() + timeout
    while any(r.seen < c for r, c in zip(rec.recorders, counts, strict=True)):
        assert time.monotonic() < deadline, f"recorder saw {[r.seen for r in rec.recorders]} of {counts}"
        time.sleep(0.0002)


def _one_frame_session(uid: str, out) -> Stream:
    """A new stream ``<uid>s`` with one frame recorded into the session ``out``; returns the stream."""
    src = Stream.create(f"{uid}s", SHAPE, np.float32)
    rec = Recorder(RecorderConfig(streams=(src.name,), out=str(out))).start()
    src.write(_frames(1)[0])
    _seen(rec, [1])
    rec.stop()
    return src


class _RecorderWaiter:
    """A lockstep consumer for the replayer: done with a frame once the recorder has received it."""

    def __init__(self, rec: Recorder) -> None:
        self.name, self.rec, self.n = rec.recorders[0].name + "-recorder", rec, 0

    def wait_for(self, cnt0: int, timeout: float) -> bool:
        self.n += 1
        _seen(self.rec, [self.n], timeout)
        return True


def _record_in_lockstep(src: Stream, frames, out, **write_kw):
    rec = Recorder(RecorderConfig(streams=(src.name,), out=str(out))).start()
    for k, f in enumerate(frames):
        src.write(f, **{key: v[k] for key, v in write_kw.items()})
        _seen(rec, [k + 1])
    rec.stop()
    return Session(out)


def test_record_replay_round_trip_is_bit_exact_with_counters_and_times(shm, uid, tmp_path):
    n, t0 = 50, 1_700_000_000_000_000_000
    frames = _frames(n)
    src = Stream.create(f"{uid}cam", SHAPE, np.float32)
    atimes = [t0 + k * 500_000 + (k % 3) * 20_000 for k in range(n)]
    sess = _record_in_lockstep(src, frames, tmp_path / "a", atime=atimes,
                               trigger=[(77, 1000 + k, 0, 0) for k in range(n)])
    a = sess.read(src.name)
    assert a["data"].tobytes() == frames.tobytes()
    assert a["cnt0"].tolist() == list(range(1, n + 1))
    assert a["atime_ns"].tolist() == atimes
    assert a["trigger_cnt0"].tolist() == list(range(1000, 1000 + n))

    # replay under a new name, each frame once a second recorder has it (so no frame can be missed)
    new = Stream.create(f"{uid}cam2", SHAPE, np.float32)
    rec2 = Recorder(RecorderConfig(streams=(new.name,), out=str(tmp_path / "b"))).start()
    waiter = _RecorderWaiter(rec2)
    result = Replayer(sess, parse_stream_map([f"{src.name}:{new.name}"], sess), parse_timing("lockstep"),
                      lockstep=waiter).run()
    rec2.stop()
    b = Session(tmp_path / "b").read(new.name)
    assert b["data"].tobytes() == frames.tobytes()  # bit-exact
    assert np.array_equal(b["atime_ns"], a["atime_ns"])  # recorded acquisition times preserved
    assert np.array_equal(b["trigger_cnt0"], a["cnt0"])  # recorded counters travel in the trigger stamp
    assert set(b["trigger_inode"].tolist()) == {sess.entry(src.name).inode}
    assert result.frames == n and result.lockstep_timeouts == 0
    assert result.link[new.name] == dict(zip(b["cnt0"].tolist(), a["cnt0"].tolist(), strict=True))
    src.close()
    new.close()


def test_recorded_timing_is_reproduced_into_a_recorder_process(shm, uid, tmp_path, record_cli):
    n, t0 = 40, 10**18
    frames = _frames(n, seed=1)
    src = Stream.create(f"{uid}cam", SHAPE, np.float32)
    gaps = [5_000_000 + (k % 4) * 1_000_000 for k in range(n)]  # 5..8 ms, an irregular recorded cadence
    atimes = list(np.cumsum([t0, *gaps[:-1]]).tolist())
    sess = _record_in_lockstep(src, frames, tmp_path / "a", atime=atimes)
    new = f"{uid}cam2"
    Stream.create(new, SHAPE, np.float32).close()
    p = _record_process(record_cli, [new], tmp_path / "b")
    result = Replayer(sess, {src.name: new}, parse_timing("recorded")).run()
    time.sleep(0.3)
    p.terminate()
    assert p.wait(10) == 0, p.stderr.read()
    b_sess = Session(tmp_path / "b")
    b = b_sess.read(new)
    # every frame is in the second recording or counted as dropped (a loaded machine may delay its reader)
    assert len(b) + b_sess.entry(new).drops == n and len(b) >= n // 2
    orig = (b["trigger_cnt0"].astype(np.int64) - 1)
    assert b["data"].tobytes() == frames[orig].tobytes()
    assert np.array_equal(b["atime_ns"], np.asarray(atimes)[orig])
    # the schedule: write times spaced like the recorded acquisition times (median over frames, robust to load)
    spacing = np.diff(b["writetime_ns"].astype(np.int64)) - np.diff(b["atime_ns"].astype(np.int64))
    # (2.5 ms: half the shortest recorded gap, so a flat-out or fixed-rate replay fails it, while a loaded 2-core
    # machine, whose sleeping replayer wakes ~1.3 ms late at load 12, passes)
    assert np.median(np.abs(spacing)) < 2_500_000, "recorded timing not reproduced even to 2.5 ms"
    assert result.duration_s == pytest.approx(sum(gaps[:-1]) / 1e9, rel=0.2)
    assert 0 <= result.error_median_us <= result.error_p99_us <= result.error_max_us
    src.close()


@pytest.mark.parametrize("timing", ["rate:2000", "fast"])
def test_rate_and_fast_modes_write_every_frame_in_order(shm, uid, tmp_path, timing):
    frames = _frames(20, seed=3)
    src = Stream.create(f"{uid}s", SHAPE, np.float32)
    rec = Recorder(RecorderConfig(streams=(src.name,), out=str(tmp_path / "a"))).start()
    sr = rec.recorders[0]
    for k in range(20):
        src.write(frames[k])
        while sr.seen < k + 1:
            time.sleep(0.0005)
    rec.stop()
    out = StreamReader(src.name)  # replay into the same stream, which is reused
    sess = Session(tmp_path / "a")
    r = Replayer(sess, parse_stream_map(None, sess), parse_timing(timing), loops=2).run()
    assert r.frames == 40 and r.loops == 2
    assert out.stream.cnt0 == 20 + 40
    assert np.array_equal(out.stream.array, frames[-1])
    if timing.startswith("rate"):
        assert r.duration_s == pytest.approx(39 / 2000, rel=0.5)
    out.close()
    src.close()


def test_bad_timing_and_stream_maps_are_clear_errors(shm, tmp_path):
    for bad in ("rate:", "rate:-5", "slow", "fast:3"):
        with pytest.raises(ReplayError, match="--timing"):
            parse_timing(bad)
    assert parse_timing("rate:500").rate_hz == 500


def _attached(cam: Stream, proc, timeout: float = 20.0) -> None:
    """Wait until process ``proc`` holds a reader slot on ``cam`` (it then sees every frame we write)."""
    deadline = time.monotonic() + timeout
    while proc.pid not in cam.reader_pids():
        assert time.monotonic() < deadline and proc.poll() is None, f"echo daemon never attached: {proc.poll()}"
        time.sleep(0.01)


def _lockstep_session(echo, uid, tmp_path, n=40, gain=0.9):
    """Record camera frames and the echo daemon's outputs in lockstep (each frame after the previous output).

    The producer also waits for the recorder to have both frames, so no frame of a loaded test machine is missed
    (a recorder slower than its stream misses frames: that is counted, and tested elsewhere).
    """
    cam = Stream.create(f"{uid}cam", SHAPE, np.float32)
    out_name = f"{uid}out"
    daemon = echo(cam.name, out_name, gain)
    Stream.open(out_name, timeout=20).close()
    _attached(cam, daemon)
    rec = Recorder(RecorderConfig(streams=(cam.name, out_name), out=str(tmp_path / "sess"))).start()
    frames = _frames(n, seed=5)
    for k in range(n):
        cam.write(frames[k], atime=10**18 + k * 500_000)
        _seen(rec, [k + 1, k + 1])
    rec.stop()
    daemon.terminate()
    daemon.wait(5)
    return cam, out_name


def test_lockstep_replay_through_echo_daemon_reproduces_outputs_exactly(shm, uid, tmp_path, echo):
    cam, out_name = _lockstep_session(echo, uid, tmp_path)
    sess = Session(tmp_path / "sess")
    recorded = sess.read(out_name)
    assert len(recorded) == 40
    _attached(cam, echo(cam.name, out_name, 0.9))  # a fresh daemon: fresh integrator state
    capture = OutputCapture(out_name, capacity=64)
    result = Replayer(sess, parse_stream_map([cam.name], sess), parse_timing("lockstep"), lockstep=capture).run()
    data, _, trig = capture.frames()
    capture.stop()
    assert result.lockstep_timeouts == 0 and result.frames == 40
    report = compare_outputs(out_name, recorded["data"], recorded["trigger_cnt0"], data, trig,
                             result.link[cam.name])
    assert report.passed, report.text()
    assert report.bit_exact and report.link == "trigger" and (report.compared, report.missing) == (40, 0)
    assert report.max_abs == 0.0
    cam.close()


def test_hil_check_cli_fails_a_different_daemon_and_writes_the_report(shm, uid, tmp_path, echo, capsys):
    cam, out_name = _lockstep_session(echo, uid, tmp_path, n=25)
    daemon = echo(cam.name, out_name, 0.8)  # a "new engine" that differs
    _attached(cam, daemon)
    report = tmp_path / "report.json"
    rc = replay_cli.main([str(tmp_path / "sess"), "--check", out_name, "--report", str(report),
                          "--control", "none"])  # the echo daemon has no control plane
    text = capsys.readouterr().out
    assert rc == 1, text
    assert "FAIL" in text and "not bit-exact" in text
    assert "NOT set to the recorded one" in text and "FP16" not in text  # the hint blames the unset state
    d = json.loads(report.read_text())
    assert d["verdict"] == "FAIL" and d["compared"] == 25 and d["missing"] == 0
    assert len(d["per_element_max"]) == SHAPE[0] and d["per_element_max"][0] > 0
    assert d["replay"]["timing"] == "lockstep"
    # the same engine from a fresh state, judged with a tolerance above its deviation, passes
    daemon.terminate()
    daemon.wait(5)
    _attached(cam, echo(cam.name, out_name, 0.8))
    rc = replay_cli.main([str(tmp_path / "sess"), "--check", out_name, "--tolerance", str(1.01 * d["max_abs"]),
                          "--control", "none"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "PASS" in text and "bit-exact no" in text
    cam.close()


def test_check_refuses_when_the_daemon_cannot_be_reached_to_set_its_state(shm, uid, tmp_path, capsys):
    cam = Stream.create(f"{uid}c", SHAPE, np.float32)
    _record_in_lockstep(cam, _frames(3), tmp_path / "sess")
    out = Stream.create(f"{uid}o", (4,), np.float32)
    rc = replay_cli.main([str(tmp_path / "sess"), "--check", cam.name, "--check-against", cam.name,
                          "--lockstep-on", out.name, "--control", f"ipc://{tmp_path}/nobody.ctl"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "cannot reach the daemon's control endpoint" in err and "--control none" in err
    out.close()
    cam.close()


def test_outputs_caught_up_from_a_circular_buffer_find_their_input_by_atime():
    from rtc.record.check import fill_triggers

    rec_trig = np.array([11, 0, 0, 14, 0], np.uint64)  # outputs 2, 3, 5 came from the buffer: no trigger
    rec_atime = np.array([100, 200, 300, 400, 999], np.int64)
    in_cnt0 = np.array([11, 12, 13, 14], np.uint64)
    in_atime = np.array([100, 200, 300, 400], np.int64)
    filled, n = fill_triggers(rec_trig, rec_atime, in_cnt0, in_atime)
    assert filled.tolist() == [11, 12, 13, 14, 0] and n == 2  # an atime of no input stays unpaired


def test_replay_refuses_to_replace_a_live_stream_of_another_shape(shm, uid, tmp_path):
    src = _one_frame_session(uid, tmp_path / "a")
    other = Stream.create(f"{uid}other", (3,), np.int16)
    sess = Session(tmp_path / "a")
    with pytest.raises(ReplayError, match=f"{uid}other.*exists as.*--replace"):
        Replayer(sess, {src.name: other.name}, parse_timing("fast")).run()
    assert other.shape == (3,) and Stream.open(other.name).inode == other.inode  # untouched
    r = Replayer(sess, {src.name: other.name}, parse_timing("fast"), replace=True).run()
    assert r.frames == 1 and Stream.open(other.name).shape == SHAPE
    other.close()
    src.close()


def test_replay_from_memory_mapped_chunks_matches_preloaded(shm, uid, tmp_path):
    frames = _frames(30, seed=9)
    src = Stream.create(f"{uid}s", SHAPE, np.float32)
    rec = Recorder(RecorderConfig(streams=(src.name,), out=str(tmp_path / "a"), rotate_mb=0.002)).start()
    for k in range(30):  # 0.002 MB chunks: a new chunk every 4 frames or so (the writer drains in batches)
        src.write(frames[k])
        _seen(rec, [k + 1])
    rec.stop()
    sess = Session(tmp_path / "a")
    assert len(sess.entry(src.name).chunks) >= 2
    mapped = Replayer(sess, {src.name: f"{uid}m"}, parse_timing("fast"), preload=False)
    loaded = Replayer(sess, {src.name: f"{uid}m"}, parse_timing("fast"), preload=True)
    assert len(mapped.records[0]) == 30
    for k in range(30):
        assert mapped.records[0][k].tobytes() == loaded.records[0][k].tobytes()
    assert np.array_equal(mapped.records[0]["cnt0"], loaded.records[0]["cnt0"])
    r = mapped.run()
    assert r.frames == 30 and np.array_equal(Stream.open(f"{uid}m").array, frames[-1])
    src.close()


def test_capture_drain_drops_posts_made_by_a_control_request(shm, uid):
    out = Stream.create(f"{uid}dm", (4,), np.float32)
    capture = OutputCapture(out.name, capacity=8)
    out.write(np.zeros(4, np.float32))  # a `zero` request's DM post: no trigger
    assert capture.drain() == 1 and capture.drain() == 0
    out.write(np.ones(4, np.float32), trigger=(1, 7, 0, 0))  # the output of replayed frame cnt0 7
    assert capture.wait_for(7, timeout=2.0)
    data, _, trig = capture.frames()
    assert trig.tolist() == [7] and data[0].tolist() == [1.0] * 4  # the unstamped post did not stand in for it
    capture.stop()
    out.close()


def test_replay_into_a_stream_a_live_process_writes_says_to_stop_it_first(shm, uid, tmp_path):
    """Replaying into the camera stream while the camera (or `rtc sim`) still writes it would interleave two
    writers' frames: refused, naming the PID to stop."""
    import subprocess
    import sys

    src = _one_frame_session(uid, tmp_path / "a")
    src.close()
    code = (f"import time, numpy as np; from streams import Stream; s = Stream.open({src.name!r})\n"
            f"s.write(np.zeros({SHAPE!r}, np.float32)); print('ready', flush=True); time.sleep(30)")
    camera = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert camera.stdout.readline().strip() == "ready"
        with pytest.raises(ReplayError, match=f"written by PID {camera.pid}.*stop PID {camera.pid} first"):
            Replayer(Session(tmp_path / "a"), {src.name: src.name}, parse_timing("fast")).run()
    finally:
        camera.kill()
        camera.wait()
    r = Replayer(Session(tmp_path / "a"), {src.name: src.name}, parse_timing("fast")).run()  # its writer gone
    assert r.frames == 1
