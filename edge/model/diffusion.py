"""Noise schedule, the DDPM training loss, and samplers (DDIM with observation guidance, DPM-Solver++).

Everything here takes the network as an argument and only calls ``net.embed_observation(...)``
and ``net(x_t, t, condition)``; the samplers know nothing else about it. All tensors are in DCT
space: ``[..., dct_rows, features]``. Every tensor made here is made on the device of the data it
joins (random draws on the generator's device, then moved), so the network may live on a GPU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import torch
import torch.nn.functional as F


class NoiseSchedule:
    """Cumulative signal level ``alpha_bar[t]`` for ``t = 0..steps-1`` (``alpha_bar[-1] := 1``)."""

    def __init__(self, steps: int = 1000, kind: str = "cosine"):
        if kind == "cosine":  # Nichol & Dhariwal 2021, s = 0.008, betas clipped at 0.999
            s = 0.008
            f = torch.cos((torch.arange(steps + 1, dtype=torch.float64) / steps + s) / (1 + s) * math.pi / 2) ** 2
            betas = torch.clamp(1 - f[1:] / f[:-1], max=0.999)
        elif kind == "linear":  # Ho et al. 2020, rescaled to ``steps``
            scale = 1000 / steps
            betas = torch.linspace(scale * 1e-4, scale * 0.02, steps, dtype=torch.float64)
        else:
            raise ValueError(f"unknown noise schedule {kind!r} (expected 'cosine' or 'linear')")
        self.steps, self.kind = steps, kind
        self.betas = betas
        self.alpha_bar = torch.cumprod(1 - betas, dim=0)
        self._padded = torch.cat([self.alpha_bar, torch.ones(1, dtype=torch.float64)])  # [-1]: clean data

    def level(self, t: torch.Tensor | int) -> torch.Tensor:
        """``alpha_bar`` at step(s) ``t`` as float32, on ``t``'s device; ``t = -1`` means clean data (1.0)."""
        t = torch.as_tensor(t)
        return self._padded.to(t.device)[t.long()].float()

    def add_noise(self, x0: torch.Tensor, t: torch.Tensor | int, noise: torch.Tensor) -> torch.Tensor:
        a = _expand(self.level(t), x0)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise


