"""Engine swap without stopping the loop: load, warm up, check, then hand over at a frame boundary.

Chain: ``rtc ctl swap PATH`` -> control server (:mod:`rtc.daemon.server`, in a worker thread) ->
:func:`prepare_swap` (everything slow or fallible happens here, never in the loop thread) ->
:meth:`rtc.daemon.loop.RtcLoop.hand_over` (one reference assignment) -> the loop switches between two frames. A
refused swap raises :class:`~rtc.errors.SwapError` before the hand-over, so the running engine is never touched.

The checks are those of every model the loop runs (startup and fallback too): :func:`rtc.daemon.model_check.
check_model` (shape, mode count, basis, sensor, warm-up on a zero and on the live frame, reference outputs stored
in the file or given in the request, within ``atol`` nm plus the file's relative tolerance).
"""

from __future__ import annotations

import logging
from pathlib import Path

from engines import EngineError
from rtc.daemon.model_check import ModelCheckError, check_model
from rtc.errors import SwapError

__all__ = ["prepare_swap"]

log = logging.getLogger(__name__)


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
        ``.npz`` with reference ``x``/``y`` arrays to check against instead of those stored in the model file.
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
    from rtc.daemon.modelio import open_engine

    cfg = loop.cfg
    atol = cfg.engine.swap_atol if atol is None else float(atol)
    warmup = cfg.engine.warmup_runs if warmup is None else int(warmup)
    path = resolve_path(cfg, str(path))
    try:
        engine = open_engine(cfg, path)
    except (EngineError, OSError, ValueError) as exc:
        raise SwapError(f"swap refused: cannot load {path}: {exc}") from None
    try:
        pre = loop.preprocessor_for(engine)
    except (EngineError, ValueError, OSError) as exc:
        raise SwapError(f"swap refused: preprocessing constants of {path} unusable: {exc}") from None
    try:
        report = check_model(engine, loop.model_spec, label=str(path), atol=atol, warmup=warmup,
                             live_x=loop.last_input(),
                             reference=resolve_path(cfg, str(reference)) if reference else None)
    except ModelCheckError as exc:
        raise SwapError(f"swap refused: {exc}") from None
    log.info("swap prepared: %s", report)
    return engine, pre, report
