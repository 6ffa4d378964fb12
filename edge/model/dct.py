"""The orthonormal DCT-II basis that TransFusion works in.

A motion window of ``N`` frames is represented by its first ``dct_rows`` (``L``)
coefficients: ``coeffs = basis @ frames`` and ``frames ~= basis.T @ coeffs``.
Because the basis rows are orthonormal, ``basis @ basis.T`` is the identity.
"""

from __future__ import annotations

import math

import torch


def dct_basis(frames: int, dct_rows: int | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Rows ``0..dct_rows-1`` of the orthonormal DCT-II matrix, shape ``[dct_rows, frames]``."""
    dct_rows = frames if dct_rows is None else dct_rows
    if not 0 < dct_rows <= frames:
        raise ValueError(f"dct_rows must be in 1..{frames}, got {dct_rows}")
    k = torch.arange(dct_rows, dtype=torch.float64)[:, None]
    n = torch.arange(frames, dtype=torch.float64)[None, :]
    basis = torch.cos(math.pi * (2 * n + 1) * k / (2 * frames)) * math.sqrt(2.0 / frames)
    basis[0] /= math.sqrt(2.0)
    return basis.to(dtype)


def to_dct(frames: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """``[..., N, D]`` time domain -> ``[..., L, D]`` DCT coefficients."""
    return torch.matmul(basis, frames)


def from_dct(coeffs: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """``[..., L, D]`` DCT coefficients -> ``[..., N, D]`` time domain (low-pass reconstruction)."""
    return torch.matmul(basis.transpose(-1, -2), coeffs)


def pad_observation(observed: torch.Tensor, frames: int) -> torch.Tensor:
    """Pad ``[..., H, D]`` to ``[..., frames, D]`` by repeating the last observed frame (the paper's condition)."""
    h = observed.shape[-2]
    if h > frames:
        raise ValueError(f"observation of {h} frames is longer than the window of {frames}")
    tail = observed[..., -1:, :].expand(*observed.shape[:-2], frames - h, observed.shape[-1])
    return torch.cat([observed, tail], dim=-2)
