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


@pytest.mark.bench
def test_bench_engine_runs_on_a_control_computer_without_torch_or_onnx(tmp_path, monkeypatch, capsys):
    """The control computer has no train extra: the engine benchmark still times what it can."""
    import sys

    from rtc.bench.engine import main

    for name in ("torch", "onnx"):
        monkeypatch.setitem(sys.modules, name, None)  # `import torch` raises ImportError
    out = tmp_path / "bench.json"
    assert main(["--sizes", "small", "--iters", "20", "--providers", "cpu", "--json", str(out)]) == 0
    cases = {r["case"] for r in json.loads(out.read_text())}
    assert {"dense-mvm-numpy", "linear-engine"} <= cases and not any(c.startswith("cnn") for c in cases)
    assert "install the train extra" in capsys.readouterr().err


@pytest.mark.bench
def test_exporter_messages_stay_out_of_the_table(tmp_path, capfd):
    from rtc.bench.engine import main

    assert main(["--sizes", "small", "--iters", "10", "--providers", "cpu"]) == 0
    captured = capfd.readouterr()
    table = captured.out.splitlines()
    head = next(i for i, line in enumerate(table) if line.startswith("case"))
    assert all(len(line.split()) >= 7 for line in table[head + 1:])  # only table rows after the header
    noisy = [line for line in captured.err.splitlines() if "quantiz" in line.lower() and "kept out" not in line]
    assert not noisy, noisy


@pytest.mark.bench
def test_bench_engine_times_shipped_files_at_a_given_precision(tmp_path):
    from rtc.bench.engine import main
    from rtc.paths import MODELS_DIR

    out = tmp_path / "bench.json"
    fp32 = str(MODELS_DIR / "small_cnn_fp32.onnx")
    int8 = str(MODELS_DIR / "small_cnn_int8.onnx")
    assert main(["--sizes", "", "--iters", "20", "--providers", "cpu", "--model", f"{fp32}@fp32",
                 "--model", int8, "--model", fp32, "--json", str(out)]) == 0
    rows = {r["case"]: r for r in json.loads(out.read_text())}
    assert rows["model:small_cnn_fp32.onnx@fp32"]["precision_executed"] == "fp32"
    assert "MatMulNBits" in rows["model:small_cnn_int8.onnx"]["precision_executed"]
    auto = next(r for c, r in rows.items() if c.startswith("model:small_cnn_fp32.onnx->"))
    assert auto["selection"]["chosen"] in ("fp32", "int8")  # auto: the loader's measured pick
    assert main(["--sizes", "", "--iters", "5", "--providers", "cpu", "--model", f"{int8}@fp32"]) == 1
