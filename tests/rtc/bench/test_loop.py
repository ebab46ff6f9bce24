"""``rtc bench loop``: the shipped configs as shipped (safety on), every posted frame accounted for, overhead that
includes the writes after the DM post; a few hundred frames, JSON rows with the documented keys."""

from __future__ import annotations

import json

import pytest

from rtc.bench import loop as bench_loop


def test_the_benchmark_changes_only_names_sockets_cpus_and_loop_on(tmp_path):
    from rtc.daemon.config import load_loop_config

    over = bench_loop.bench_overrides(tmp_path, "t", 1000, 0.0, 5.0, 1, 50)
    assert set(over) == {"name", "input", "dm", "controller", "control", "realtime"}
    assert over["controller"] == {"loop_on_at_start": True} and set(over["dm"]) == {"prefix"}
    for name, path in bench_loop.SHIPPED.items():
        shipped, bench = load_loop_config(path), load_loop_config(path, over)
        assert bench.safety == shipped.safety and bench.safety.enabled, name
        assert bench.dm.stroke_um == shipped.dm.stroke_um > 0 and bench.dm.m2c == shipped.dm.m2c
        assert bench.controller.limit_nm == shipped.controller.limit_nm
        assert bench.controller.gain == shipped.controller.gain and bench.engine == shipped.engine


@pytest.mark.bench
@pytest.mark.slow
def test_bench_loop_accounts_for_every_posted_frame(tmp_path):
    out = tmp_path / "b.json"
    rc = bench_loop.main(["--frames", "300", "--warmup", "50", "--rates", "500", "--engines", "linear",
                          "--probe-s", "0.4", "--in-process", "--json", str(out)])
    assert rc == 0
    rows = json.loads(out.read_text())
    assert [r["case"] for r in rows] == ["linear@500Hz/semaphore", "linear@in-process/trimmed"]
    for r in rows:
        terms = r["warmup_frames"] + r["frames"] + r["missed_frames"] + r["errors"] + r["unread"]
        assert r["accounted"] and r["posted"] == terms == 350, r
        assert r["safety"] is True and r["config"].endswith("small_linear.toml")
        assert r["overrides"]["controller"] == {"loop_on_at_start": True}
        # overhead = total - inference + the secondary writes (each >= 0), so never below total - inference
        assert r["secondary_median_us"] > 0 and r["overhead_median_us"] >= r["overhead_to_post_median_us"] > 0
    inproc = rows[1]  # camera and loop in one thread: every frame processed, none missed
    assert (inproc["frames"], inproc["missed_frames"], inproc["warmup_frames"], inproc["unread"]) == (300, 0, 50, 0)
    r = rows[0]
    for key in ("case", "rate_hz", "engine", "median_us", "p99_us", "p999_us", "max_us", "missed_frames", "frames",
                "trips", "inference_median_us"):
        assert key in r
    # a loaded shared machine may make the loop miss frames: only the bookkeeping is checked here
    assert r["engine"] == "linear" and r["rate_hz"] == 500 and r["frames"] > 0
    assert 0 < r["median_us"] <= r["p99_us"] <= r["max_us"]
    assert out.with_suffix(".png").exists()
    stalls = r["machine_stalls"]  # the same-run baseline: both probes, on the loop's CPU
    assert stalls["sleep"]["wakes"] == 400 and stalls["spin"]["seconds"] >= 0.2


@pytest.mark.bench
@pytest.mark.slow
def test_bench_loop_compares_hot_paths_and_wait_modes_in_one_run(tmp_path, capsys):
    out = tmp_path / "b.json"
    rc = bench_loop.main(["--frames", "200", "--warmup", "40", "--rates", "500", "--engines", "linear",
                          "--hotpaths", "reference,trimmed", "--wait-modes", "semaphore,poll", "--probe-s", "0",
                          "--json", str(out)])
    assert rc == 0
    rows = json.loads(out.read_text())
    got = [(r["wait_mode"], r["hotpath"]) for r in rows]
    assert got == [("semaphore", "reference"), ("semaphore", "trimmed"), ("poll", "reference"), ("poll", "trimmed")]
    assert [r["spin_us"] for r in rows] == [0.0, 0.0, 2000.0, 2000.0]  # poll: spin = the period
    for r in rows:
        assert r["accounted"] and r["overrides"]["realtime"]["hotpath"] == r["hotpath"]
    trimmed = [r for r in rows if r["hotpath"] == "trimmed"]
    for r in trimmed:  # each compared with the reference of the same wait mode, in the same run
        ref = next(b for b in rows if b["hotpath"] == "reference" and b["wait_mode"] == r["wait_mode"])
        assert r["overhead_ratio_to_reference"] == pytest.approx(r["overhead_median_us"] / ref["overhead_median_us"])
    assert "vs reference" in capsys.readouterr().out


def test_wait_modes_map_to_spin_us():
    assert bench_loop.spin_for("semaphore", 2000, 50) == 0.0
    assert bench_loop.spin_for("poll", 2000, 50) == 500.0
    assert bench_loop.spin_for("spin", 2000, 0) == bench_loop.DEFAULT_SPIN_US
    assert bench_loop.spin_for("spin", 2000, 80) == 80
    assert [bench_loop.wait_mode_of(s, 2000) for s in (0, 80, 500, 900)] == ["semaphore", "spin80", "poll", "poll"]


def test_bench_loop_usage_errors():
    assert bench_loop.main(["--engines", "gpu"]) == 2
    assert bench_loop.main(["--frames", "0"]) == 2
    assert bench_loop.main(["--hotpaths", "fast"]) == 2
    assert bench_loop.main(["--wait-modes", "busy"]) == 2
    assert bench_loop.main(["--repeats", "0"]) == 2


def test_peer_option_hands_over_to_rtc_bench_peer(monkeypatch):
    calls = []
    monkeypatch.setattr("subprocess.call", lambda cmd: calls.append(cmd) or 0)
    assert bench_loop.main(["--peer", "pyrtc", "--frames", "10"]) == 0
    assert calls[0][1:] == ["-m", "rtc.bench.peer", "--peer", "pyrtc", "--frames", "10"]
