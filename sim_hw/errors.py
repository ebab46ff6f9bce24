"""Exceptions of the simulated bench (sim_hw), named by meaning.

Configuration problems raise :class:`conftree.ConfigError` (naming the dotted key); everything else the
simulator detects at run time derives from :class:`SimError`.
"""

from __future__ import annotations

__all__ = ["SimError", "SimShapeError", "SimStreamError"]


class SimError(Exception):
    """Base class of the simulator's run-time errors."""


class SimShapeError(SimError, ValueError):
    """An array handed to a physics object has the wrong shape or dtype (the message says which is expected)."""


class SimStreamError(SimError):
    """A stream the simulator needs exists with an incompatible shape or type (the message says the fix)."""
