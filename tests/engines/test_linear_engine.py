"""LinearEngine: numbers, conformance, and clear errors for bad files."""

from __future__ import annotations

import numpy as np
import pytest

from engines import (
    LinearEngine,
    MetadataError,
    ModelFileError,
    check_engine,
    load_engine,
)
from tests.engines.conftest import SHAPE


def test_numbers_equal_the_control_matrix_product(linear_file, rng):
    path, cm, mask = linear_file
    eng = load_engine(path)
    assert isinstance(eng, LinearEngine) and eng.metadata.kind == "linear"
    x = rng.standard_normal(SHAPE).astype(np.float32)
    np.testing.assert_allclose(eng.run(x), cm.astype(np.float64) @ x[mask], rtol=1e-5, atol=1e-5)


def test_conformance(linear_file):
    check_engine(lambda: LinearEngine(linear_file[0]))


def test_truncated_file_is_a_model_file_error(linear_file, tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(linear_file[0].read_bytes()[:200])
    with pytest.raises(ModelFileError, match="bad.npz"):
        load_engine(bad)


def test_missing_metadata_is_a_metadata_error(tmp_path):
    path = tmp_path / "nometa.npz"
    np.savez(path, control_matrix=np.zeros((2, 3), np.float32), valid_index=np.arange(3))
    with pytest.raises(MetadataError, match="metadata"):
        load_engine(path)


def test_unknown_suffix_and_missing_file(tmp_path):
    with pytest.raises(ModelFileError, match="no such"):
        load_engine(tmp_path / "none.onnx")
    (tmp_path / "m.pt").write_bytes(b"x")
    with pytest.raises(ModelFileError, match="unknown model type"):
        load_engine(tmp_path / "m.pt")


@pytest.mark.parametrize("variant", ["plain", "dark_mask", "origins"])
def test_folded_preprocessing_equals_preprocess_then_mvm_to_roundoff(variant):
    """FoldedLinear: the preprocessing folded into the matrix; equal to float32 round-off (not bitwise)."""
    import tempfile
    from pathlib import Path

    from engines import ModelMetadata, Preprocessor, PreprocessParams, save_linear
    from engines.errors import LowFluxError
    from engines.preprocess import input_valid_mask

    rng = np.random.default_rng(7)
    p, h = 12, 24
    ref = rng.uniform(0.5, 1.5, (h, h)).astype(np.float32)
    ref /= ref.sum()
    kw = {}
    if variant == "dark_mask":
        kw = {"dark": rng.uniform(0, 3, (h, h)).astype(np.float32), "mask": rng.uniform(0, 1, (h, h)) > 0.2}
    if variant == "origins":  # not on a 2x2 grid: the gather path of the preprocessor
        kw = {"quadrant_origins": ((0, 0), (1, 12), (12, 1), (11, 11))}
    prm = PreprocessParams((h, h), p, ref, image_norm=37.0, min_flux=10.0, **kw)
    pre = Preprocessor(prm)
    mask = input_valid_mask((4, p, p), 1)  # border 1 of the matrix, 2 of the preprocessing: some zero columns
    cm = rng.normal(0, 1, (9, int(mask.sum()))).astype(np.float32)
    meta = ModelMetadata((4, p, p), 9, "test", "", "", "fp32", "linear", prm, {})
    with tempfile.TemporaryDirectory() as tmp:
        eng = LinearEngine(save_linear(Path(tmp) / "m.npz", cm, meta, valid_mask=mask))
    fold = eng.folded(pre)
    x = np.empty((4, p, p), np.float32)
    want, got = np.empty(9, np.float32), np.empty(9, np.float32)
    for _ in range(20):
        raw = (rng.poisson(ref * 5e4 * rng.uniform(0.5, 2)) + (kw["dark"] if "dark" in kw else 0)).astype(np.float32)
        eng.run(pre.run(raw, x), out=want)
        fold.run_raw(raw, got)
        exact = cm.astype(np.float64) @ pre.run(raw, x).astype(np.float64)[mask]
        # both within float32 round-off of the float64 product (relative to the largest term)
        tol = 1e-5 * float(np.abs(cm).max() * np.abs(x[mask]).sum())
        assert np.abs(got - exact).max() < tol and np.abs(want - exact).max() < tol
    with pytest.raises(LowFluxError) as a:
        pre.run(np.zeros((h, h), np.float32), x)
    with pytest.raises(LowFluxError) as b:
        fold.run_raw(np.zeros((h, h), np.float32), got)
    assert a.value.flux == b.value.flux
