"""Smoke test of ``rtc bench engine``: it runs at the small size and writes the JSON schema."""

from __future__ import annotations

import json

import pytest


@pytest.mark.bench
def test_bench_engine_small_writes_json(tmp_path):
    from rtc.bench.engine import main

    out = tmp_path / "bench.json"
    assert main(["--sizes", "small", "--iters", "20", "--providers", "cpu", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    cases = {r["case"] for r in rows}
    assert {"dense-mvm-numpy", "dense-mvm-ort", "linear-engine", "cnn-fp32-file", "cnn-fp16-file"} <= cases
    for r in rows:
        assert {"case", "size", "provider", "precision_executed", "median_us", "p99_us", "max_us"} <= set(r)
    assert main(["--sizes", "huge"]) == 2
