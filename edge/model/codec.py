"""Motion windows <-> the network's space: coordinate features, DCT rows, normalisation, in one place.

``encode`` takes feature frames ``[..., N, D]`` (see :mod:`edge.model.motion`) to the normalised DCT
rows ``[..., L, D]`` the diffusion runs in; ``decode`` is its inverse (a low-pass reconstruction).
Normalisation is per feature in the time domain (``mean``/``std`` of shape ``[D]``), per DCT
coefficient (``[L, D]``), or none (identity).
"""

from __future__ import annotations

import numpy as np
import torch

from .dct import dct_basis, from_dct, pad_observation, to_dct
from .motion import Normalisation
from .network import ModelConfig


class MotionCodec:
    def __init__(self, cfg: ModelConfig, norm: Normalisation):
        self.cfg = cfg
        self.basis = dct_basis(cfg.frames, cfg.dct_rows)
        self.mean = torch.as_tensor(np.asarray(norm.mean, np.float32))
        self.std = torch.as_tensor(np.asarray(norm.std, np.float32))
        self.per_coefficient = self.mean.dim() == 2

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Feature frames ``[..., N, D]`` (N = observed + horizon) -> normalised DCT rows ``[..., L, D]``."""
        if self.per_coefficient:
            return (to_dct(frames, self.basis) - self.mean) / self.std
        return to_dct((frames - self.mean) / self.std, self.basis)

    def decode(self, coeffs: torch.Tensor) -> torch.Tensor:
        """Normalised DCT rows -> feature frames ``[..., N, D]``."""
        if self.per_coefficient:
            return from_dct(coeffs * self.std + self.mean, self.basis)
        return from_dct(coeffs, self.basis) * self.std + self.mean

    def encode_observation(self, observed: torch.Tensor) -> torch.Tensor:
        """Observed feature frames ``[..., H, D]``, padded with the last one (the paper's condition)."""
        return self.encode(pad_observation(observed, self.cfg.frames))
