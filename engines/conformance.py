"""`check_engine(maker)`: the behaviour every engine backend must show (trio-style conformance suite).

Where it sits: used by ``tests/engines`` on :class:`OnnxEngine` and :class:`LinearEngine`, and usable by anyone
adding a backend. ``maker()`` returns a fresh engine; the suite raises AssertionError naming the broken rule.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from engines.engine import Engine
from engines.errors import InputShapeError
from engines.metadata import ModelMetadata

__all__ = ["check_engine"]


def check_engine(maker: Callable[[], Engine], *, atol: float = 1e-4, seed: int = 0) -> None:
    """Run the conformance suite on engines produced by ``maker``.

    Checks: Protocol attributes and types; output float32 (n_modes,); ``out=`` is filled in place and returned;
    (4,P,P) and (1,4,P,P) inputs agree; repeated calls are deterministic; a zero input gives a finite output;
    no hidden state between frames (A, B, A gives A twice); ``run_batch`` (if present) equals per-frame ``run``
    within ``atol`` relative to the output scale; wrong shape and wrong dtype raise InputShapeError.
    """
    eng = maker()
    assert isinstance(eng, Engine), f"{eng!r} does not satisfy the Engine protocol"
    assert isinstance(eng.metadata, ModelMetadata), "metadata must be a ModelMetadata"
    assert len(eng.input_shape) == 3 and eng.input_shape[0] == 4, f"input_shape {eng.input_shape} is not (4,P,P)"
    assert eng.n_modes == eng.metadata.n_modes and tuple(eng.input_shape) == tuple(eng.metadata.input_shape)
    assert isinstance(eng.provider, str) and eng.provider, "provider must be a non-empty str"
    assert isinstance(eng.precision_executed, str) and eng.precision_executed, "precision_executed must be a str"
    rng = np.random.default_rng(seed)
    a = rng.standard_normal(eng.input_shape).astype(np.float32)
    b = rng.standard_normal(eng.input_shape).astype(np.float32)
    ya = eng.run(a)
    assert ya.dtype == np.float32 and ya.shape == (eng.n_modes,), f"output {ya.dtype} {ya.shape}"
    out = np.full(eng.n_modes, np.nan, np.float32)
    ret = eng.run(a, out=out)
    assert ret is out, "run(x, out) must return out"
    scale = float(np.abs(ya).max()) + 1e-12
    np.testing.assert_allclose(out, ya, atol=atol * scale, err_msg="run(x, out) differs from run(x)")
    np.testing.assert_allclose(eng.run(a[None]), ya, atol=atol * scale, err_msg="(1,4,P,P) differs from (4,P,P)")
    eng.run(b, out=out)
    np.testing.assert_allclose(eng.run(a), ya, atol=atol * scale, err_msg="engine keeps state between frames")
    assert np.all(np.isfinite(eng.run(np.zeros(eng.input_shape, np.float32)))), "zero input gives non-finite"
    if hasattr(eng, "run_batch"):
        yb = eng.run_batch(np.stack([a, b]))
        assert yb.shape == (2, eng.n_modes), f"run_batch shape {yb.shape}"
        np.testing.assert_allclose(yb[0], ya, atol=atol * scale, err_msg="run_batch differs from run")
    for bad in (np.zeros((4, eng.input_shape[1] + 1, eng.input_shape[2]), np.float32),
                np.zeros(eng.input_shape, np.float64)):
        try:
            eng.run(bad)
        except InputShapeError:
            pass
        else:
            raise AssertionError(f"run({bad.dtype} {bad.shape}) did not raise InputShapeError")
