"""Model files carry reference inputs/outputs of their own runtime; add_reference_outputs adds them to old files."""

from __future__ import annotations

import numpy as np
import pytest

from engines import (
    MetadataError,
    ModelMetadata,
    add_reference_outputs,
    load_engine,
    save_linear,
)
from engines.metadata import REFERENCE_FRAMES

from .conftest import N_MODES, SHAPE, tiny_metadata


def _tiny_onnx(path, rng, meta):
    """A one-MatMul ONNX graph (wfs (N,4,8,8) -> modes (N,6)) with our metadata."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    from engines.onnx_engine import write_onnx_metadata

    w = rng.standard_normal((int(np.prod(SHAPE)), N_MODES)).astype(np.float32)
    g = helper.make_graph(
        [helper.make_node("Reshape", ["wfs", "shape"], ["flat"]), helper.make_node("MatMul", ["flat", "w"], ["modes"])],
        "tiny", [helper.make_tensor_value_info("wfs", TensorProto.FLOAT, ["N", *SHAPE])],
        [helper.make_tensor_value_info("modes", TensorProto.FLOAT, ["N", N_MODES])],
        [numpy_helper.from_array(w, "w"), numpy_helper.from_array(np.array([-1, w.shape[0]], np.int64), "shape")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))
    write_onnx_metadata(path, meta)
    return w


def _strip_reference(path):
    """Rewrite a linear file as an older exporter wrote it: no reference set."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = ModelMetadata.from_json(str(arrays["metadata"][()])).with_reference(None)
    arrays["metadata"] = np.array(meta.to_json())
    np.savez(path, **arrays)


def test_save_linear_stores_reference_outputs_the_engine_reproduces(linear_file):
    path, cm, mask = linear_file
    e = load_engine(path)
    ref = e.metadata.reference
    assert ref is not None and ref.x.shape == (REFERENCE_FRAMES, *SHAPE) and ref.y.shape == (REFERENCE_FRAMES, N_MODES)
    np.testing.assert_array_equal(np.stack([e.run(x) for x in ref.x]), ref.y)
    assert not np.any(ref.x[0]) and np.any(ref.x[1])  # a zero frame and real inputs
    np.testing.assert_allclose(ref.y[1], cm @ ref.x[1][mask], rtol=1e-5, atol=1e-4)


def test_add_reference_outputs_to_an_old_linear_file_and_declare_its_sensor(linear_file, rng):
    path, cm, mask = linear_file
    _strip_reference(path)
    assert load_engine(path).metadata.reference is None
    x = rng.standard_normal((3, *SHAPE)).astype(np.float32)
    assert add_reference_outputs(path, x, sensor="unmodulated") == [path]
    e = load_engine(path)
    assert e.metadata.sensor == "unmodulated" and e.metadata.extra["note"] == "t"  # the rest is kept
    np.testing.assert_array_equal(e.metadata.reference.x, x)
    np.testing.assert_array_equal(e.metadata.reference.y, np.stack([e.run(xi) for xi in x]))
    with pytest.raises(MetadataError, match="sensor must be"):
        add_reference_outputs(path, sensor="pyramid")
    with pytest.raises(MetadataError, match="reference inputs"):
        add_reference_outputs(path, x[:, :2])


def test_add_reference_outputs_to_an_onnx_file(tmp_path, rng):
    path = tmp_path / "tiny.onnx"
    w = _tiny_onnx(path, rng, tiny_metadata())
    assert load_engine(path, provider="cpu").metadata.reference is None
    add_reference_outputs(path, sensor="modulated")
    e = load_engine(path, provider="cpu")
    ref = e.metadata.reference
    assert e.metadata.sensor == "modulated" and ref.rtol == 1e-3 and "CPU" in ref.computed_by
    np.testing.assert_allclose(ref.y, ref.x.reshape(len(ref.x), -1) @ w, rtol=1e-5, atol=1e-4)


def test_metadata_round_trips_the_reference_and_refuses_a_malformed_one(linear_file):
    meta = load_engine(linear_file[0]).metadata
    again = ModelMetadata.from_json(meta.to_json())
    np.testing.assert_array_equal(again.reference.y, meta.reference.y)
    bad = meta.to_props()
    bad["reference"] = '{"x": {"dtype": "float32", "shape": [1, 4, 8, 8], "b64": "AAAA"}, "y": null}'
    with pytest.raises(MetadataError, match="bad metadata"):
        ModelMetadata.from_props(bad)


def test_save_linear_takes_given_reference_frames(tmp_path, rng):
    cm = rng.standard_normal((N_MODES, int(np.prod(SHAPE)))).astype(np.float32)
    x = rng.standard_normal((2, *SHAPE)).astype(np.float32)
    e = load_engine(save_linear(tmp_path / "l.npz", cm, tiny_metadata(kind="linear"), reference_x=x))
    np.testing.assert_array_equal(e.metadata.reference.x, x)
    with pytest.raises(MetadataError, match="reference_x"):
        save_linear(tmp_path / "m.npz", cm, tiny_metadata(kind="linear"), reference_x=x[0])
