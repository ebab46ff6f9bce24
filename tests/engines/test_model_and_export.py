"""CNN at initialisation == linear reconstructor; loss; ONNX export round trip, metadata, FP16 tolerance."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from engines import (
    InputShapeError,
    MetadataError,
    ModelFileError,
    OnnxEngine,
    check_engine,
    load_engine,
)
from engines.preprocess import input_valid_mask
from engines.training import (
    CnnReconstructor,
    export_onnx,
    low_rank_factors,
    relative_rms_loss,
)
from tests.engines.conftest import N_MODES, SHAPE, tiny_metadata

FP16_TOL = 2e-3  # relative rms error FP16 vs FP32 (fp16 has a 4.9e-4 unit roundoff; a few layers deep)


def tiny_model(rng, rank=None, scramble=True):
    mask = input_valid_mask(SHAPE)
    R = rng.standard_normal((N_MODES, int(mask.sum()))).astype(np.float32)
    m = CnnReconstructor(SHAPE, R, mask, rank=rank, widths=(4, 8), head_level=1, head_channels=2)
    if scramble:  # a trained-looking residual path, so the export tests exercise the U-Net too
        torch.manual_seed(0)
        torch.nn.init.normal_(m.residual.head.weight, std=0.05)
    return m, R, mask


def test_at_initialisation_the_cnn_is_exactly_the_linear_reconstructor(rng):
    m, R, mask = tiny_model(rng, scramble=False)
    x = rng.standard_normal((5, *SHAPE)).astype(np.float32)
    with torch.no_grad():
        y = m(torch.from_numpy(x)).double().numpy()
    want = x.reshape(5, -1)[:, mask.ravel()].astype(np.float64) @ R.T.astype(np.float64)
    np.testing.assert_allclose(y, want, rtol=1e-5, atol=1e-5)
    assert torch.count_nonzero(m.residual.head.weight) == 0


def test_low_rank_path_equals_its_factors_and_full_rank_equals_R(rng):
    R = rng.standard_normal((6, 40))
    U, V, err = low_rank_factors(R, 6)
    np.testing.assert_allclose(U @ V, R, atol=1e-5)
    assert err < 1e-6
    xs = rng.standard_normal((50, 40))
    U3, V3, err3 = low_rank_factors(R, 3, xs)
    assert 0 < err3 < 1
    m, R, mask = tiny_model(rng, rank=3, scramble=False)
    x = rng.standard_normal((2, *SHAPE)).astype(np.float32)
    with torch.no_grad():
        y = m(torch.from_numpy(x)).double().numpy()
    np.testing.assert_allclose(y, x.reshape(2, -1)[:, mask.ravel()] @ m.linear.matrix().T, rtol=1e-5, atol=1e-5)


def test_zero_input_gives_zero_output_even_when_trained(rng):
    m, _, _ = tiny_model(rng)
    with torch.no_grad():
        assert torch.allclose(m(torch.zeros(1, *SHAPE)), torch.zeros(1, N_MODES), atol=1e-6)


def test_relative_rms_loss_weights_1nm_and_500nm_alike(rng):
    y = torch.from_numpy(rng.standard_normal((1, 50)))
    e = torch.from_numpy(rng.standard_normal((1, 50)))
    y1, y500 = y / y.norm() * 1.0, y / y.norm() * 500.0
    e1, e500 = e / e.norm() * 0.1, e / e.norm() * 50.0  # 10 % error on both
    l1, l500 = float(relative_rms_loss(y1 + e1, y1)), float(relative_rms_loss(y500 + e500, y500))
    # equal up to eps_nm / ||y|| = 1e-3 at 1 nm; an MSE would weight them 250 000 : 1
    assert l1 == pytest.approx(l500, rel=2e-3) and l500 == pytest.approx(0.1, rel=1e-5)
    assert float(relative_rms_loss(torch.cat([y1 + e1, y500]), torch.cat([y1, y500]))) == pytest.approx(l1 / 2)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    rng = np.random.default_rng(5)
    m, _, _ = tiny_model(rng)
    x = rng.standard_normal((8, *SHAPE)).astype(np.float32)
    out = tmp_path_factory.mktemp("export")
    report = export_onnx(m, tiny_metadata(), out, x_val=x, fp16=True, int8=True)
    with torch.no_grad():
        y = m(torch.from_numpy(x)).numpy()
    return out, report, x, y


def test_ort_round_trip_equals_torch(exported):
    out, report, x, y = exported
    eng = load_engine(out / "model_fp32.onnx", provider="cpu", precision="fp32")  # not the int8 sibling
    got = np.stack([eng.run(xi) for xi in x])
    np.testing.assert_allclose(got, y, rtol=1e-4, atol=1e-4 * np.abs(y).max())
    assert report["errors"]["ort_fp32_vs_torch"] < 1e-5


def test_metadata_is_inside_every_file(exported):
    out, report, _, _ = exported
    for prec, path in report["files"].items():
        props = {p.key: p.value for p in onnx.load(path).metadata_props}
        for key in ("input_shape", "n_modes", "basis_id", "preprocess", "training_data_hash", "code_version"):
            assert key in props, f"{prec}: {key} missing"
        meta = OnnxEngine(path, provider="cpu", warmup=0).metadata
        assert meta.precision == prec and meta.n_modes == N_MODES and meta.basis_id == "test-basis-v1"
        assert meta.preprocess is not None and meta.preprocess.reference.shape == (16, 16)
        assert "export_errors" in meta.extra


def test_fp16_within_tolerance_of_fp32_and_reported_truthfully(exported):
    out, report, x, _ = exported
    e32 = load_engine(out, provider="cpu", precision="fp32")
    e16 = load_engine(out, provider="cpu", precision="fp16")
    a, b = e16.run_batch(x), e32.run_batch(x)
    rel = np.mean(np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1))
    assert rel < FP16_TOL
    assert report["errors"]["fp16_weights_vs_fp32"] < FP16_TOL
    assert e32.precision_executed == "fp32"
    assert e16.precision_executed == "fp32 (fp16 model upcast by CPUExecutionProvider)"
    assert load_engine(out / "model_int8.onnx", provider="cpu").precision_executed.startswith("fp32 convolutions + 1 MatMulNBits (int8 weights")


def test_onnx_engine_conformance(exported):
    check_engine(lambda: OnnxEngine(exported[0] / "model_fp32.onnx", provider="cpu", warmup=1))


def test_wrong_input_shape_is_a_clear_error(exported):
    eng = load_engine(exported[0] / "model_fp32.onnx", provider="cpu", precision="fp32")
    with pytest.raises(InputShapeError, match=r"\(4, 8, 8\)"):
        eng.run(np.zeros((4, 9, 9), np.float32))


def test_corrupt_onnx_is_a_model_file_error(exported, tmp_path):
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"\x08\x07garbage" + (exported[0] / "model_fp32.onnx").read_bytes()[:300])
    with pytest.raises(ModelFileError, match="corrupt.onnx"):
        load_engine(bad)


def test_missing_metadata_is_a_metadata_error(exported, tmp_path):
    m = onnx.load(str(exported[0] / "model_fp32.onnx"))
    del m.metadata_props[:]
    path = tmp_path / "nometa.onnx"
    onnx.save(m, str(path))
    with pytest.raises(MetadataError, match="missing metadata"):
        load_engine(path)


def test_fp16_file_keeps_head_linear_path_and_output_arithmetic_fp32_without_round_trips(exported):
    from onnx import numpy_helper

    out, report, x, _ = exported
    m16 = onnx.load(out / "model_fp16.onnx")
    inits = {t.name: t.data_type for t in m16.graph.initializer}
    assert inits["residual.head.weight"] == onnx.TensorProto.FLOAT and inits["anchor"] == onnx.TensorProto.FLOAT
    assert inits["residual.stem.0.0.weight"] == onnx.TensorProto.FLOAT16  # the body is FP16
    producer = {o: n for n in m16.graph.node for o in n.output}
    for n in m16.graph.node:  # no FP32 -> FP16 -> FP32 pair rounding an FP32 tensor on its way
        if n.op_type == "Cast" and n.input[0] in producer and producer[n.input[0]].op_type == "Cast":
            raise AssertionError(f"cast round trip {producer[n.input[0]].name} -> {n.name}")
    # re-anchored: a flat frame is exactly 0 in the FP16 file too
    e16 = load_engine(out, provider="cpu", precision="fp16")
    assert np.abs(e16.run(np.zeros(SHAPE, np.float32))).max() < 1e-5
    assert report["errors"]["fp16_arithmetic_vs_fp32_torch"] < 10 * FP16_TOL
    assert numpy_helper.to_array(next(t for t in m16.graph.initializer if t.name == "anchor")).dtype == np.float32


def test_compacted_fp16_file_keeps_fp32_arithmetic_and_accuracy(exported, tmp_path):
    """FP16 storage of the FP32-kept weights (+ Cast): smaller file, same tolerance, zero frame still -> 0."""
    from engines.training.export import _reanchor, compact_fp32_weights

    out, _, x, _ = exported
    m16 = onnx.load(str(out / "model_fp16.onnx"))
    n = compact_fp32_weights(m16, min_weights=1)
    assert n >= 2  # at least the linear path and the head weights
    assert sum(node.op_type == "Cast" and node.name.endswith("__to_fp32") for node in m16.graph.node) == n
    _reanchor(m16, 10.0, SHAPE)
    path = tmp_path / "compact.onnx"
    onnx.save(m16, str(path))
    assert path.stat().st_size < (out / "model_fp16.onnx").stat().st_size
    e = OnnxEngine(path, provider="cpu", warmup=0)
    e32 = load_engine(out / "model_fp32.onnx", provider="cpu", precision="fp32")
    a, b = e.run_batch(x), e32.run_batch(x)
    assert np.mean(np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)) < FP16_TOL
    assert np.abs(e.run(np.zeros(SHAPE, np.float32))).max() < 1e-3
