"""From observed skeletons to hypotheses: the one code path used by the edge runtime, eval and bench.

``MotionPredictor(checkpoint, sampling).predict(observed [B, H, J, 3], K) -> [B, K, F, J, 3]``
(positions in the frame of the input, metres). Pure torch/numpy, no I/O. Its settings,
:class:`SamplingConfig` and :class:`SamplingOverrides`, live in :mod:`edge.model.sampling`.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from .backend import FasterNetwork, OnnxRuntimeNetwork
from .checkpoint import Checkpoint
from .codec import MotionCodec
from .diffusion import Guidance, NoiseSchedule, denoise, make_scheduler
from .motion import anchor_start, canonicalise, from_features, keep_bone_lengths, retarget, to_features
from .sampling import SamplingConfig, SamplingOverrides  # noqa: F401  (re-exported: the predictor's settings)

log = logging.getLogger(__name__)


class MotionPredictor:
    def __init__(self, ckpt: Checkpoint, sampling: SamplingConfig | None = None, onnx: bytes | None = None,
                 start_backend: str | None = None):
        """``onnx``: the network exported already (:func:`edge.model.backend.export`) for the backends that
        run it; none: exported here when they do. ``start_backend``: with ``backend: auto``, the backend to
        serve on until it is measured (:class:`~edge.model.backend.FasterNetwork`'s ``start``)."""
        self.ckpt = ckpt
        self.cfg = ckpt.model
        self.sampling = sampling or SamplingConfig.for_checkpoint(ckpt)
        if self.sampling.warm_start_step >= self.cfg.diffusion_steps:
            raise ValueError(f"warm_start_step must be below the model's {self.cfg.diffusion_steps} diffusion steps, "
                             f"got {self.sampling.warm_start_step}")
        self.net = Chunked(_prepare(ckpt.build(), self.sampling.precision, self.sampling.backend, onnx,
                                     start_backend))
        self.codec = MotionCodec(self.cfg, ckpt.normalisation, ckpt.target, ckpt.condition_normalisation)
        # canonical proportions: the bones [J - 1] the model sees every window with (None: the person's own)
        self.bone_lengths = None if ckpt.bone_lengths is None else torch.as_tensor(ckpt.bone_lengths)
        self.schedule = NoiseSchedule(self.cfg.diffusion_steps, self.cfg.schedule)
        self.guidance = Guidance(self.codec, self.cfg.observed) if self.sampling.guidance else None
        self.scheduler = make_scheduler(self.sampling.sampler, self.schedule, self.cfg.prediction,
                                        eta=self.sampling.eta, spacing=self.sampling.spacing)

    @property
    def observed(self) -> int:
        return self.cfg.observed

    @property
    def horizon(self) -> int:
        return self.cfg.horizon

    @property
    def rate(self) -> float:
        return self.ckpt.rate

    @property
    def backend_in_use(self) -> str | None:
        """Where the network runs (``auto``: the backend measured faster for the last call's samples, None while
        the first comparison runs)."""
        net = self.net.net
        if isinstance(net, FasterNetwork):
            return net.choice
        return "onnxruntime" if isinstance(net, OnnxRuntimeNetwork) else "torch"

    def _window_features(self, positions: torch.Tensor):
        return to_features(positions, self.cfg.observed, self.ckpt.coordinates)

    @torch.no_grad()
    def predict(self, observed, hypotheses: int, generator: torch.Generator | None = None,
                previous: np.ndarray | None = None, shift=0) -> np.ndarray:
        """``observed`` [B, H, J, 3] -> hypotheses [B, K, F, J, 3] (float32 numpy, the input's frame).

        ``previous`` (the last prediction for the same tracks, [B, K, F, J, 3]) and ``shift`` (frames
        elapsed since it, one per window or one for all) enable the streaming warm start when ``warm_start_step > 0``.
        With canonical proportions the observation (and ``previous``) is retargeted to the checkpoint's bones first
        and the hypotheses are given the person's own (:meth:`_continue_observed`).
        """
        obs = given = torch.as_tensor(np.asarray(observed, np.float32))
        if obs.dim() != 4 or obs.shape[1] != self.cfg.observed or obs.shape[-1] != 3:
            raise ValueError(f"observed must be [B, {self.cfg.observed}, J, 3], got {tuple(obs.shape)}")
        parents = self.ckpt.skeleton.parents
        if self.bone_lengths is not None:
            obs = retarget(obs, self.bone_lengths, parents)
        R = None
        if self.ckpt.heading == "canonical":
            obs, R = canonicalise(obs, self.cfg.observed, self.ckpt.skeleton)
        feats, anchor = self._window_features(obs)
        condition, known = self.codec.condition(feats), self.codec.known(feats)
        init, start = None, None
        if previous is not None and self.sampling.warm_start_step > 0:
            prev = torch.as_tensor(np.asarray(previous, np.float32))
            if self.bone_lengths is not None:
                prev = retarget(prev, self.bone_lengths, parents)
            if R is not None:
                prev = prev @ R.transpose(-1, -2)[:, None, None]
            init, start = self._warm_init(obs, prev, shift), self.sampling.warm_start_step
        coeffs = self.denoise(condition, hypotheses, generator, init=init, start_step=start, known=known)
        future = self._continue_observed(self._positions(coeffs, feats, anchor, R), given)  # the input's frame
        return future.permute(2, 3, 4, 0, 1).contiguous().numpy()  # [J, 3, B, K, F] -> [B, K, F, J, 3]

    def denoise(self, condition: torch.Tensor, hypotheses: int, generator: torch.Generator | None = None,
                init: torch.Tensor | None = None, start_step: int | None = None,
                known: torch.Tensor | None = None) -> torch.Tensor:
        """Samples ``[B, K, L, D]`` for the network's ``condition`` ``[B, L, D]`` with this predictor's sampling
        (:func:`~edge.model.diffusion.denoise`); ``known``, ``init`` and ``start_step`` as there."""
        s = self.sampling
        return denoise(self.net, self.scheduler, condition, hypotheses, s.ddim_steps, generator, init=init,
                       start_step=start_step, known=known, guidance=self.guidance, guidance_scale=s.guidance_scale,
                       temperature=s.temperature)

    def _positions(self, coeffs: torch.Tensor, feats: torch.Tensor, anchor: torch.Tensor, R: torch.Tensor | None):
        """Samples ``[B, K, L, D]`` -> future positions, joint-major ``[J, 3, B, K, F]``, in the input's frame: the
        decoded future's features made positions (``from_features``) and turned back from the canonical heading.
        All of it is linear but for a per-window offset, so it runs on the ``L`` DCT rows of each sample and on
        one offset per window, and only the final time decode touches every frame of every hypothesis. Joint-major
        so that what follows (the start's continuation, the bones) runs over contiguous rows of frames."""
        rows, offset = self.codec.future_parts(coeffs, feats)
        coordinates = self.ckpt.coordinates
        rows = from_features(rows, torch.zeros_like(anchor)[:, None, :], coordinates)  # linear: no anchor
        offset = from_features(offset, anchor[:, None, :], coordinates)  # [B, 1, F, J, 3]
        if R is not None:
            rows, offset = rows @ R[:, None, None], offset @ R[:, None, None]
        b, k, n, j, _ = rows.shape
        rows = rows.permute(3, 4, 0, 1, 2).reshape(j * 3 * b * k, n)  # one small copy, then one 2-D product
        future = torch.mm(rows, self.codec.future_basis).view(j, 3, b, k, -1)  # [J, 3, B, K, F]
        return future.add_(offset.permute(3, 4, 0, 1, 2))

    def _continue_observed(self, future: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
        """No jump at the start (in place), and the person's own bones (a new tensor), on the joint-major
        ``future`` ``[J, 3, B, K, F]`` (``anchor_frames``, ``keep_bones``); ``observed`` ``[B, H, J, 3]``. With
        canonical proportions the person's bones come first, whatever ``keep_bones``: the hypotheses are in the
        checkpoint's proportions, and the start then continues the person's own last pose."""
        canonical = self.bone_lengths is not None
        if canonical:
            future = self._own_bones(future, observed)
        future = anchor_start(future, observed, self.sampling.anchor_frames)
        if self.sampling.keep_bones and not canonical:
            future = self._own_bones(future, observed)
        return future

    def _own_bones(self, future: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
        """``future`` ``[J, 3, B, K, F]`` given each window's median bone lengths over its ``observed`` frames."""
        lengths = np.median(self.ckpt.skeleton.bone_lengths(observed.numpy()), axis=1)  # [B, J - 1]
        lengths = torch.from_numpy(lengths.T[:, :, None, None])  # [J - 1, B, 1, 1]
        return keep_bone_lengths(future, lengths, self.ckpt.skeleton.parents)

    def _warm_init(self, obs: torch.Tensor, prev: torch.Tensor, shift) -> torch.Tensor:
        """Previous hypotheses moved forward by ``shift`` frames (one per window), joined to the new observation."""
        b, k = prev.shape[:2]
        shifts = np.clip(np.broadcast_to(np.asarray(shift, int), (b,)), 0, self.cfg.horizon - 1)
        moved = torch.stack([torch.cat([prev[i, :, s:], prev[i, :, -1:].expand(-1, int(s), -1, -1)], dim=1)
                             for i, s in enumerate(shifts)])
        window = torch.cat([obs[:, None].expand(-1, k, -1, -1, -1), moved], dim=2)  # [B, K, N, J, 3]
        feats, _ = self._window_features(window.reshape(b * k, *window.shape[2:]))
        return self.codec.encode_window(feats).reshape(b, k, self.cfg.dct_rows, self.cfg.features)


def _prepare(net: torch.nn.Module, precision: str, backend: str = "torch",
             onnx: bytes | None = None, start_backend: str | None = None) -> torch.nn.Module:
    if backend in ("onnxruntime", "auto") and precision == "fp32":
        try:
            exported = OnnxRuntimeNetwork(net, torch.get_num_threads(), onnx)
        except Exception as exc:  # not installed, or a session that will not open: auto serves on torch
            if backend == "onnxruntime":
                raise
            missing = isinstance(exc, ImportError)
            log.log(logging.INFO if missing else logging.WARNING, "backend auto: %s, so the network runs on torch",
                    exc if missing else f"ONNX Runtime failed ({type(exc).__name__}: {exc})")
        else:
            if backend == "onnxruntime":
                return exported
            return FasterNetwork({"torch": net, "onnxruntime": exported}, start=start_backend)
    elif backend == "onnxruntime":
        raise ValueError(f"backend onnxruntime runs fp32 only, got precision {precision}")
    # auto at another precision: torch (ONNX Runtime would compute another thing, in fp32)
    if precision == "int8":
        from torch.ao.quantization import quantize_dynamic

        return quantize_dynamic(net, {torch.nn.Linear}, dtype=torch.qint8)
    if precision == "bf16":
        return _Autocast(net)
    return net


class Chunked(torch.nn.Module):
    """The network called on at most ``samples`` samples (hypotheses x windows) at a time, the chunks' outputs
    joined: the samples are independent, so the result is the same, and a CPU's caches hold the activations of
    a chunk (width 128 x 21 tokens: ~1 MB per 100 samples and layer) where those of a whole batch spill
    (``bench/model_call.py``'s "4 tracks per call" and "8 tracks per call" rows time both, with and without
    "one network call"); 100 samples and fewer are one call."""

    SAMPLES = 100

    def __init__(self, net, samples: int = SAMPLES):
        super().__init__()
        self.net, self.samples = net, samples

    def embed_observation(self, *args, **kwargs):
        return self.net.embed_observation(*args, **kwargs)

    def forward(self, x, t, cond):
        n = self.samples
        if len(x) <= n:
            return self.net(x, t, cond)
        return torch.cat([self.net(x[i:i + n], t, cond if len(cond) == 1 else cond[i:i + n])
                          for i in range(0, len(x), n)])


class _Autocast(torch.nn.Module):
    """Run the network under CPU bf16 autocast; outputs back in fp32 for the scheduler's arithmetic."""

    def __init__(self, net: torch.nn.Module):
        super().__init__()
        self.net = net

    def embed_observation(self, *args, **kwargs):
        return self.net.embed_observation(*args, **kwargs)

    def forward(self, x, t, cond):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return self.net(x, t, cond).float()
