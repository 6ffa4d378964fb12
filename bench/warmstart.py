"""The streaming warm start: accuracy and consistency of consecutive predictions, against starting afresh.

    .venv/bin/python -m bench.warmstart --data ../shared/data/cmu/clips.npz [--every 5] [--clips 12] [--json out.json]

In a live stream consecutive windows overlap almost entirely. Each test clip is streamed: a window
every ``--every`` frames (5 frames = 10 predictions/s at 50 Hz), each predicted either afresh or from
the previous prediction's hypotheses moved forward by ``every`` frames and noised to an intermediate
diffusion step (``warm_start_step``), then denoised with few steps. Reports per configuration: latency
of one prediction (50 x 100), ADE/FDE (best of K) and ADE-M/FDE-M (median) on those windows, and
consistency: the mean distance between consecutive predictions' envelope means over the frames they
share (lower is steadier), with the same for the ground truth's own windows as a yardstick (0).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from bench.cells import save

ROOT = Path(__file__).resolve().parents[1]


def stream(predictor, clips, every: int, samples: int, warm: bool, seed: int = 0):
    import torch

    from edge.model.motion import pose_features
    from trainer.metrics import window_metrics

    h, f = predictor.observed, predictor.horizon
    gen = torch.Generator().manual_seed(seed)
    rows, shifts, times = [], [], []
    for clip in clips:
        prev = None
        prev_mean = None
        for s in range(0, len(clip) - h - f, every):
            obs = clip[None, s:s + h]
            t0 = time.perf_counter()
            hyps = predictor.predict(obs, samples, gen, previous=prev if warm else None, shift=every)
            times.append(time.perf_counter() - t0)
            prev = hyps
            pose = pose_features(hyps[0])  # [K, F, D]
            truth = pose_features(clip[s + h:s + h + f])
            rows.append(window_metrics(pose, truth, truth[None]))
            mean = pose.mean(0)
            if prev_mean is not None:  # frames both predictions cover: prev[every:] and this[:-every]
                shifts.append(float(np.linalg.norm(prev_mean[every:] - mean[:-every], axis=-1).mean()))
            prev_mean = mean
    t = np.array(times) * 1e3
    out = {k: float(np.mean([r[k] for r in rows])) for k in ("ADE", "FDE", "ADE-M", "FDE-M", "APD")}
    return out | {"consistency": float(np.mean(shifts)), "windows": len(rows), "p50_ms": float(np.percentile(t, 50)),
                  "p99_ms": float(np.percentile(t, 99))}


def main(argv=None) -> int:
    import torch

    from edge.model.checkpoint import load_checkpoint
    from edge.model.predictor import MotionPredictor, SamplingConfig
    from trainer.data.dataset import load_dataset

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--teacher", default=str(ROOT / "edge/assets/transfusion-cmu-teacher.safetensors"))
    p.add_argument("--edge", default=str(ROOT / "edge/assets/transfusion-cmu.safetensors"))
    p.add_argument("--data", default=str(ROOT.parent / "shared/data/cmu/clips.npz"))
    p.add_argument("--every", type=int, default=5)
    p.add_argument("--clips", type=int, default=12, help="the longest N test clips")
    p.add_argument("--max-seconds", type=float, default=12.0, help="per clip")
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    teacher = load_checkpoint(args.teacher)
    data = load_dataset(args.data, rate=teacher.rate)
    seqs = sorted((c for _, _, c in data.sequences(data.subjects("test"))), key=len, reverse=True)[: args.clips]
    seqs = [c[: int(args.max_seconds * teacher.rate) + 125] for c in seqs]
    configs = {
        "teacher, 20 DDIM, afresh": (args.teacher, {"ddim_steps": 20}, False),
        "teacher, 5 DDIM, afresh": (args.teacher, {"ddim_steps": 5}, False),
        "teacher, 2 DDIM, afresh": (args.teacher, {"ddim_steps": 2}, False),
        "teacher, warm start from step 300, 2 DDIM": (args.teacher, {"ddim_steps": 2, "warm_start_step": 300}, True),
        "teacher, warm start from step 500, 2 DDIM": (args.teacher, {"ddim_steps": 2, "warm_start_step": 500}, True),
        "teacher, warm start from step 300, 1 DDIM": (args.teacher, {"ddim_steps": 1, "warm_start_step": 300}, True),
        "edge default (distilled, 1 step), afresh": (args.edge, {}, False),
    }
    rows = {}
    for name, (ckpt, sampling, warm) in configs.items():
        if not Path(ckpt).exists():
            continue
        c = load_checkpoint(ckpt)
        predictor = MotionPredictor(c, SamplingConfig.for_checkpoint(c, **sampling))
        print(f"{name} ...", file=sys.stderr, flush=True)
        rows[name] = stream(predictor, seqs, args.every, args.samples, warm)
    head = ["configuration", "p50 ms", "p99 ms", "ADE", "FDE", "ADE-M", "FDE-M", "APD", "consistency (m)"]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for name, r in rows.items():
        print(f"| {name} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['ADE']:.3f} | {r['FDE']:.3f} | {r['ADE-M']:.3f} "
              f"| {r['FDE-M']:.3f} | {r['APD']:.2f} | {r['consistency']:.3f} |")
    first = next(iter(rows.values()))
    print(f"\n{first['windows']} streamed windows (one every {args.every} frames) of the {len(seqs)} longest test clips; "
          f"K = {args.samples}; consistency = mean distance of consecutive envelope means over shared frames.")
    save(args.json, {"every": args.every, "clips": len(seqs), "max_seconds": args.max_seconds, "samples": args.samples,
                     "threads": args.threads, "rows": rows}, "bench.warmstart", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
