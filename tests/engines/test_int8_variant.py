"""The FP32 + int8-dense-layers variant (linear path and centred head): block quantisation, accuracy against FP32, and the CPU loader's choice."""

from __future__ import annotations

import numpy as np
import pytest

from engines import load_engine
from engines.training.quantize import dequantize_blocks, quantize_blocks
from engines.variants import SPEED_MARGIN, choose, int8_sibling


def test_block_quantisation_error_is_at_most_half_a_step():
    rng = np.random.default_rng(0)
    w = (rng.standard_normal((100, 7)) * np.linspace(0.01, 3, 7)).astype(np.float32)  # K not a multiple of 32
    q, scale = quantize_blocks(w, 32)
    assert q.dtype == np.uint8 and q.shape == (7, 4, 32) and scale.shape == (28,)
    back = dequantize_blocks(q, scale, 100)
    step = np.repeat(scale.reshape(7, 4), 32, axis=1)[:, :100].T
    assert np.all(np.abs(back - w) <= 0.5 * step + 1e-7)
    assert np.abs(back - w).max() > 0  # it really quantised


def test_choice_needs_both_accuracy_and_speed():
    assert choose(100.0, 80.0, 1e-3, 5e-3)[0]
    assert not choose(100.0, 80.0, 6e-3, 5e-3)[0]                   # faster but not accurate enough
    assert not choose(100.0, SPEED_MARGIN * 100.0 + 1, 1e-3, 5e-3)[0]  # accurate but not faster
    assert not choose(100.0, 50.0, float("nan"), 5e-3)[0]           # no way to check: fp32


@pytest.fixture(scope="module")
def shipped_pair(tmp_path_factory):
    """A tiny CNN exported with the variant, renamed as shipped models are (X_fp32.onnx / X_int8.onnx)."""
    from engines.training import export_onnx
    from tests.engines.conftest import SHAPE, tiny_metadata
    from tests.engines.test_model_and_export import tiny_model

    rng = np.random.default_rng(7)
    m, _, _ = tiny_model(rng)
    out = tmp_path_factory.mktemp("variant")
    x = rng.standard_normal((8, *SHAPE)).astype(np.float32)
    report = export_onnx(m, tiny_metadata(), out, x_val=x, fp16=False, int8=True)
    (out / "model_fp32.onnx").rename(out / "tiny_cnn_fp32.onnx")
    (out / "model_int8.onnx").rename(out / "tiny_cnn_int8.onnx")
    return out, report, x


def test_variant_is_accurate_and_carries_its_bound(shipped_pair):
    out, report, x = shipped_pair
    e32 = load_engine(out / "tiny_cnn_fp32.onnx", provider="cpu", precision="fp32")
    e8 = load_engine(out / "tiny_cnn_int8.onnx", provider="cpu")
    bound = e8.metadata.extra["accuracy_bound_rel"]
    assert 5e-3 <= bound <= 2e-2 and e8.metadata.extra["variant_of"] == "fp32"
    a, b = e8.run_batch(x), e32.run_batch(x)
    assert np.max(np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)) <= bound
    assert report["errors"]["int8_vs_fp32_max"] > 0


def test_auto_on_cpu_measures_and_records_its_choice(shipped_pair):
    out, _, _ = shipped_pair
    assert int8_sibling(out / "tiny_cnn_fp32.onnx") == out / "tiny_cnn_int8.onnx"
    eng = load_engine(out / "tiny_cnn_fp32.onnx", provider="cpu")
    sel = eng.selection
    assert sel["chosen"] in ("fp32", "int8") and sel["error_vs_fp32"] <= sel["bound"]
    assert sel["fp32_median_us"] > 0 and sel["int8_median_us"] > 0
    assert (sel["chosen"] == "int8") == choose(sel["fp32_median_us"], sel["int8_median_us"], sel["error_vs_fp32"],
                                               sel["bound"])[0]
    assert eng.path.name == f"tiny_cnn_{sel['chosen']}.onnx"
    plain = load_engine(out / "tiny_cnn_fp32.onnx", provider="cpu", precision="fp32")
    assert plain.path.name == "tiny_cnn_fp32.onnx" and not hasattr(plain, "selection")


def test_an_inaccurate_sibling_is_refused_even_if_faster(shipped_pair, tmp_path):
    """Corrupt the sibling's bound to zero-ish: the loader must fall back to fp32 whatever the timing says."""
    import shutil

    from engines.metadata import ModelMetadata
    from engines.onnx_engine import write_onnx_metadata

    out, _, _ = shipped_pair
    for name in ("tiny_cnn_fp32.onnx", "tiny_cnn_int8.onnx"):
        shutil.copy(out / name, tmp_path / name)
    e8 = load_engine(tmp_path / "tiny_cnn_int8.onnx", provider="cpu")
    meta: ModelMetadata = e8.metadata.with_extra(accuracy_bound_rel=1e-9)
    write_onnx_metadata(tmp_path / "tiny_cnn_int8.onnx", meta)
    eng = load_engine(tmp_path / "tiny_cnn_fp32.onnx", provider="cpu")
    assert eng.selection["chosen"] == "fp32" and "above its bound" in eng.selection["reason"]


def _residual_only_fp32(tmp_path, rank=None):
    """A tiny CNN whose output is its residual path alone (linear path zero) with a large anchor f(0): the case
    where an int8 head computed on f(x) rather than f(x) - f(0) loses small wavefronts."""
    import torch

    from engines.training import export_onnx
    from tests.engines.conftest import N_MODES, SHAPE, tiny_metadata
    from tests.engines.test_model_and_export import tiny_model

    m, _, _ = tiny_model(np.random.default_rng(3), rank=rank)
    with torch.no_grad():
        for p in m.linear.parameters():
            p.zero_()
        m.residual.head.weight.mul_(40.0)
        m.residual.head.bias.add_(200.0)  # the anchor grows with it; the signal f(x) - f(0) does not
    export_onnx(m, tiny_metadata(N_MODES, SHAPE), tmp_path, x_val=np.zeros((2, *SHAPE), np.float32), fp16=False)
    return tmp_path / "model_fp32.onnx", SHAPE


