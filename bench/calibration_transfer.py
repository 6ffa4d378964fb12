"""Does a calibration fitted on some people hold on others? The choice of the envelope's motion term.

    .venv/bin/python bench/calibration_transfer.py [--checkpoint edge/assets/transfusion-cmu.safetensors]
        [--data ../shared/data/cmu/clips.npz] [--weights 0 0.25 0.5 0.75 1] [--json out.json]

Only the checkpoint's validation subjects (the people its training held out; never the test subjects):
the envelope is fitted on one group of them and its coverage measured on the other, both ways (for the
shipped models: S60 against S08 + S16), for each weight of the motion term (the radius is ``scale x
(spread + weight x speed x frames ahead + floor)``, :mod:`edge.model.calibration`; weight 0 is the
spread alone). The weight whose worst coverage error, over both directions and the horizons 0.5/1/1.5/2 s,
is smallest is the one to ship. Zero velocity is scored the same way (a ball around the last observed
pose with the same motion term).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edge.model.calibration import FLOOR_M, Calibration, motion_term, scores, spread  # noqa: E402
from edge.model.checkpoint import load_checkpoint  # noqa: E402
from edge.model.predictor import MotionPredictor, SamplingConfig  # noqa: E402
from trainer.evaluate import select_windows  # noqa: E402


def coverage(score: np.ndarray, fit: np.ndarray, held: np.ndarray) -> np.ndarray:
    """Per future frame: the share of ``held`` windows' joints inside the per-joint scale that
    :meth:`Calibration.fit` fits on the ``fit`` windows."""
    scale = Calibration.fit(score[fit], score[fit], 0.9, FLOOR_M, {}).scale("joint")
    return (score[held] <= scale[None, :, None]).mean(axis=(0, 2))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=str(ROOT / "edge/assets/transfusion-cmu.safetensors"))
    p.add_argument("--data", default=str(ROOT.parent / "shared/data/cmu/clips.npz"))
    p.add_argument("--group", nargs="+", default=["S60"], help="validation subjects fitted against the rest")
    p.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.25, 0.5, 0.75, 1.0])
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--json")
    args = p.parse_args()

    ckpt = load_checkpoint(args.checkpoint)
    predictor = MotionPredictor(ckpt, SamplingConfig.for_checkpoint(ckpt))
    windows, index, names = select_windows(ckpt, args.checkpoint, args.data, None, ["validation"], args.stride)
    h, frames = ckpt.model.observed, ckpt.model.horizon
    gen = torch.Generator().manual_seed(0)
    means, spreads = [], []
    for start in range(0, len(windows), 16):
        m, s = spread(predictor.predict(windows[start:start + 16, :h], args.samples, generator=gen))
        means.append(m)
        spreads.append(s)
    mean, spread_ = np.concatenate(means), np.concatenate(spreads)
    truth = windows[:, h:]
    last, still = windows[:, h - 1:h], np.zeros(truth.shape[:-1], np.float32)
    subjects = np.array([s for s, _, _ in index])
    a = np.isin(subjects, args.group)
    if a.all() or not a.any():
        raise SystemExit(f"--group {args.group} must name some but not all of the validation subjects {names}")
    rest = sorted(set(names) - set(args.group))
    at = {f"{t:g}s": int(round(t * ckpt.rate)) - 1 for t in (0.5, 1.0, 1.5, 2.0)}
    print(f"{len(windows)} windows: {', '.join(f'{s} {int((subjects == s).sum())}' for s in names)}")
    print(f"\n| weight | envelope | fit {'+'.join(args.group)} -> {'+'.join(rest)} | fit {'+'.join(rest)} -> "
          f"{'+'.join(args.group)} | worst error |\n|---|---|---|---|---|")
    rows = []
    for weight in args.weights:
        motion = motion_term(windows[:, :h], frames, weight)  # [W, F]
        for name, centre, s in (("model", mean, spread_), ("zero velocity", last, still)):
            score = scores(centre, s, truth, FLOOR_M, motion)  # as trainer calibrate scores them
            one, two = coverage(score, a, ~a)[list(at.values())], coverage(score, ~a, a)[list(at.values())]
            worst = float(max(np.abs(one - 0.9).max(), np.abs(two - 0.9).max()))
            rows.append({"weight": weight, "envelope": name, "forward": dict(zip(at, one.tolist())),
                         "backward": dict(zip(at, two.tolist())), "worst_error": worst})
            print(f"| {weight:g} | {name} | {' / '.join(f'{x:.3f}' for x in one)} | "
                  f"{' / '.join(f'{x:.3f}' for x in two)} | {worst:.3f} |")
    best = min((r for r in rows if r["envelope"] == "model"), key=lambda r: r["worst_error"])
    print(f"\nsmallest worst error of the model's envelope: weight {best['weight']:g} ({best['worst_error']:.3f})")
    if args.json:
        Path(args.json).write_text(json.dumps({"checkpoint": args.checkpoint, "windows": len(windows),
                                               "group": args.group, "rest": rest, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
