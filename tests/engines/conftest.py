"""Tiny engines and datasets shared by the engines tests (P = 8, a handful of modes, seeded)."""

from __future__ import annotations

import numpy as np
import pytest

from engines import ModelMetadata, PreprocessParams

P = 8
N_MODES = 6
SHAPE = (4, P, P)


def tiny_metadata(n_modes: int = N_MODES, shape=SHAPE, kind: str = "cnn") -> ModelMetadata:
    ref = np.full((2 * shape[1], 2 * shape[2]), 1.0 / (4 * shape[1] * shape[2]), np.float32)
    pre = PreprocessParams(frame_shape=ref.shape, pupil_box=shape[1], reference=ref, image_norm=100.0)
    return ModelMetadata(shape, n_modes, "test-basis-v1", "sha256:test", "test", "fp32", kind, pre, {"note": "t"})


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def linear_file(tmp_path, rng):
    """A LinearEngine .npz over the pixels inside the 2-px border, with its control matrix."""
    from engines import save_linear

    mask = np.zeros(SHAPE, bool)
    mask[:, 2:-2, 2:-2] = True
    cm = rng.standard_normal((N_MODES, int(mask.sum()))).astype(np.float32)
    path = save_linear(tmp_path / "linear.npz", cm, tiny_metadata(kind="linear"), valid_mask=mask)
    return path, cm, mask
