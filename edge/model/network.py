"""The TransFusion noise-prediction network (Tian, Zheng, Liang, IEEE RA-L 2024), in one file.

Tokens: one *condition token* (diffusion-step embedding + projection of the observation's DCT)
followed by the ``dct_rows`` noisy DCT rows of the motion window, each embedded by a linear layer,
plus a learned positional embedding. ``depth`` SE-Transformer blocks (squeeze-and-excitation
across the token axis, pre-norm self-attention, pre-norm feed-forward, each residual) with *long
skip connections* from block ``i`` of the first half to its mirror in the second half (concat +
linear). A zero-initialised output projection maps the motion tokens back to ``features`` (no norm before it,
so the output keeps the scale of the residual stream, which an x0 target in DCT space needs).

What the output means (noise, clean sample or velocity) is decided by ``ModelConfig.prediction``
and interpreted by the samplers in :mod:`edge.model.diffusion`; this module knows nothing of it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from .validate import require

PREDICTIONS = ("eps", "x0", "v")
SCHEDULES = ("cosine", "linear")


@dataclass(frozen=True)
class ModelHyperparameters:
    """What a configuration chooses about the network, checked here once; the trainer's ``model:`` section
    extends it. :class:`ModelConfig` adds ``features``, which the data decides."""

    observed: int = 25  # H: observed frames
    horizon: int = 100  # F: predicted frames
    dct_rows: int = 20  # L: DCT coefficients kept per feature
    width: int = 512
    heads: int = 8
    depth: int = 9
    ff_width: int = 1024
    dropout: float = 0.2
    se_reduction: int = 4
    prediction: Literal["eps", "x0", "v"] = "eps"
    condition_rows: bool = False  # also add each observation DCT row's embedding to its motion token
    diffusion_steps: int = 1000
    schedule: Literal["cosine", "linear"] = "cosine"

    def __post_init__(self) -> None:
        for name in ("observed", "horizon", "dct_rows", "width", "heads", "depth", "ff_width", "se_reduction",
                     "diffusion_steps"):
            _require_positive_int(self, name)
        require(self.dct_rows <= self.frames, "dct_rows",
                f"dct_rows ({self.dct_rows}) cannot exceed observed + horizon ({self.frames})")
        require(self.width % self.heads == 0, "width",
                f"width ({self.width}) must be divisible by heads ({self.heads})")
        require(0.0 <= self.dropout < 1.0, "dropout", f"dropout must be in [0, 1), got {self.dropout!r}")
        require(self.prediction in PREDICTIONS, "prediction",
                f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
        require(self.schedule in SCHEDULES, "schedule", f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")

    @property
    def frames(self) -> int:
        return self.observed + self.horizon


@dataclass(frozen=True)
class ModelConfig(ModelHyperparameters):
    features: int = 48  # D: 3 x modelled joints (3 x (joints - 1) root-relative)

    def __post_init__(self) -> None:
        super().__post_init__()
        _require_positive_int(self, "features")

    @classmethod
    def of(cls, hyperparameters: ModelHyperparameters, features: int) -> ModelConfig:
        """The network of ``hyperparameters`` (or a section that extends them) for ``features`` features."""
        return cls(**{f.name: getattr(hyperparameters, f.name) for f in fields(ModelHyperparameters)},
                   features=features)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> ModelConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown model configuration keys: {unknown}")
        return cls(**values)


def _require_positive_int(cfg, name: str) -> None:
    value = getattr(cfg, name)
    require(isinstance(value, int) and not isinstance(value, bool) and value > 0, name,
            f"{name} must be a positive integer, got {value!r}")


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of diffusion steps ``t`` ([B] or scalar) -> ``[B, dim]``, on ``t``'s device."""
    t = torch.as_tensor(t, dtype=torch.float32).reshape(-1)
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t[:, None] * freqs[None, :]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


class SEBlock(nn.Module):
    """Squeeze-and-excitation across the token axis: one gate per token from its mean activation."""

    def __init__(self, tokens: int, reduction: int):
        super().__init__()
        hidden = max(tokens // reduction, 4)
        self.excite = nn.Sequential(nn.Linear(tokens, hidden), nn.ReLU(), nn.Linear(hidden, tokens), nn.Sigmoid())

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: [B, T, W]
        return x * self.excite(x.mean(dim=-1)).unsqueeze(-1)


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, dropout: float = 0.0) -> torch.Tensor:
    """Softmax attention ``[B, heads, T, d]`` written out for the block's few tokens (21): at that length
    torch's fused CPU kernel costs more than these two batched products (``python -m bench.model_call`` times
    the call). The softmax runs in fp32 whatever the inputs' precision (as the fused kernel does under bf16
    autocast)."""
    weights = torch.softmax((q * q.shape[-1] ** -0.5) @ k.transpose(-1, -2), dim=-1, dtype=torch.float32).to(v.dtype)
    return F.dropout(weights, dropout) @ v if dropout else weights @ v


