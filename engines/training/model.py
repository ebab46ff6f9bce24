"""The CNN reconstructor (torch): a linear path initialised from the least-squares reconstructor plus a U-Net.

Where it sits: training side only (``engines/training``); exported to ONNX by :mod:`engines.training.export`
and run by :class:`engines.OnnxEngine`. Output, for a preprocessed frame x (4, P, P)::

    y_hat = L x + s * (f(x) - f(0))          [nm rms per orthonormal mode]

- ``L`` (:class:`LinearPath`): gather the valid pixels, then either the full reconstructor R (n_modes x n_valid)
  or a rank-r factorisation U V of it. ``L == R`` (or ``U V``) exactly at initialisation.
- ``f`` (:class:`UNetResidual`): encoder P -> P/2 -> ... -> P/2^k (stride-2 convs), decoder back up with skip
  connections to the head level, 1x1 conv, flatten, dense to n_modes. The dense head is zero-initialised, so at
  initialisation f == 0 and the network *is* the linear reconstructor (pwfs-and-cnn.md §1.3, §7.1).
- ``f(0)`` is subtracted so a flat wavefront gives exactly ``L 0 = 0`` and tiny aberrations stay on the linear
  path (the relative loss weights 1 nm samples like 500 nm ones; a constant offset would ruin the 1 nm ones).
  During training f(0) is recomputed every step; :meth:`CnnReconstructor.freeze_anchor` stores it as a constant
  for export.
- ``s`` (``residual_scale_nm``) brings the residual head's O(1) outputs to nm.

Why low rank: a dense 4x64x64 -> 1563 layer is D^4 (25.6 M MACs, 3.9 ms in ORT on 2 shared cores here); valid
pixels only still cost 2.5 ms; rank 256 costs 0.35 ms. :func:`low_rank_factors` picks the rank-r subspace that
keeps the most *output* energy on sample frames (reduced-rank regression), not the largest singular values of R:
those are R's noise-amplifying, least-sensed directions, the ones worth least.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from engines.preprocess import input_valid_mask

__all__ = ["CnnReconstructor", "LinearPath", "UNetResidual", "low_rank_factors"]


def low_rank_factors(R: np.ndarray, rank: int, x_samples: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Factor R (n_modes x n_valid) as U (n_modes x r) @ V (r x n_valid).

    Parameters
    ----------
    R : (n_modes, n_valid) array
        Least-squares reconstructor, nm per unit preprocessed pixel.
    rank : int
        r.
    x_samples : (N, n_valid) array, optional
        Valid-pixel inputs representative of use (training frames). When given, U spans the top-r principal
        directions of the per-sample-normalised outputs R x / ||R x|| (what the relative loss measures), and
        V = U^T R. Without samples, the plain truncated SVD of R.

    Returns
    -------
    U, V : float32 arrays
    rel_error : float
        Mean over samples of ||(R - U V) x|| / ||R x|| (or ||R - U V||_F / ||R||_F without samples).
    """
    R = np.asarray(R, np.float64)
    r = int(min(rank, *R.shape))
    if x_samples is None:
        u, s, vt = np.linalg.svd(R, full_matrices=False)
        U, V = u[:, :r] * s[:r], vt[:r]
        err = float(np.linalg.norm(R - U @ V) / np.linalg.norm(R))
    else:
        Y = np.asarray(x_samples, np.float64) @ R.T
        Yn = Y / (np.linalg.norm(Y, axis=1, keepdims=True) + 1e-30)
        _, _, vt = np.linalg.svd(Yn, full_matrices=False)
        U = vt[:r].T
        V = U.T @ R
        resid = Y - (Y @ U) @ U.T
        err = float(np.mean(np.linalg.norm(resid, axis=1) / (np.linalg.norm(Y, axis=1) + 1e-30)))
    return U.astype(np.float32), V.astype(np.float32), err


