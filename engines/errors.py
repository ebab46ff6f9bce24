"""Exceptions of the reconstruction engines (``engines/``), named by meaning.

Layout: one base, :class:`EngineError`, and one subclass per failure a caller may want to handle differently.
The daemon catches :class:`LowFluxError` per frame (skip the frame, hold the DM, open the loop after N in a row);
every other error is raised at load time, before the loop starts.
"""

from __future__ import annotations

__all__ = [
    "EngineError",
    "InputShapeError",
    "LowFluxError",
    "MetadataError",
    "ModelFileError",
    "ProviderError",
]


class EngineError(Exception):
    """Base of every error raised by ``engines/``."""


class ModelFileError(EngineError):
    """A model file is missing, unreadable, truncated or not a valid ONNX / ``.npz`` model."""


class MetadataError(EngineError):
    """A model file lacks a required metadata entry, or an entry does not parse / disagrees with the model."""


class InputShapeError(EngineError, ValueError):
    """An array handed to an engine or the preprocessor has the wrong shape or dtype."""


class ProviderError(EngineError):
    """The requested ONNX Runtime execution provider (or precision) is not available on this machine."""


class LowFluxError(EngineError):
    """A WFS frame's flux over the pupil mask is below the threshold (shutter closed, source lost, dark frame).

    The frame is not normalised (dividing by a tiny flux would amplify noise into a huge command); the output
    buffer is left untouched. Attribute ``flux`` holds the measured flux (ADU or photo-electrons).
    """

    def __init__(self, message: str, flux: float) -> None:
        super().__init__(message)
        self.flux = flux