class SETransformerBlock(nn.Module):
    def __init__(self, cfg: ModelConfig, tokens: int):
        super().__init__()
        self.se = SEBlock(tokens, cfg.se_reduction)
        self.norm_attn = nn.LayerNorm(cfg.width)
        self.qkv = nn.Linear(cfg.width, 3 * cfg.width)
        self.attn_out = nn.Linear(cfg.width, cfg.width)
        self.norm_ff = nn.LayerNorm(cfg.width)
        self.ff = nn.Sequential(nn.Linear(cfg.width, cfg.ff_width), nn.GELU(), nn.Dropout(cfg.dropout),
                                nn.Linear(cfg.ff_width, cfg.width))
        nn.init.zeros_(self.ff[-1].weight)  # each block starts as the identity on the residual stream
        nn.init.zeros_(self.ff[-1].bias)
        self.drop = nn.Dropout(cfg.dropout)
        self.heads, self.dropout = cfg.heads, cfg.dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, w = x.shape
        x = x + self.se(x)
        q, k, v = self.qkv(self.norm_attn(x)).view(b, t, 3, self.heads, w // self.heads).permute(2, 0, 3, 1, 4)
        attn = attention(q, k, v, self.dropout if self.training else 0.0)
        x = x + self.drop(self.attn_out(attn.transpose(1, 2).reshape(b, t, w)))
        return x + self.drop(self.ff(self.norm_ff(x)))


class TransFusion(nn.Module):
    """``net(x_t, t, condition) -> [B, dct_rows, features]``; ``condition`` from :meth:`embed_observation`."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        tokens = cfg.dct_rows + 1  # condition token + motion tokens
        self.time_mlp = nn.Sequential(nn.Linear(cfg.width, cfg.width), nn.SiLU(), nn.Linear(cfg.width, cfg.width))
        self.observation_proj = nn.Linear(cfg.dct_rows * cfg.features, cfg.width)
        self.motion_in = nn.Linear(cfg.features, cfg.width)
        self.observation_rows = nn.Linear(cfg.features, cfg.width) if cfg.condition_rows else None
        self.pos_embedding = nn.Parameter(torch.randn(1, tokens, cfg.width) * 0.02)
        self.blocks = nn.ModuleList(SETransformerBlock(cfg, tokens) for _ in range(cfg.depth))
        self.long_skips = nn.ModuleList(nn.Linear(2 * cfg.width, cfg.width) for _ in range(cfg.depth // 2))
        self.motion_out = nn.Linear(cfg.width, cfg.features)  # no final norm: the output keeps its scale
        nn.init.zeros_(self.motion_out.weight)
        nn.init.zeros_(self.motion_out.bias)

    def embed_observation(self, observed_dct: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
        """DCT of the padded observation ``[B, L, D]`` -> the condition: ``[B, W]`` (the condition token's
        share), or ``[B, 1 + L, W]`` with ``condition_rows`` (token, then one embedding per DCT row).
        ``keep`` (0/1 per sample) drops it (classifier-free guidance). Computed once per window."""
        emb = self.observation_proj(observed_dct.flatten(1))
        if self.observation_rows is not None:
            emb = torch.cat([emb.unsqueeze(1), self.observation_rows(observed_dct)], dim=1)
        return emb if keep is None else emb * keep.to(emb.dtype).view(-1, *([1] * (emb.dim() - 1)))

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, condition: torch.Tensor | None = None, *,
                observed_dct: torch.Tensor | None = None, keep: torch.Tensor | None = None) -> torch.Tensor:
        """``x_t`` [B, L, D] noisy DCT rows; ``t`` [B] or scalar step; ``condition`` [B or 1, W] from
        :meth:`embed_observation` (samplers embed once per window), or ``observed_dct``/``keep`` (training)."""
        if condition is None:
            condition = self.embed_observation(observed_dct, keep)
        motion = self.motion_in(x_t)
        if condition.dim() == 3:  # condition_rows: per-row observation embeddings join the motion tokens
            condition, rows = condition[:, 0], condition[:, 1:]
            motion = motion + rows
        t = torch.as_tensor(t, device=x_t.device)
        cond_token = self.time_mlp(timestep_embedding(t, self.cfg.width).to(x_t.dtype)) + condition
        cond_token = cond_token.expand(x_t.shape[0], -1).unsqueeze(1)
        x = torch.cat([cond_token, motion], dim=1) + self.pos_embedding
        depth, half, skips = self.cfg.depth, self.cfg.depth // 2, []
        for i, block in enumerate(self.blocks):
            if i >= depth - half:  # second half: fuse the mirrored block's output
                x = self.long_skips[i - (depth - half)](torch.cat([x, skips.pop()], dim=-1))
            x = block(x)
            if i < half:
                skips.append(x)
        return self.motion_out(x[:, 1:])
