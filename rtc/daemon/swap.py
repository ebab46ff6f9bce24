"""Engine swap without stopping the loop: load, warm up, check, then hand over at a frame boundary.

Chain: ``rtc ctl swap PATH`` -> control thread (:mod:`rtc.daemon.server`) -> :func:`prepare_swap` (everything slow or
fallible happens here, in the control thread) -> :meth:`rtc.daemon.loop.RtcLoop.hand_over` (one reference assignment)
-> the loop switches between two frames. A refused swap raises :class:`~rtc.errors.SwapError` before the
hand-over, so the running engine is never touched.

Checks, in order: the file loads; input shape, mode count and basis id equal the running engine's; warm-up runs
on a zero input and on the last preprocessed frame give finite outputs of the right shape, the same on
repeated runs; when reference input/outputs are given (a ``.npz`` with ``x`` (N,4,P,P) and ``y`` (N,n_modes),
named in the request or stored in the model metadata's ``extra['reference_io']``), outputs match them within
``atol`` nm.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from engines import EngineError
from rtc.errors import SwapError

__all__ = ["prepare_swap", "check_engine_outputs"]

log = logging.getLogger(__name__)


def check_engine_outputs(engine, x: np.ndarray, y: np.ndarray, atol: float) -> float:
    """Max |engine(x_i) - y_i| over the reference pairs, nm; raises SwapError above ``atol``."""
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    if x.ndim == 3:
        x, y = x[None], y.reshape(1, -1)
    if x.shape[1:] != tuple(engine.input_shape) or y.shape != (x.shape[0], engine.n_modes):
        raise SwapError(f"reference input/outputs have shapes {x.shape} / {y.shape}, the engine needs "
                        f"(N, {', '.join(map(str, engine.input_shape))}) / (N, {engine.n_modes})")
    out = np.empty(engine.n_modes, np.float32)
    worst = 0.0
    for xi, yi in zip(x, y):
        engine.run(np.ascontiguousarray(xi), out=out)
        worst = max(worst, float(np.max(np.abs(out - yi))))
    if not worst <= atol:
        raise SwapError(f"engine outputs differ from the reference outputs by {worst:.4g} nm (> atol {atol:g})")
    return worst


def prepare_swap(loop, path: str | Path, *, reference: str | Path | None = None, atol: float | None = None,
                 warmup: int | None = None):
    """Load and check a new engine for ``loop``; returns (engine, preprocessor or None, report dict).

    Parameters
    ----------
    loop : RtcLoop
        The running loop (only read: shapes, config, last input).
    path : str or Path
        Model file (``.onnx`` or ``.npz``) or export directory.
    reference : str or Path, optional
        ``.npz`` with reference ``x``/``y`` arrays to check against.
    atol : float, optional
        Tolerance of the reference check, nm (default ``engine.swap_atol`` of the config).
    warmup : int, optional
        Warm-up runs (default ``engine.warmup_runs``).

    Raises
    ------
    SwapError
        Any reason to refuse; the message says which check failed.
    """
    from rtc.daemon.config import resolve_path
    from rtc.daemon.loop import build_preprocessor, open_engine

    cfg = loop.cfg
    atol = cfg.engine.swap_atol if atol is None else float(atol)
    warmup = cfg.engine.warmup_runs if warmup is None else int(warmup)
    path = resolve_path(cfg, str(path))
    try:
        engine = open_engine(cfg, path)
    except (EngineError, OSError, ValueError) as exc:
        raise SwapError(f"swap refused: cannot load {path}: {exc}") from None
    running = loop.engine
    if tuple(engine.input_shape) != tuple(running.input_shape) or engine.n_modes != running.n_modes:
        raise SwapError(f"swap refused: {path} takes {tuple(engine.input_shape)} -> {engine.n_modes} modes, the "
                        f"running engine {tuple(running.input_shape)} -> {running.n_modes}")
    old_basis = getattr(running.metadata, "basis_id", "")
    new_basis = getattr(engine.metadata, "basis_id", "")
    if old_basis and new_basis and old_basis != new_basis:
        raise SwapError(f"swap refused: {path} uses basis {new_basis!r}, the loop's M2C is for {old_basis!r}")
    try:
        pre = build_preprocessor(cfg, engine, dict(loop.overrides)) if loop.raw_mode else None
    except (EngineError, ValueError, OSError) as exc:
        raise SwapError(f"swap refused: preprocessing constants of {path} unusable: {exc}") from None
    out = np.empty(engine.n_modes, np.float32)
    first = np.empty(engine.n_modes, np.float32)
    inputs = [np.zeros(engine.input_shape, np.float32), np.ascontiguousarray(loop.x, np.float32).copy()]
    try:
        for k, x in enumerate(inputs):
            engine.run(x, out=first)
            for _ in range(max(1, warmup // len(inputs))):
                engine.run(x, out=out)
            if not np.all(np.isfinite(out)):
                raise SwapError(f"swap refused: {path} outputs NaN or Inf on warm-up input {k}")
            if not np.allclose(out, first, rtol=1e-4, atol=1e-3):
                raise SwapError(f"swap refused: {path} is not deterministic on warm-up input {k}")
    except EngineError as exc:
        raise SwapError(f"swap refused: {path} failed on warm-up: {exc}") from None
    ref = reference or (engine.metadata.extra or {}).get("reference_io")
    worst = None
    if ref:
        ref_path = resolve_path(cfg, str(ref))
        try:
            with np.load(ref_path) as z:
                x_ref, y_ref = z["x"], z["y"]
        except (OSError, KeyError, ValueError) as exc:
            raise SwapError(f"swap refused: reference input/outputs {ref_path} unreadable ({exc}); "
                            "give an .npz with 'x' and 'y'") from None
        worst = check_engine_outputs(engine, x_ref, y_ref, atol)
    report = {"path": str(path), "provider": getattr(engine, "provider", "?"),
              "precision": getattr(engine, "precision_executed", "?"), "basis_id": new_basis,
              "reference_max_err_nm": worst}
    log.info("swap prepared: %s", report)
    return engine, pre, report
