"""The FP32 + int8-linear-path variant: block quantisation, accuracy against FP32, and the CPU loader's choice."""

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
    from tests.engines.test_model_and_export import tiny_model
    from tests.engines.conftest import SHAPE, tiny_metadata
    from engines.training import export_onnx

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