def _max_rel_at(path_a, path_b, x):
    """(max over frames of |a - b| / |b|, smallest |b|): plain relative errors, no floor."""
    import onnxruntime as ort

    def run(p):
        s = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
        return np.concatenate([s.run(None, {s.get_inputs()[0].name: f[None]})[0] for f in x])

    a, b = run(path_a), run(path_b)
    nb = np.linalg.norm(b.astype(np.float64), axis=1)
    return float((np.linalg.norm(a.astype(np.float64) - b, axis=1) / np.maximum(nb, 1e-30)).max()), float(nb.min())


@pytest.mark.parametrize("rank", [None, 3], ids=["full-rank: fused", "low-rank: separate"])
def test_centred_head_keeps_small_wavefronts_accurate_and_the_centring_is_what_does_it(tmp_path, monkeypatch, rank):
    from engines.training import quantize

    src, shape = _residual_only_fp32(tmp_path, rank)
    x = np.random.default_rng(4).standard_normal((6, *shape)).astype(np.float32) * 0.3
    centred = tmp_path / "centred.onnx"
    got = quantize.quantize_dense(src, centred)
    assert got["layout"] == ("head+linear fused" if rank is None else "head, linear"), got
    err, smallest = _max_rel_at(centred, src, x)
    assert smallest > 0.01  # small, but a real signal
    assert err < 0.02, err
    zero = np.zeros((1, *shape), np.float32)
    import onnxruntime as ort

    sess = ort.InferenceSession(str(centred), providers=["CPUExecutionProvider"])
    flat = sess.run(None, {sess.get_inputs()[0].name: zero})[0]
    assert np.abs(flat).max() < 1e-3 * smallest  # a flat frame gives ~0: the folded bias W f(0) + b - anchor
    plain = tmp_path / "plain.onnx"  # the same rewrite without centring: f(0) taken as 0
    monkeypatch.setattr(quantize, "_features_at_zero", lambda model, name: np.zeros(_feature_size(src)))
    quantize.quantize_dense(src, plain)
    err_plain, _ = _max_rel_at(plain, src, x)
    assert err_plain > 3 * err, (err_plain, err)


def _feature_size(src):
    import onnx

    from engines.training.quantize import _head_pattern

    pat = _head_pattern(onnx.load(str(src)))
    return pat["w"].shape[0]


def test_a_graph_without_the_exported_head_falls_back_to_the_linear_path(tmp_path):
    import onnx

    from engines.training.quantize import quantize_dense
    from tests.engines.conftest import N_MODES

    src, _ = _residual_only_fp32(tmp_path)
    model = onnx.load(str(src))
    for node in model.graph.node:  # break the pattern: the anchor subtraction no longer reads 'anchor'
        if node.op_type == "Sub":
            node.input[1] = node.input[1] + "_x"
    model.graph.initializer.append(onnx.numpy_helper.from_array(np.zeros((1, N_MODES), np.float32), "anchor_x"))
    odd = tmp_path / "odd.onnx"
    onnx.save(model, str(odd))
    got = quantize_dense(odd, tmp_path / "out.onnx")
    assert got["layout"] == "linear only" and got["replaced"] == ["/linear/v/MatMul"], got
    kinds = {n.op_type for n in onnx.load(str(tmp_path / "out.onnx")).graph.node}
    assert "Gemm" in kinds and "MatMulNBits" in kinds  # the head stays FP32


def test_rtc_export_int8_of_rewrites_the_shipped_sibling(tmp_path, capsys):
    """The command models.json names for the shipped int8 files, run on a copy of the shipped small FP32 file."""
    import json
    import shutil

    from rtc.cli.export import main
    from rtc.paths import MODELS_DIR

    fp32 = tmp_path / "small_cnn_fp32.onnx"
    shutil.copy(MODELS_DIR / "small_cnn_fp32.onnx", fp32)
    assert main(["--int8-of", str(fp32), "--n-val", "24"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["int8_layout"] == "head+linear fused" and report["n_val"] == 24
    assert 0 < report["int8_vs_fp32_max"] <= report["accuracy_bound_rel"] <= 2e-2
    e8 = load_engine(tmp_path / "small_cnn_int8.onnx", provider="cpu")
    assert e8.metadata.precision == "int8" and "MatMulNBits" in e8.precision_executed
    e32 = load_engine(fp32, provider="cpu", precision="fp32")
    x = np.ascontiguousarray(e32.metadata.reference.x)
    from engines.variants import relative_errors

    assert relative_errors(e8.run_batch(x), e32.run_batch(x)).max() <= report["accuracy_bound_rel"]
    shipped = json.loads((MODELS_DIR / "small_models.json").read_text())  # written by `rtc train` (int8 = true)
    assert "small_cnn_int8.onnx" in shipped["files"] and shipped["config"]["export"]["int8"] is True
    assert 0 < shipped["validation"]["export_errors"]["int8_vs_fp32_max"] <= 2e-2
    other = tmp_path / "model.onnx"
    shutil.copy(fp32, other)
    assert main(["--int8-of", str(other)]) == 2  # not X_fp32.onnx: no sibling name
    assert "must be named X_fp32.onnx" in capsys.readouterr().err
    assert main(["--int8-of", str(tmp_path / "none_fp32.onnx")]) == 2