class LinearPath(nn.Module):
    """x (B, 4, P, P) -> gather valid pixels -> R x (or U (V x)), no bias.

    Parameters
    ----------
    R : (n_modes, n_valid) array
    valid_mask : (4, P, P) bool
        Pixels the columns of R refer to (C order).
    rank : int, optional
        Factor R to this rank (see :func:`low_rank_factors`); None keeps R exactly.
    x_samples : (N, 4, P, P) array, optional
        Frames for the output-energy criterion of the factorisation.
    factors : (U, V), optional
        Use these instead of factorising R (checkpoint restore; the state dict overwrites them anyway).
    """

    def __init__(self, R: np.ndarray, valid_mask: np.ndarray, rank: int | None = None,
                 x_samples: np.ndarray | None = None, factors: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        super().__init__()
        idx = np.flatnonzero(np.asarray(valid_mask, bool).ravel())
        if R.shape[1] != idx.size:
            raise ValueError(f"R has {R.shape[1]} columns but valid_mask has {idx.size} pixels")
        self.register_buffer("index", torch.as_tensor(idx, dtype=torch.long))
        self.gather = idx.size != np.asarray(valid_mask).size
        self.truncation_error = 0.0
        if rank is None or rank >= min(R.shape):
            self.v = nn.Linear(idx.size, R.shape[0], bias=False)
            self.v.weight.data = torch.as_tensor(np.asarray(R, np.float32)).clone()
            self.u = None
        else:
            if factors is not None:
                U, V = (np.asarray(f, np.float32) for f in factors)
            else:
                xs = None if x_samples is None else np.asarray(x_samples).reshape(len(x_samples), -1)[:, idx]
                U, V, self.truncation_error = low_rank_factors(R, rank, xs)
            self.v = nn.Linear(idx.size, rank, bias=False)
            self.u = nn.Linear(rank, R.shape[0], bias=False)
            self.v.weight.data = torch.as_tensor(V).clone()
            self.u.weight.data = torch.as_tensor(U).clone()

    def matrix(self) -> np.ndarray:
        """The effective (n_modes, n_valid) matrix, float64."""
        v = self.v.weight.detach().double().numpy()
        return v if self.u is None else self.u.weight.detach().double().numpy() @ v

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = x.flatten(1)
        if self.gather:
            z = z.index_select(1, self.index)
        z = self.v(z)
        return z if self.u is None else self.u(z)


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1), nn.ReLU(inplace=True))


