"""``trainer eval --plots DIR``: the evaluation as PNG figures (matplotlib, an optional extra).

- ``error_vs_horizon.png``: error at every predicted frame, the best, median and worst of K hypotheses
  and zero velocity (the same pose vectors as ADE/FDE: root-relative joints, metres);
- ``envelope_vs_horizon.png``: coverage of the truth by the calibrated envelope (per joint and whole
  body) against the promised level, and the envelope's radius, beside zero velocity's (calibrated
  checkpoints only);
- ``example_window.png``: the window whose future moves most, as skeletons: observed frames, the truth
  and a few hypotheses at 0.5/1/2 s.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MODEL, ZERO, TRUTH = "#1f6fb4", "#d9822b", "#222222"


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise SystemExit("trainer eval --plots needs matplotlib: pip install 'transfusion-edge[plots]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_plots(result: dict, out: str | Path) -> list[Path]:
    """Write the figures of a :func:`trainer.evaluate.evaluate` result into ``out``; returns their paths."""
    plt = _pyplot()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [_error_figure(plt, result, out / "error_vs_horizon.png")]
    if "coverage_joint_model" in result["curves"]:
        written.append(_envelope_figure(plt, result, out / "envelope_vs_horizon.png"))
    else:
        log.info("plots: %s is not calibrated; no envelope figure", result["config"]["checkpoint"])
    if result.get("example") is not None:
        written.append(_example_figure(plt, result, out / "example_window.png"))
    for path in written:
        log.info("plots: wrote %s", path)
    return written


def _caption(result: dict) -> str:
    c = result["config"]
    return (f"{Path(c['checkpoint']).name} on {', '.join(c['subjects'])}: {c['windows']} windows, "
            f"K = {c['samples']}, seed {c['seed']}")


def _error_figure(plt, result: dict, path: Path) -> Path:
    c = result["curves"]
    t = np.asarray(c["seconds"])
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    ax.fill_between(t, c["model_best"], c["model_worst"], color=MODEL, alpha=0.15, label="TransFusion, best to worst of K")
    ax.plot(t, c["model_best"], color=MODEL, lw=2, label="TransFusion, best of K")
    ax.plot(t, c["model_median"], color=MODEL, lw=1.5, ls="--", label="TransFusion, median of K")
    ax.plot(t, c["zero_velocity"], color=ZERO, lw=2, label="zero velocity")
    ax.set(xlabel="horizon (s)", ylabel="error (m, pose vector)", xlim=(0, t[-1]), ylim=(0, None),
           title="Error against horizon")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.text(0.01, 0.01, _caption(result), fontsize=7, color="#555555")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path)
    plt.close(fig)
    return path


def _envelope_figure(plt, result: dict, path: Path) -> Path:
    c = result["curves"]
    t = np.asarray(c["seconds"])
    target = result["config"]["checkpoint_info"].get("calibration", {}).get("coverage")
    fig, (cov, rad) = plt.subplots(1, 2, figsize=(10, 4.2), dpi=110)
    for mode, ls in (("joint", "-"), ("body", ":")):
        cov.plot(t, c[f"coverage_{mode}_model"], color=MODEL, ls=ls, lw=2, label=f"TransFusion, {mode}")
        cov.plot(t, c[f"coverage_{mode}_zero_velocity"], color=ZERO, ls=ls, lw=2, label=f"zero velocity, {mode}")
        rad.plot(t, c[f"radius_{mode}_model"], color=MODEL, ls=ls, lw=2, label=f"TransFusion, {mode}")
        rad.plot(t, c[f"radius_{mode}_zero_velocity"], color=ZERO, ls=ls, lw=2, label=f"zero velocity, {mode}")
    if target:
        cov.axhline(target, color=TRUTH, lw=1, ls="--", label=f"promised {target:.0%}")
    cov.set(xlabel="horizon (s)", ylabel="fraction of the truth inside", ylim=(0, 1.02), xlim=(0, t[-1]),
            title="Coverage of the truth")
    rad.set(xlabel="horizon (s)", ylabel="radius (m, mean over joints)", ylim=(0, None), xlim=(0, t[-1]),
            title="Envelope radius")
    for ax in (cov, rad):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left" if ax is cov else "upper left")
    fig.text(0.01, 0.01, _caption(result), fontsize=7, color="#555555")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path)
    plt.close(fig)
    return path


def _bones(ax, pose: np.ndarray, parents, **style) -> None:
    """One skeleton ([J, 3], y up) as line segments, drawn with x and z on the floor and y up."""
    child = np.array([j for j, p in enumerate(parents) if p >= 0])
    parent = np.array([parents[j] for j in child])
    for a, b in zip(pose[child], pose[parent]):
        ax.plot([a[0], b[0]], [a[2], b[2]], [a[1], b[1]], **style)


def _example_figure(plt, result: dict, path: Path) -> Path:
    ex = result["example"]
    observed, truth, hyps = (np.asarray(ex[k]) for k in ("observed", "truth", "hypotheses"))
    parents, rate = ex["parents"], ex["rate"]
    shown = [s for s in (0.5, 1.0, 2.0) if int(round(s * rate)) <= len(truth)]
    fig = plt.figure(figsize=(3.6 * len(shown), 4.0), dpi=110)
    everything = np.concatenate([observed.reshape(-1, 3), truth.reshape(-1, 3), hyps.reshape(-1, 3)])
    lo, hi = everything.min(0), everything.max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 + 0.05
    colours = plt.get_cmap("viridis")(np.linspace(0.1, 0.9, len(hyps)))
    for n, s in enumerate(shown):
        i = int(round(s * rate)) - 1
        ax = fig.add_subplot(1, len(shown), n + 1, projection="3d")
        _bones(ax, observed[-1], parents, color="#999999", lw=1.5)
        for k, hyp in enumerate(hyps):
            _bones(ax, hyp[i], parents, color=colours[k], lw=1.2, alpha=0.8)
        _bones(ax, truth[i], parents, color=TRUTH, lw=2.2)
        ax.set(xlim=(centre[0] - half, centre[0] + half), ylim=(centre[2] - half, centre[2] + half),
               zlim=(centre[1] - half, centre[1] + half), xticklabels=[], yticklabels=[], zticklabels=[])
        ax.set_title(f"+{s:g} s", fontsize=10, y=0.92)
        ax.view_init(elev=12, azim=-70)
        ax.set_box_aspect((1, 1, 1), zoom=1.15)
    fig.suptitle(f"Window {ex['window']}: last observed pose (grey), truth (black), {len(hyps)} hypotheses (colour)",
                 fontsize=9)
    fig.text(0.01, 0.01, _caption(result), fontsize=7, color="#555555")
    fig.subplots_adjust(left=0, right=1, bottom=0.04, top=0.93, wspace=0)
    fig.savefig(path)
    plt.close(fig)
    return path
