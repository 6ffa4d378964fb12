"""Noise schedule, the DDPM training loss, the schedulers (DDIM, DPM-Solver++) and the sampling loop.

The schedulers follow Hugging Face diffusers: ``set_timesteps(steps, start_step)`` picks the steps,
``step(model_output, t, x)`` turns the network's raw output into ``x0``/``eps`` and returns the sample
at the next lower step; they never see the network. :func:`denoise` is the one sampling loop: it
alone calls ``net.embed_observation(...)`` and ``net(x_t, t, condition)``, and applies the paper's
observation guidance. All tensors are in DCT space: ``[..., dct_rows, features]``. Every tensor made
here is made on the device of the data it joins (random draws on the generator's device, then
moved), so the network may live on a GPU.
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
    """``steps`` diffusion steps, evenly spaced, highest first; the schedulers then step to clean data.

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


class Scheduler:
    """Updates of a sample from one diffusion step to the next lower one, from the network's raw output.

    :meth:`set_timesteps` picks ``timesteps`` (highest first) and resets the state; then one :meth:`step` per
    entry, in order, each to :attr:`prev_timestep` (-1 after the last: clean data). One sampling at a time.
    """

    def __init__(self, schedule: NoiseSchedule, prediction: str, spacing: str = "auto"):
        self.schedule, self.prediction = schedule, prediction
        self.spacing = ("leading" if prediction == "eps" else "trailing") if spacing == "auto" else spacing
        self.timesteps: list[int] = []
        self.step_index = 0  # steps taken since set_timesteps

    def set_timesteps(self, steps: int, start_step: int | None = None) -> None:
        """``steps`` steps spaced by ``spacing`` over the whole schedule or, for a warm start, evenly from
        ``start_step`` down."""
        if start_step is None:
            self.timesteps = sampling_steps(self.schedule.steps, steps, self.spacing)
        else:
            self.timesteps = [int(round((start_step + 1) * (1 - i / steps))) - 1 for i in range(steps)]
        self.step_index = 0

    @property
    def prev_timestep(self) -> int:
        """The step the next :meth:`step` goes to; -1 (clean data) from the last."""
        i = self.step_index + 1
        return self.timesteps[i] if i < len(self.timesteps) else -1

    def step(self, model_output: torch.Tensor, t: int, x: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:  # pragma: no cover - abstract
        """The sample at :attr:`prev_timestep` from ``x`` at step ``t`` and the network's output there."""
        raise NotImplementedError


class DDIMScheduler(Scheduler):
    """DDIM (Song et al. 2021) with ``eta`` (0: deterministic; above, noise drawn from ``step``'s generator)."""

    def __init__(self, schedule: NoiseSchedule, prediction: str, spacing: str = "auto", eta: float = 0.0):
        super().__init__(schedule, prediction, spacing)
        self.eta = eta

    def step(self, model_output: torch.Tensor, t: int, x: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        t_prev = self.prev_timestep
        a, a_prev = self.schedule.level(t), self.schedule.level(t_prev)
        x0, eps = split_prediction(model_output, x, a, self.prediction)
        sigma = self.eta * ((1 - a_prev) / (1 - a) * (1 - a / a_prev)).clamp_min(0).sqrt()
        x = a_prev.sqrt() * x0 + (1 - a_prev - sigma**2).clamp_min(0).sqrt() * eps
        if self.eta > 0 and t_prev >= 0:
            x = x + sigma * _random(torch.randn, x.shape, x, generator, dtype=x.dtype)
        self.step_index += 1
        return x


class DPMSolverScheduler(Scheduler):
    """DPM-Solver++(2M) (Lu et al. 2022): a second-order multistep solver of the same ODE as DDIM; the last
    step's ``x0`` estimate and log-SNR step are its state between steps."""

    def set_timesteps(self, steps: int, start_step: int | None = None) -> None:
        super().set_timesteps(steps, start_step)
        self.prev_x0: torch.Tensor | None = None
        self.prev_h: torch.Tensor | None = None

    def step(self, model_output: torch.Tensor, t: int, x: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        t_prev = self.prev_timestep
        a, a_prev = self.schedule.level(t), self.schedule.level(t_prev)
        x0, _ = split_prediction(model_output, x, a, self.prediction)
        if t_prev < 0:
            x = x0
        else:
            lam, lam_prev = _half_log_snr(a), _half_log_snr(a_prev)
            h = lam_prev - lam
            d = x0
            if self.prev_x0 is not None:
                r = self.prev_h / h
                d = (1 + 1 / (2 * r)) * x0 - (1 / (2 * r)) * self.prev_x0
            x = ((1 - a_prev) / (1 - a)).sqrt() * x - a_prev.sqrt() * torch.expm1(-h) * d
            self.prev_x0, self.prev_h = x0, h
        self.step_index += 1
        return x


def _half_log_snr(a: torch.Tensor) -> torch.Tensor:
    return 0.5 * (torch.log(a) - torch.log1p(-a))


SCHEDULERS = {"ddim": DDIMScheduler, "dpmsolver": DPMSolverScheduler}


def make_scheduler(name: str, schedule: NoiseSchedule, prediction: str, eta: float = 0.0,
                   spacing: str = "auto") -> Scheduler:
    """The scheduler ``name`` (a key of :data:`SCHEDULERS`); ``eta`` is DDIM's (DPM-Solver++ has none)."""
    if name not in SCHEDULERS:
        raise ValueError(f"unknown sampler {name!r} (expected one of {sorted(SCHEDULERS)})")
    if name == "ddim":
        return DDIMScheduler(schedule, prediction, spacing, eta=eta)
    return SCHEDULERS[name](schedule, prediction, spacing)


@torch.no_grad()
def denoise(net, scheduler: Scheduler, observed_dct: torch.Tensor, hypotheses: int, steps: int,
            generator: torch.Generator | None = None, init: torch.Tensor | None = None, start_step: int | None = None,
            known: torch.Tensor | None = None, noise: torch.Tensor | None = None, guidance: Guidance | None = None,
            guidance_scale: float = 1.0, temperature: float = 1.0) -> torch.Tensor:
    """``hypotheses`` samples per window of ``observed_dct`` ``[B, L, D]`` -> ``[B, K, L, D]``, in ``steps``
    steps of ``scheduler``.

    ``observed_dct`` is the network's condition, embedded once per window (not per hypothesis);
    ``guidance_scale`` other than 1 is classifier-free guidance (two network calls per step). ``guidance``
    writes ``known`` (default: ``observed_dct``) into the observed frames after every step. The start is
    ``temperature * noise`` (``noise`` ``[B * K, L, D]`` drawn here unless given), or, for a warm start,
    ``init`` ``[B, K, L, D]`` (a previous estimate of the clean sample) noised to ``start_step``.
    """
    b, rows, d = observed_dct.shape
    cond = net.embed_observation(observed_dct).repeat_interleave(hypotheses, dim=0)
    uncond = None
    if guidance_scale != 1.0:
        off = torch.zeros(b, device=observed_dct.device)
        uncond = net.embed_observation(observed_dct, off).repeat_interleave(hypotheses, dim=0)
    obs = (observed_dct if known is None else known).repeat_interleave(hypotheses, dim=0)
    scheduler.set_timesteps(steps, start_step)
    if noise is None:
        noise = _random(torch.randn, (b * hypotheses, rows, d), observed_dct, generator, dtype=observed_dct.dtype)
    if init is None:
        x = temperature * noise
    else:
        x = scheduler.schedule.add_noise(init.reshape(b * hypotheses, rows, d), scheduler.timesteps[0], noise)
    for t in scheduler.timesteps:
        t_batch = torch.full((1,), t, dtype=torch.long, device=x.device)
        out = net(x, t_batch, cond)
        if uncond is not None:
            out = out + (guidance_scale - 1.0) * (out - net(x, t_batch, uncond))
        alpha_bar = scheduler.schedule.level(scheduler.prev_timestep)  # of the step it goes to
        x = scheduler.step(out, t, x, generator)
        if guidance is not None:
            x = guidance.apply(x, obs, alpha_bar, generator)
    return x.view(b, hypotheses, rows, d)