class UNetResidual(nn.Module):
    """The nonlinear path f: U-Net encoder/decoder with skips, then a zero-initialised dense head.

    Parameters
    ----------
    input_shape : (4, P, P)
        P divisible by 2^(len(widths)-1).
    n_modes : int
    widths : sequence of int
        Channels per level, level 0 at full resolution; len(widths)-1 stride-2 downsamplings.
    head_level : int
        Decoder stops at this level (0 = full resolution); the head sees (P/2^head_level)^2 pixels.
    head_channels : int
        Channels of the 1x1 conv before the dense head.
    """

    def __init__(self, input_shape: tuple[int, int, int], n_modes: int, widths=(8, 16, 32, 64),
                 head_level: int = 2, head_channels: int = 4) -> None:
        super().__init__()
        c_in, p, _ = input_shape
        depth = len(widths) - 1
        if p % (2 ** depth):
            raise ValueError(f"P={p} must be divisible by 2^{depth} for {depth} downsamplings")
        if not 0 <= head_level <= depth:
            raise ValueError(f"head_level must be in [0, {depth}], got {head_level}")
        self.stem = nn.Sequential(_conv(c_in, widths[0]), _conv(widths[0], widths[0]))
        self.down = nn.ModuleList(nn.Sequential(_conv(widths[i], widths[i + 1], 2), _conv(widths[i + 1], widths[i + 1]))
                                  for i in range(depth))
        self.head_level = head_level
        self.up = nn.ModuleList()
        self.merge = nn.ModuleList()
        for i in range(depth, head_level, -1):  # level i -> i-1
            self.up.append(nn.ConvTranspose2d(widths[i], widths[i - 1], 2, stride=2))
            self.merge.append(_conv(2 * widths[i - 1], widths[i - 1]))
        self.squeeze = nn.Sequential(nn.Conv2d(widths[head_level], head_channels, 1), nn.ReLU(inplace=True))
        side = p // (2 ** head_level)
        self.head = nn.Linear(head_channels * side * side, n_modes)
        nn.init.zeros_(self.head.weight)  # f == 0 at initialisation: the network starts as the linear path
        nn.init.zeros_(self.head.bias)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The flattened input of the dense head, (B, head_channels * side**2): everything but the head."""
        skips = [self.stem(x)]
        for block in self.down:
            skips.append(block(skips[-1]))
        z = skips.pop()
        for up, merge in zip(self.up, self.merge, strict=True):
            z = merge(torch.cat([up(z), skips.pop()], dim=1))
        return self.squeeze(z).flatten(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


class CnnReconstructor(nn.Module):
    """y_hat = L x + residual_scale_nm * (f(x) - f(0)); see the module docstring.

    Parameters
    ----------
    input_shape : (4, P, P)
    R : (n_modes, n_valid) array or None
        Least-squares reconstructor for the linear path, nm per unit preprocessed pixel (None: zeros of
        shape (n_modes, n_valid), for :meth:`from_config`).
    valid_mask : (4, P, P) bool, optional
        Columns of R; default every pixel inside the 2-px border.
    rank : int, optional
        Low-rank linear path (None: exact R).
    x_samples : (N, 4, P, P) array, optional
        Frames for the low-rank criterion.
    widths, head_level, head_channels
        U-Net shape (see :class:`UNetResidual`).
    residual_scale_nm : float
        nm per unit of the residual head's output.
    n_modes : int, optional
        Only when R is None.
    """

    def __init__(self, input_shape: tuple[int, int, int], R: np.ndarray, valid_mask: np.ndarray | None = None, *,
                 rank: int | None = None, x_samples: np.ndarray | None = None, widths=(8, 16, 32, 64),
                 head_level: int = 2, head_channels: int = 4, residual_scale_nm: float = 10.0,
                 n_modes: int | None = None) -> None:
        super().__init__()
        self.input_shape = tuple(int(s) for s in input_shape)
        if valid_mask is None:
            valid_mask = input_valid_mask(self.input_shape)
        self.n_modes = int(R.shape[0] if R is not None else n_modes)
        n_modes = self.n_modes
        factors = None
        if R is None:  # shapes only (from_config): weights come from a state dict
            n_valid = int(np.count_nonzero(valid_mask))
            R = np.zeros((n_modes, n_valid), np.float32)
            factors = None if rank is None else (np.zeros((n_modes, rank)), np.zeros((rank, n_valid)))
        self.linear = LinearPath(R, valid_mask, rank, x_samples, factors)
        self.residual = UNetResidual(self.input_shape, self.n_modes, widths, head_level, head_channels)
        self.residual_scale_nm = float(residual_scale_nm)
        self.register_buffer("anchor", torch.zeros(1, self.n_modes))
        self.anchor_frozen = False
        self.valid_mask = np.asarray(valid_mask, bool)
        self.config = {"input_shape": list(self.input_shape), "n_modes": self.n_modes, "rank": rank,
                       "widths": list(widths), "head_level": head_level, "head_channels": head_channels,
                       "residual_scale_nm": self.residual_scale_nm}

    @classmethod
    def from_config(cls, config: dict, valid_mask: np.ndarray) -> CnnReconstructor:
        """Empty model of the shape described by ``self.config`` (then ``load_state_dict``)."""
        c = dict(config)
        return cls(tuple(c.pop("input_shape")), None, valid_mask, n_modes=c.pop("n_modes"), **c)

    def freeze_anchor(self) -> None:
        """Store f(0) as a constant (for export / inference); training code calls :meth:`unfreeze_anchor`."""
        with torch.no_grad():
            self.anchor.copy_(self.residual(torch.zeros(1, *self.input_shape)))
        self.anchor_frozen = True

    def unfreeze_anchor(self) -> None:
        """Recompute f(0) at every forward again (training)."""
        self.anchor_frozen = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.anchor_frozen:
            res = self.residual(x) - self.anchor
        else:
            both = self.residual(torch.cat([x, x.new_zeros(1, *self.input_shape)]))
            res = both[:-1] - both[-1:]
        return self.linear(x) + self.residual_scale_nm * res
