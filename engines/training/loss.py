"""Relative-RMS loss in phase space (pwfs-and-cnn.md §1.3).

Where it sits: the trainer's objective. With modes orthonormal on the pupil, the L2 norm of a coefficient vector
in nm is the wavefront rms in nm, so ||y_hat - y|| / ||y|| is the residual-to-input rms ratio: a 1 nm and a 500 nm
sample with the same relative error cost the same.
"""

from __future__ import annotations

import torch

__all__ = ["relative_rms_loss"]


def relative_rms_loss(y_hat: torch.Tensor, y: torch.Tensor, eps_nm: float = 1e-3, squared: bool = False) -> torch.Tensor:
    """Mean over the batch of ||y_hat - y||_2 / (||y||_2 + eps_nm).

    Parameters
    ----------
    y_hat, y : (B, n_modes) tensors
        Predicted and true modal coefficients, nm rms per orthonormal mode.
    eps_nm : float
        Guard for y == 0, nm (far below the 0.2 nm smallest training rms).
    squared : bool
        Use the mean of squared ratios instead (smoother near zero, weights bad samples more).

    Returns
    -------
    scalar tensor, dimensionless
    """
    ratio = torch.linalg.vector_norm(y_hat - y, dim=-1) / (torch.linalg.vector_norm(y, dim=-1) + eps_nm)
    return (ratio * ratio).mean() if squared else ratio.mean()
