"""Motion windows <-> the network's space: DCT rows, normalisation and the diffusion target, in one place.

Feature frames ``[..., N, D]`` (see :mod:`edge.model.motion`) become normalised DCT rows
``[..., L, D]``. Two targets:

- ``window`` (the paper's): the diffusion runs on the whole window's DCT; the condition is the DCT of
  the observation padded with its last frame.
- ``residual``: the diffusion runs on the window *minus* that padded observation (zero on the observed
  frames; the future's departure from the last observed pose). Standing still is then the origin of
  the space, so every sample continues from the current pose; the condition is unchanged.

Normalisation is per feature in the time domain (``[D]``), per DCT coefficient (``[L, D]``), or
none; the condition has its own.
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from .dct import dct_basis, from_dct, pad_observation, to_dct
from .motion import Normalisation
from .network import ModelConfig

TARGETS = ("window", "residual")


class _Affine:
    def __init__(self, norm: Normalisation, basis: torch.Tensor):
        self.mean = torch.as_tensor(np.asarray(norm.mean, np.float32))
        self.std = torch.as_tensor(np.asarray(norm.std, np.float32))
        self.basis = basis
        self.per_coefficient = self.mean.dim() == 2

    def to(self, device) -> _Affine:
        moved = copy.copy(self)
        moved.mean, moved.std, moved.basis = self.mean.to(device), self.std.to(device), self.basis.to(device)
        return moved

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        if self.per_coefficient:
            return (to_dct(frames, self.basis) - self.mean) / self.std
        return to_dct((frames - self.mean) / self.std, self.basis)

    def decode(self, coeffs: torch.Tensor, basis: torch.Tensor | None = None) -> torch.Tensor:
        """DCT rows -> frames; ``basis`` (columns of ``self.basis``) decodes only those frames."""
        basis = self.basis if basis is None else basis
        if self.per_coefficient:
            return from_dct(coeffs * self.std + self.mean, basis)
        return from_dct(coeffs, basis) * self.std + self.mean

    def replace_frames(self, coeffs: torch.Tensor, known: torch.Tensor, projector: torch.Tensor) -> torch.Tensor:
        """``encode(decode(coeffs) with some frames taken from decode(known))`` without leaving DCT space:
        the rows of the basis are orthonormal, so with ``projector`` = the basis restricted to those frames
        times its transpose (``[L, L]``) it is ``coeffs + projector (known - coeffs)``, in the normalised space
        of either normalisation (per feature: the affine map commutes with the time axis; per coefficient:
        the gap is scaled by ``std`` on the way and back)."""
        if self.per_coefficient:
            return coeffs + torch.matmul(projector, (known - coeffs) * self.std) / self.std
        return coeffs + torch.matmul(projector, known - coeffs)


class MotionCodec:
    def __init__(self, cfg: ModelConfig, norm: Normalisation, target: str = "window",
                 condition_norm: Normalisation | None = None):
        if target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
        self.cfg, self.target = cfg, target
        self.basis = dct_basis(cfg.frames, cfg.dct_rows)
        self._projectors: dict[int, torch.Tensor] = {}  # frames -> projector (replace_observed)
        self.x = _Affine(norm, self.basis)
        self.c = _Affine(condition_norm or norm, self.basis)

    def to(self, device) -> MotionCodec:
        """A copy whose basis and normalisation live on ``device`` (for sampling with the network on a GPU)."""
        moved = copy.copy(self)
        moved.basis, moved.x, moved.c = self.basis.to(device), self.x.to(device), self.c.to(device)
        moved._projectors = {n: m.to(device) for n, m in self._projectors.items()}
        return moved

    # the diffusion space (what guidance replaces in): encode/decode of target frames
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        return self.x.encode(frames)

    def decode(self, coeffs: torch.Tensor) -> torch.Tensor:
        return self.x.decode(coeffs)

    def replace_observed(self, coeffs: torch.Tensor, known: torch.Tensor, frames: int | None = None) -> torch.Tensor:
        """Diffusion samples whose first ``frames`` (default: the observed ones) are those of ``known`` (same
        space, broadcast): what ``encode`` of ``decode(coeffs)`` with those frames replaced by
        ``decode(known)``'s gives, as one ``[L, L]`` product instead of three passes over every frame."""
        frames = self.cfg.observed if frames is None else frames
        projector = self._projectors.get(frames)
        if projector is None:
            part = dct_basis(self.cfg.frames, self.cfg.dct_rows, torch.float64)[:, :frames]
            projector = self._projectors[frames] = (part @ part.T).to(self.basis.dtype).to(self.basis.device)
        return self.x.replace_frames(coeffs, known, projector)

    def reference(self, observed: torch.Tensor) -> torch.Tensor:
        """The observation padded with its last frame: ``[..., N, D]`` (the zero of the residual target)."""
        return pad_observation(observed, self.cfg.frames)

    def encode_window(self, frames: torch.Tensor) -> torch.Tensor:
        """Whole feature windows ``[..., N, D]`` -> the clean diffusion sample ``x0``."""
        if self.target == "residual":
            frames = frames - self.reference(frames[..., : self.cfg.observed, :])
        return self.encode(frames)

    def decode_window(self, coeffs: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
        """Diffusion samples ``[..., K?, L, D]`` -> feature windows, given the observed frames ``[..., H, D]``."""
        frames = self.decode(coeffs)
        if self.target == "residual":
            ref = self.reference(observed)
            frames = frames + (ref.unsqueeze(-3) if frames.dim() > ref.dim() else ref)
        return frames

    def decode_future(self, coeffs: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
        """``decode_window(coeffs, observed)[..., observed:, :]``, decoding only the future frames."""
        frames = self.x.decode(coeffs, self.future_basis)
        if self.target == "residual":  # the padded observation's future part: the last observed frame
            last = observed[..., -1:, :]
            frames = frames + (last.unsqueeze(-3) if frames.dim() > last.dim() else last)
        return frames

    def future_parts(self, coeffs: torch.Tensor, observed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``decode_future`` in two parts, ``from_dct(rows, future_basis) + offset``: ``rows`` (``[..., K, L, D]``,
        linear in the samples, still ``L`` rows) and ``offset`` (``[..., 1, F, D]``, the same for every sample of
        a window: the normalisation's and the target's share). Whatever is linear in the frames (the joints'
        tree, a rotation) can then be applied to ``L`` rows and one offset instead of ``F`` frames per sample."""
        rows = coeffs * self.x.std
        offset = self.decode_future(coeffs.new_zeros(coeffs.shape[:-3] + (1,) + coeffs.shape[-2:]), observed)
        return rows, offset

    @property
    def future_basis(self) -> torch.Tensor:
        """The DCT basis restricted to the future frames: ``[L, F]``."""
        return self.basis[:, self.cfg.observed:]

    def condition(self, observed: torch.Tensor) -> torch.Tensor:
        """The network's condition: DCT rows of the padded observation ``[..., L, D]``."""
        return self.c.encode(self.reference(observed))

    def known(self, observed: torch.Tensor) -> torch.Tensor:
        """What the observation guidance pins the observed frames to, in the diffusion space."""
        if self.target == "residual":
            return self.encode(observed.new_zeros(observed.shape[:-2] + (self.cfg.frames, observed.shape[-1])))
        return self.encode(self.reference(observed))
