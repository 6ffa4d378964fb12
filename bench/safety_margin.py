"""The safety net's hypotheses margin (``predictor.safety_net_margin``) screened on two labs' validation windows.

The model is run once per window; several streamed cells (:class:`trainer.stream.StreamedCell`, the edge's
envelope with one margin each) publish the same hypotheses in order, each learning as it goes. Scored as
``trainer eval`` scores them (root-relative pose, metres): best-of-K ADE and FDE, the median hypothesis's ADE
(ADE-M) and its error at 0.5/1/1.5/2 s, each over zero velocity's on the same windows; ``raw`` is the model's
own hypotheses. Validation data only: CMU's held-out people (the checkpoint's validation clips) and
bandai-eval's styles outside its evaluation windows.

    python -m bench.safety_margin --cmu ../shared/data/cmu/clips.npz --other ../shared/data/bandai-eval/clips.npz
"""

from __future__ import annotations

import argparse
import logging

import numpy as np
import torch

from bench.cells import save
from edge.model.calibration import checkpoint_calibration
from edge.model.checkpoint import load_checkpoint
from edge.model.motion import pose_features
from edge.model.predictor import MotionPredictor, SamplingConfig
from trainer.evaluate import select_windows
from trainer.stream import StreamedCell

log = logging.getLogger("bench.safety_margin")
OTHER_VALIDATION = ["B2-feminine", "B2-masculine", "B2-normal", "B2-youthful"]
SECONDS = (0.5, 1.0, 1.5, 2.0)


def screen(ckpt, path: str, data: str, subjects: list[str], windows_max: int | None, margins: list[float],
           samples: int) -> dict:
    """One lab: per margin (and ``raw``), the window means of the scores over zero velocity's."""
    windows, index, _ = select_windows(ckpt, path, data, None, subjects)
    if windows_max and windows_max < len(windows):
        pick = np.unique(np.linspace(0, len(windows) - 1, windows_max).round().astype(int))
        windows, index = windows[pick], [index[i] for i in pick]
    h, f = ckpt.model.observed, ckpt.model.horizon
    predictor = MotionPredictor(ckpt, SamplingConfig.for_checkpoint(ckpt))
    cells = {}
    for m in margins:
        cells[m] = StreamedCell(checkpoint_calibration(ckpt), f, h)
        cells[m].envelope.typical_margin = m
    at = [int(round(s * ckpt.rate)) - 1 for s in SECONDS]
    rows: dict = {name: [] for name in ["raw", *margins]}
    gen = torch.Generator().manual_seed(0)
    for start in range(0, len(windows), 8):
        hyps = predictor.predict(windows[start:start + 8, :h], samples, generator=gen)
        for b, w in enumerate(range(start, start + len(hyps))):
            truth, last = pose_features(windows[w, h:]), pose_features(windows[w, h - 1])
            zero = np.linalg.norm(truth - last, axis=-1)  # [F]
            for name in rows:
                published = hyps[b] if name == "raw" else cells[name].publish(index[w][:2], index[w][2], hyps[b],
                                                                             windows[w])[0]
                err = np.linalg.norm(pose_features(published) - truth[None], axis=-1)  # [K, F]
                ade, median = err.mean(1), np.sort(err, 0)[(len(err) - 1) // 2]
                rows[name].append([ade.min(), err[:, -1].min(), np.sort(ade)[(len(ade) - 1) // 2], *median[at],
                                   zero.mean(), zero[-1], *zero[at]])
    out = {"windows": len(windows), "subjects": subjects}
    for name, r in rows.items():
        r = np.mean(r, 0)
        n = len(at)
        z_ade, z_fde, z_at = r[3 + n], r[4 + n], r[5 + n:]
        out[str(name)] = {"ADE": float(r[0]), "FDE": float(r[1]), "ADE-M": float(r[2]),
                          "ADE/zv": float(r[0] / z_ade), "FDE/zv": float(r[1] / z_fde), "ADE-M/zv": float(r[2] / z_ade),
                          "E-median/zv": {f"{s:g}s": float(r[3 + i] / z_at[i]) for i, s in enumerate(SECONDS)}}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="edge/assets/transfusion-cmu.safetensors")
    p.add_argument("--cmu", required=True, help="the CMU dataset (.npz): the checkpoint's validation clips")
    p.add_argument("--other", required=True, help="bandai-eval (.npz): its validation styles")
    p.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.25, 0.5, 0.75])
    p.add_argument("--other-windows", type=int, default=400, help="bandai-eval windows, evenly spread")
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    ckpt = load_checkpoint(args.checkpoint)
    result = {"checkpoint": args.checkpoint, "margins": args.margins, "labs": {
        "cmu": screen(ckpt, args.checkpoint, args.cmu, ["validation"], None, args.margins, args.samples),
        "other": screen(ckpt, args.checkpoint, args.other, OTHER_VALIDATION, args.other_windows, args.margins,
                        args.samples)}}
    for lab, res in result["labs"].items():
        for name in ["raw", *map(str, args.margins)]:
            v = res[name]
            log.info("%-5s %-5s ADE %.3f (%.2fx)  FDE %.2fx  ADE-M %.3f (%.2fx)  median at 0.5/1/1.5/2 s %s", lab, name,
                     v["ADE"], v["ADE/zv"], v["FDE/zv"], v["ADE-M"], v["ADE-M/zv"],
                     " / ".join(f"{x:.2f}x" for x in v["E-median/zv"].values()))
    save(args.json, result, "bench.safety_margin", argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