def _expand(a: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return a.reshape(a.shape + (1,) * (like.dim() - a.dim())) if a.dim() else a


def _random(draw, shape, like: torch.Tensor, generator: torch.Generator | None, **kwargs) -> torch.Tensor:
    """``draw`` (``torch.randn``, ``torch.rand``, ...) of ``shape`` on ``generator``'s device (the same numbers
    whatever the data's device), moved to ``like``'s device."""
    device = generator.device if generator is not None else like.device
    return draw(tuple(shape), generator=generator, device=device, **kwargs).to(like.device)


def split_prediction(out: torch.Tensor, x_t: torch.Tensor, alpha_bar: torch.Tensor, prediction: str):
    """Network output -> (x0 estimate, noise estimate) for eps-, x0- or v-prediction."""
    a = _expand(alpha_bar, x_t)
    sa, sb = a.sqrt(), (1 - a).sqrt()
    if prediction == "eps":
        return (x_t - sb * out) / sa, out
    if prediction == "x0":
        return out, (x_t - sa * out) / sb.clamp_min(1e-8)
    if prediction == "v":
        return sa * x_t - sb * out, sb * x_t + sa * out
    raise ValueError(f"unknown prediction target {prediction!r}")


def training_target(x0: torch.Tensor, noise: torch.Tensor, alpha_bar: torch.Tensor, prediction: str) -> torch.Tensor:
    a = _expand(alpha_bar, x0)
    if prediction == "eps":
        return noise
    if prediction == "x0":
        return x0
    if prediction == "v":
        return a.sqrt() * noise - (1 - a).sqrt() * x0
    raise ValueError(f"unknown prediction target {prediction!r}")


def diffusion_loss(net, schedule: NoiseSchedule, x0: torch.Tensor, observed_dct: torch.Tensor,
                   prediction: str = "eps", condition_drop: float = 0.2,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """DDPM training loss: MSE between the network output and the target of ``prediction``."""
    b = x0.shape[0]
    t = _random(partial(torch.randint, 0, schedule.steps), (b,), x0, generator)
    noise = _random(torch.randn, x0.shape, x0, generator, dtype=x0.dtype)
    x_t = schedule.add_noise(x0, t, noise)
    keep = (_random(torch.rand, (b,), x0, generator) >= condition_drop).float()
    out = net(x_t, t, observed_dct=observed_dct, keep=keep)
    return F.mse_loss(out, training_target(x0, noise, schedule.level(t), prediction))


def sampling_steps(total: int, steps: int, spacing: str = "trailing") -> list[int]:
    """``steps`` diffusion steps, evenly spaced, highest first; the samplers then step to clean data.

    ``trailing`` starts at ``total - 1`` (pure noise; what x0- and v-prediction need for few steps).
    ``leading`` is ``range(0, total, total // steps)`` reversed: 990, 980, ..., 0 for 100 steps of 1000.
    The published TransFusion and HumanMAC code (``models/diffusion.py``) uses that grid plus one,
    991, 981, ..., 1, and its last step lands on ``alpha_bar[0]`` rather than on clean data; ``leading``
    keeps its spacing and start (not pure noise) one step lower. With eps-prediction the first x0 estimate
    divides by ``sqrt(alpha_bar)``, about 5e-5 at step 999 of the cosine schedule, so eps models must not
    start there.
    """
    if not 1 <= steps <= total:
        raise ValueError(f"sampling steps must be in 1..{total}, got {steps}")
    if spacing == "leading":
        skip = total // steps
        return list(range(0, skip * steps, skip))[::-1]
    if spacing != "trailing":
        raise ValueError(f"spacing must be 'trailing' or 'leading', got {spacing!r}")
    return [int(round(total - i * total / steps)) - 1 for i in range(steps)]


@dataclass
class Guidance:
    """The paper's noisy-observation guidance (Eq. 11): the observed frames of the sample are replaced by the
    observation noised to the step's level. ``codec`` (:class:`~edge.model.codec.MotionCodec`) does the
    replacing in DCT space (``replace_observed``); ``observed`` is the number of observed frames."""

    codec: object  # edge.model.codec.MotionCodec (anything with encode/decode)
    observed: int  # H

    def apply(self, x: torch.Tensor, observed_dct: torch.Tensor, alpha_bar: torch.Tensor,
              generator: torch.Generator | None) -> torch.Tensor:
        """Replace the observed frames of ``x`` by the observation noised to ``alpha_bar``."""
        if float(alpha_bar) >= 1.0:  # the last step: the observation itself (no noise to draw)
            known = observed_dct
        else:
            noise = _random(torch.randn, x.shape, x, generator, dtype=x.dtype)
            known = alpha_bar.sqrt() * observed_dct + (1 - alpha_bar).sqrt() * noise
        return self.codec.replace_observed(x, known, self.observed)


class Sampler:
    """Shared machinery: condition embedding once per window, classifier-free guidance, warm starts.

    ``sample(net, observed_dct [B, L, D], hypotheses K)`` returns ``[B, K, L, D]``.
    """

    def __init__(self, schedule: NoiseSchedule, prediction: str, steps: int = 100, guidance: Guidance | None = None,
                 guidance_scale: float = 1.0, spacing: str = "auto", temperature: float = 1.0):
        self.schedule, self.prediction, self.steps = schedule, prediction, steps
        self.temperature = temperature  # scale of the initial noise: < 1 trades diversity for typicality
        self.guidance, self.guidance_scale = guidance, guidance_scale
        self.spacing = ("leading" if prediction == "eps" else "trailing") if spacing == "auto" else spacing

    def timesteps(self, start_step: int | None = None) -> list[int]:
        if start_step is None:
            return sampling_steps(self.schedule.steps, self.steps, self.spacing)
        # warm start: ``steps`` evenly spaced steps from ``start_step`` down
        return [int(round((start_step + 1) * (1 - i / self.steps))) - 1 for i in range(self.steps)]

    def denoise(self, net, x: torch.Tensor, t: int, cond: torch.Tensor, uncond: torch.Tensor | None):
        """(x0, eps) estimates at step ``t``; ``cond``/``uncond`` already expanded to ``x``'s batch."""
        t_batch = torch.full((1,), t, dtype=torch.long, device=x.device)
        out = net(x, t_batch, cond)
        if uncond is not None:
            out = out + (self.guidance_scale - 1.0) * (out - net(x, t_batch, uncond))
        return split_prediction(out, x, self.schedule.level(t), self.prediction)

    @torch.no_grad()
    def sample(self, net, observed_dct: torch.Tensor, hypotheses: int, generator: torch.Generator | None = None,
               init: torch.Tensor | None = None, start_step: int | None = None,
               known: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """``observed_dct`` is the network's condition; ``known`` (default: the same) is what the observation
        guidance writes into the observed frames. The start is ``temperature * noise`` (``noise`` drawn here
        unless given, ``[B * K, L, D]``), or, for a warm start, ``init`` ``[B, K, L, D]`` noised to ``start_step``."""
        b, rows, d = observed_dct.shape
        cond_row = net.embed_observation(observed_dct)  # [B, W]: once per window, not per hypothesis
        cond = cond_row.repeat_interleave(hypotheses, dim=0)
        uncond = None
        if self.guidance_scale != 1.0:
            off = torch.zeros(b, device=observed_dct.device)
            uncond = net.embed_observation(observed_dct, off).repeat_interleave(hypotheses, dim=0)
        obs = (observed_dct if known is None else known).repeat_interleave(hypotheses, dim=0)
        steps = self.timesteps(start_step)
        if noise is None:
            noise = _random(torch.randn, (b * hypotheses, rows, d), observed_dct, generator, dtype=observed_dct.dtype)
        if init is None:
            x = self.temperature * noise
        else:  # warm start: a previous estimate of the clean sample, noised to the first step
            x = self.schedule.add_noise(init.reshape(b * hypotheses, rows, d), steps[0], noise)
        x = self.run(net, x, steps, cond, uncond, obs, generator)
        return x.view(b, hypotheses, rows, d)

    def run(self, net, x, steps, cond, uncond, obs, generator):  # pragma: no cover - abstract
        raise NotImplementedError


class DDIMSampler(Sampler):
    """DDIM (Song et al. 2021) with ``eta`` (0: deterministic) and the paper's observation guidance."""

    def __init__(self, *args, eta: float = 0.0, **kwargs):
        super().__init__(*args, **kwargs)
        self.eta = eta

    def run(self, net, x, steps, cond, uncond, obs, generator):
        for i, t in enumerate(steps):
            t_prev = steps[i + 1] if i + 1 < len(steps) else -1
            a, a_prev = self.schedule.level(t), self.schedule.level(t_prev)
            x0, eps = self.denoise(net, x, t, cond, uncond)
            sigma = self.eta * ((1 - a_prev) / (1 - a) * (1 - a / a_prev)).clamp_min(0).sqrt()
            x = a_prev.sqrt() * x0 + (1 - a_prev - sigma**2).clamp_min(0).sqrt() * eps
            if self.eta > 0 and t_prev >= 0:
                x = x + sigma * _random(torch.randn, x.shape, x, generator, dtype=x.dtype)
            if self.guidance is not None:
                x = self.guidance.apply(x, obs, a_prev, generator)
        return x


class DPMSolverSampler(Sampler):
    """DPM-Solver++(2M) (Lu et al. 2022): a second-order multistep solver of the same ODE as DDIM."""

    def run(self, net, x, steps, cond, uncond, obs, generator):
        prev_x0, prev_h = None, None
        for i, t in enumerate(steps):
            t_prev = steps[i + 1] if i + 1 < len(steps) else -1
            a, a_prev = self.schedule.level(t), self.schedule.level(t_prev)
            x0, _ = self.denoise(net, x, t, cond, uncond)
            if t_prev < 0:
                x = x0
            else:
                lam, lam_prev = _half_log_snr(a), _half_log_snr(a_prev)
                h = lam_prev - lam
                d = x0
                if prev_x0 is not None:
                    r = prev_h / h
                    d = (1 + 1 / (2 * r)) * x0 - (1 / (2 * r)) * prev_x0
                x = ((1 - a_prev) / (1 - a)).sqrt() * x - a_prev.sqrt() * torch.expm1(-h) * d
                prev_x0, prev_h = x0, h
            if self.guidance is not None:
                x = self.guidance.apply(x, obs, a_prev, generator)
        return x


def _half_log_snr(a: torch.Tensor) -> torch.Tensor:
    return 0.5 * (torch.log(a) - torch.log1p(-a))


SAMPLERS = {"ddim": DDIMSampler, "dpmsolver": DPMSolverSampler}


def make_sampler(name: str, schedule: NoiseSchedule, prediction: str, steps: int, guidance: Guidance | None,
                 guidance_scale: float = 1.0, eta: float = 0.0, spacing: str = "auto",
                 temperature: float = 1.0) -> Sampler:
    if name not in SAMPLERS:
        raise ValueError(f"unknown sampler {name!r} (expected one of {sorted(SAMPLERS)})")
    if name == "ddim":
        return DDIMSampler(schedule, prediction, steps, guidance, guidance_scale, spacing, temperature, eta=eta)
    return SAMPLERS[name](schedule, prediction, steps, guidance, guidance_scale, spacing, temperature)
