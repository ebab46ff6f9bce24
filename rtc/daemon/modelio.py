"""Loading a model the way a loop config says: the engine (provider, precision, threads) and its preprocessor.

Chain: :class:`rtc.daemon.loop.RtcLoop` (startup engine, fallback), :func:`rtc.daemon.swap.prepare_swap` and
:meth:`rtc.daemon.loop_api.LoopApi.set_param` (a preprocessing parameter) -> :func:`open_engine` /
:func:`build_preprocessor` -> :func:`engines.load_engine` / :class:`engines.Preprocessor`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from engines import Preprocessor, load_engine
from rtc.daemon.config import LoopConfig, resolve_path
from rtc.errors import DaemonConfigError

__all__ = ["open_engine", "build_preprocessor"]


def open_engine(cfg: LoopConfig, path: str | Path):
    """Load the engine file ``path`` with the config's provider, precision and thread count."""
    e = cfg.engine
    options = {"threads": e.threads or None, "warmup": e.warmup_runs}
    return load_engine(resolve_path(cfg, str(path)), provider=e.provider, precision=e.precision, **options)


def build_preprocessor(cfg: LoopConfig, engine, overrides: dict) -> Preprocessor:
    """Preprocessor from the engine metadata, with config and run-time overrides (dark, reference, norm).

    Raises
    ------
    DaemonConfigError
        The engine carries no preprocessing constants and the config gives no reference.
    """
    prm = engine.metadata.preprocess
    changes = {}
    for key in ("dark", "reference"):
        path = getattr(cfg.preprocess, key)
        if key in overrides:
            changes[key] = overrides[key]
        elif path:
            try:
                changes[key] = np.load(resolve_path(cfg, path)).astype(np.float32)
            except (OSError, ValueError) as exc:
                raise DaemonConfigError(f"preprocess.{key}: cannot read {path!r} ({exc}); give a .npy of the "
                                        "raw frame shape") from None
    if "image_norm" in overrides:
        changes["image_norm"] = overrides["image_norm"]
    elif cfg.preprocess.image_norm is not None:
        changes["image_norm"] = cfg.preprocess.image_norm
    if cfg.safety.flux_min > 0 or "flux_min" in overrides:
        floor = overrides.get("flux_min", cfg.safety.flux_min)
        changes["min_flux"] = max(prm.min_flux if prm is not None else 0.0, floor)
    if prm is None:
        raise DaemonConfigError(f"engine {cfg.engine.path!r} has no preprocessing constants in its metadata; "
                                "set input.kind = 'preprocessed' or re-export the model with them")
    return Preprocessor(prm.replace(**changes) if changes else prm)
