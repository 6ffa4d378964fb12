"""The stochastic human motion prediction metric suite (DLow / GSPS / TransFusion protocol).

All distances are L2 norms of *flattened pose vectors* (root-relative, root dropped, metres): a
frame's error is ``||pred_f - gt_f||`` over all ``D = 3 (J - 1)`` coordinates at once.

- APD: mean distance between all pairs of hypotheses (whole futures flattened).
- ADE / FDE: over frames / at the final frame, of the best of K hypotheses.
- MMADE / MMFDE: the same against each multimodal ground truth, averaged over them.
- ``-M``: the median of K instead of the best (for even K the lower middle value, as the published
  code computes it); ``-W``: the worst of K.
"""

from __future__ import annotations

import numpy as np

from edge.model.motion import envelope

METRICS = ("APD", "ADE", "FDE", "MMADE", "MMFDE",
           "ADE-M", "FDE-M", "MMADE-M", "MMFDE-M",
           "ADE-W", "FDE-W", "MMADE-W", "MMFDE-W")


def _median_low(x: np.ndarray, axis: int = -1) -> np.ndarray:
    k = x.shape[axis]
    return np.take(np.sort(x, axis=axis), (k - 1) // 2, axis=axis)


def apd(hypotheses: np.ndarray) -> float:
    """Average pairwise distance of ``[K, F, D]`` hypotheses (0 for a single one)."""
    k = len(hypotheses)
    if k < 2:
        return 0.0
    flat = hypotheses.reshape(k, -1).astype(np.float64)
    sq = (flat**2).sum(1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2 * flat @ flat.T, 0.0)
    iu = np.triu_indices(k, 1)
    return float(np.sqrt(d2[iu]).mean())


def _errors(hypotheses: np.ndarray, future: np.ndarray):
    """Per-hypothesis ADE and FDE against one ground truth: two arrays of shape [K]."""
    dist = np.linalg.norm(hypotheses - future[None], axis=-1)  # [K, F]
    return dist.mean(axis=1), dist[:, -1]


def window_metrics(hypotheses: np.ndarray, future: np.ndarray, multimodal_futures: np.ndarray) -> dict[str, float]:
    """The thirteen metrics of one window.

    ``hypotheses`` [K, F, D], ``future`` [F, D], ``multimodal_futures`` [M, F, D] (``future`` included).
    """
    hypotheses = np.asarray(hypotheses, np.float64)
    future = np.asarray(future, np.float64)
    mm = np.asarray(multimodal_futures, np.float64)
    if hypotheses.ndim != 3 or future.shape != hypotheses.shape[1:] or mm.ndim != 3 or mm.shape[1:] != future.shape:
        raise ValueError(f"shapes must be [K, F, D], [F, D], [M, F, D]; got {hypotheses.shape}, {future.shape}, "
                         f"{mm.shape}")
    ade, fde = _errors(hypotheses, future)
    dist = np.linalg.norm(hypotheses[None] - mm[:, None], axis=-1)  # [M, K, F]
    mm_ade, mm_fde = dist.mean(axis=2), dist[:, :, -1]  # [M, K]
    return {
        "APD": apd(hypotheses),
        "ADE": float(ade.min()), "FDE": float(fde.min()),
        "MMADE": float(mm_ade.min(1).mean()), "MMFDE": float(mm_fde.min(1).mean()),
        "ADE-M": float(_median_low(ade)), "FDE-M": float(_median_low(fde)),
        "MMADE-M": float(_median_low(mm_ade).mean()), "MMFDE-M": float(_median_low(mm_fde).mean()),
        "ADE-W": float(ade.max()), "FDE-W": float(fde.max()),
        "MMADE-W": float(mm_ade.max(1).mean()), "MMFDE-W": float(mm_fde.max(1).mean()),
    }


def multimodal_groups(last_observed: np.ndarray, threshold: float) -> list[np.ndarray]:
    """For each window, the windows whose last observed pose ([W, D]) is within ``threshold`` (itself included)."""
    x = np.asarray(last_observed, np.float64)
    sq = (x**2).sum(1)
    d = np.sqrt(np.maximum(sq[:, None] + sq[None, :] - 2 * x @ x.T, 0.0))
    np.fill_diagonal(d, 0.0)
    return [np.nonzero(row < threshold)[0] for row in d]


def coverage(hypotheses: np.ndarray, future: np.ndarray, quantile: float = 0.9) -> float:
    """Fraction of joint-frames of ``future`` [F, J, 3] inside the ``quantile`` ball of [K, F, J, 3] hypotheses."""
    mean, radius = envelope(hypotheses, quantile)
    return float((np.linalg.norm(future - mean, axis=-1) <= radius).mean())


def bone_stretch(hypotheses: np.ndarray, reference: np.ndarray, parents) -> float:
    """Mean |relative bone-length change| of [..., J, 3] hypotheses against a reference pose [J, 3]."""
    child = np.arange(1, len(parents))
    par = np.asarray(parents[1:])
    ref = np.linalg.norm(reference[child] - reference[par], axis=-1)
    length = np.linalg.norm(hypotheses[..., child, :] - hypotheses[..., par, :], axis=-1)
    valid = ref > 1e-6
    return float((np.abs(length[..., valid] - ref[valid]) / ref[valid]).mean())


def jitter(motion: np.ndarray, rate: float) -> float:
    """Mean joint jerk magnitude (m/s^3) of [..., F, J, 3] motion: the third time difference."""
    jerk = np.diff(motion, n=3, axis=-3) * rate**3
    return float(np.linalg.norm(jerk, axis=-1).mean())
