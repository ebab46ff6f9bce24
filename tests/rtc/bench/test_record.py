"""Smoke test of ``rtc bench record``: runs a short case and writes one JSON object per case."""

from __future__ import annotations

import json

import pytest

from rtc.bench import record as bench


@pytest.mark.bench
def test_bench_record_writes_json_cases(shm, tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--seconds", "0.2", "--rate", "500", "--shape", "2x16x16", "--targets", "tmpfs",
                       "--json", str(out)]) == 0
    cases = json.loads(out.read_text())
    assert [c["case"] for c in cases] == ["record-tmpfs", "replay-recorded"]
    rec = cases[0]
    assert rec["frames_produced"] == 100
    assert rec["frames_written"] + rec["drops_total"] == rec["frames_produced"]
    assert cases[1]["frames"] == rec["frames_written"]
    assert "CPUs" in capsys.readouterr().out
    assert not list(shm.iterdir())  # the producer's and the replay's streams are removed


def test_bench_record_usage_errors(capsys):
    assert bench.main(["--shape", "4xq"]) == 2
    assert bench.main(["--targets", "cloud"]) == 2
    assert "tmpfs" in capsys.readouterr().err
