"""Latency, memory and accuracy of one prediction (50 hypotheses x 100 frames) per sampling configuration.

    .venv/bin/python -m bench.model_call --data ../shared/data/cmu/clips.npz [--reference-json runs/eval-100.json]
        [--configs NAME ...] [--no-accuracy] [--json out.json]

For each configuration: p50/p99 latency of one whole prediction (features, DCT, sampling, IDCT,
positions) for one observed window, peak resident memory (each configuration runs in its own
process), and accuracy on the dataset's test subjects (ADE, FDE, MMADE, MMFDE, best and median of
50). In the same run it times a baseline, this project's network at the paper's Human3.6M size
(9 layers, width 512, untrained: only its speed matters) sampled the paper's way (100 DDIM steps,
fp32, eager); speed is reported as a ratio to it, accuracy as a difference from the best model
sampled with 100 steps. A machine's speed moves between runs: compare rows of one run, not numbers across runs.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

from bench.cells import save

ROOT = Path(__file__).resolve().parents[1]

ACCURACY = ("ADE", "FDE", "MMADE", "MMFDE", "ADE-M", "FDE-M", "MMADE-M", "MMFDE-M", "APD")


def worker(spec: dict) -> dict:
    """Time one configuration in this process: returns p50/p99 ms and peak RSS MB."""
    import numpy as np
    import torch

    torch.set_num_threads(spec["threads"])
    from edge.model.checkpoint import Checkpoint, load_checkpoint
    from edge.model.motion import Normalisation, Skeleton
    from edge.model.network import ModelConfig, TransFusion
    from edge.model.predictor import MotionPredictor, SamplingConfig

    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if spec["checkpoint"] == "paper-baseline":
        cfg = ModelConfig(features=51)  # 9 x 512, ff 1024, 17 joints in global coordinates
        sk = Skeleton(tuple(f"j{i}" for i in range(17)), tuple([-1] + [0] * 16))
        torch.manual_seed(0)
        net = TransFusion(cfg)
        for p in net.motion_out.parameters():
            torch.nn.init.normal_(p, std=0.01)
        ckpt = Checkpoint(cfg, sk, 50.0, "global", Normalisation.identity(51), net.state_dict())
    else:
        ckpt = load_checkpoint(spec["checkpoint"])
    sampling = SamplingConfig.for_checkpoint(ckpt, **spec["sampling"])
    rng = np.random.default_rng(0)
    observed = rng.normal(0, 0.3, (spec.get("tracks", 1), ckpt.model.observed, ckpt.skeleton.joints, 3))
    observed = observed.astype(np.float32)
    t0 = time.perf_counter()
    pool = None
    if spec.get("pool"):  # model processes x threads each, as edge-predict calls them (edge.runtime.pool.ModelPool)
        from edge.runtime.model_spec import ModelSpec
        from edge.runtime.pool import ModelPool

        pool = ModelPool(*spec["pool"], adapt_threads=False)
        onnx = None
        if sampling.backend in ("auto", "onnxruntime"):  # exported here, as edge-predict does (edge/pipeline/predict_stage.py)
            from edge.model.backend import export

            onnx = export(ckpt.build())
        model = pool.load(ModelSpec(ckpt, sampling, 0, onnx))
        predict = lambda gen: model(observed, spec["hypotheses"])  # noqa: E731
    else:
        predictor = MotionPredictor(ckpt, sampling)
        if spec.get("chunk"):  # samples per network call (edge.model.predictor.Chunked)
            predictor.net.samples = spec["chunk"]
        if spec.get("compile"):
            predictor.net = torch.compile(predictor.net, dynamic=False)
        predict = lambda gen: predictor.predict(observed, spec["hypotheses"], gen)  # noqa: E731
    predict(torch.Generator().manual_seed(0))
    startup = time.perf_counter() - t0
    gen = torch.Generator().manual_seed(0)
    for _ in range(spec["warmup"]):
        predict(gen)
    times = []
    deadline = time.perf_counter() + spec["max_seconds"]
    while len(times) < spec["repeats"] and (len(times) < 3 or time.perf_counter() < deadline):
        t0 = time.perf_counter()
        predict(gen)
        times.append(time.perf_counter() - t0)
    if pool is not None:
        pool.close()
    t = np.array(times) * 1e3
    return {"p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)), "runs": len(t),
            "startup_s": startup,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "model_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss_before}


def run_worker(spec: dict) -> dict:
    out = subprocess.run([sys.executable, "-m", "bench.model_call", "--worker", json.dumps(spec)], capture_output=True,
                         text=True, cwd=ROOT)
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def accuracy(checkpoint: str, data: str, sampling: dict, samples: int, threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    from trainer.evaluate import evaluate

    r = evaluate(checkpoint, data, samples=samples, seed=0, batch_windows=8, progress=False,
                 **{k: v for k, v in sampling.items()})
    return {k: r["model"][k] for k in ACCURACY} | {"seconds": r["seconds"], "windows": r["config"]["windows"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--teacher", default=str(ROOT / "edge/assets/transfusion-cmu-teacher.safetensors"),
                   help="the best model (sampled with 100 steps for the accuracy reference)")
    p.add_argument("--edge", default=str(ROOT / "edge/assets/transfusion-cmu.safetensors"),
                   help="the shipped edge default checkpoint")
    p.add_argument("--four-block", default=str(ROOT / "edge/assets/transfusion-cmu-4block.safetensors"),
                   help="the four-block student (configs/distill-cmu.yaml)")
    p.add_argument("--one-block", default=str(ROOT / "edge/assets/transfusion-cmu-1block.safetensors"),
                   help="the one-block student (configs/distill-cmu-oneblock.yaml), an option for more people")
    p.add_argument("--data", default=str(ROOT.parent / "shared/data/cmu/clips.npz"))
    p.add_argument("--reference-json", help="a 'trainer eval --json' of the teacher at 100 steps, to reuse")
    p.add_argument("--temperature", type=float,
                   help="initial-noise scale for the best model's rows (default: what its checkpoint records)")
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=100)
    p.add_argument("--no-accuracy", action="store_true")
    p.add_argument("--configs", nargs="*", help="run the configurations whose names contain one of these (default all)")
    p.add_argument("--json", help="write the table's numbers here")
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0

    def spec(ckpt, sampling, repeats=None, max_seconds=60.0, **extra):
        return {"checkpoint": ckpt, "sampling": sampling, "hypotheses": args.samples, "threads": args.threads,
                "repeats": repeats or args.repeats, "warmup": 3, "max_seconds": max_seconds} | extra

    T, E, S, O = args.teacher, args.four_block, args.edge, args.one_block
    tau = args.temperature

    def teacher(steps: int, **extra) -> dict:
        return {"ddim_steps": steps} | ({} if tau is None else {"temperature": tau}) | extra

    configs = {
        "baseline: paper size, 100 DDIM, fp32 eager": (spec("paper-baseline", {"ddim_steps": 100}, 5, 1, warmup=1),
                                                       None),
        "best model, 100 DDIM": (spec(T, teacher(100), 10), teacher(100)),
        "best model, 20 DDIM": (spec(T, teacher(20)), teacher(20)),
        "best model, 10 DDIM": (spec(T, teacher(10)), teacher(10)),
        "best model, 5 DDIM": (spec(T, teacher(5)), teacher(5)),
        "best model, 2 DDIM": (spec(T, teacher(2)), teacher(2)),
        "best model, 10 DPM-Solver++": (spec(T, teacher(10, sampler="dpmsolver")),
                                        teacher(10, sampler="dpmsolver")),
        "best model, 5 DPM-Solver++": (spec(T, teacher(5, sampler="dpmsolver")),
                                       teacher(5, sampler="dpmsolver")),
        "four-block student (distilled, 1 step)": (spec(E, {}), {}),
        "four-block student, 1 thread": (spec(E, {}) | {"threads": 1}, None),
        "four-block student, int8 dynamic": (spec(E, {"precision": "int8"}), None),
        "four-block student, bf16 autocast": (spec(E, {"precision": "bf16"}), None),
        "four-block student, torch.compile": (spec(E, {}, compile=True, warmup=5), None),
        "four-block student, ONNX Runtime": (spec(E, {"backend": "onnxruntime"}), None),
        "four-block student, 4 tracks per call": (spec(E, {}, tracks=4, repeats=30), None),
        "edge default (two-block student, distilled, 1 step)": (spec(S, {}), {}),
        "edge default, 1 thread": (spec(S, {}) | {"threads": 1}, None),
        "edge default, torch.compile": (spec(S, {}, compile=True, warmup=5), None),
        "edge default, ONNX Runtime": (spec(S, {"backend": "onnxruntime"}), {"backend": "onnxruntime"}),
        "edge default, 4 tracks per call": (spec(S, {}, tracks=4, repeats=30), None),
        "edge default, 4 tracks per call, one network call": (spec(S, {}, tracks=4, repeats=30, chunk=10**9), None),
        "edge default, 8 tracks per call": (spec(S, {}, tracks=8, repeats=20), None),
        "edge default, 8 tracks per call, one network call": (spec(S, {}, tracks=8, repeats=20, chunk=10**9), None),
        "edge default, one model process x 2 threads": (spec(S, {}, pool=[1, 2]), None),
        "edge default, 2 model processes x 1 thread": (spec(S, {}, pool=[2, 1]), None),
        "edge default, 4 tracks, one model process x 2 threads": (spec(S, {}, tracks=4, repeats=30, pool=[1, 2]),
                                                                  None),
        "edge default, 4 tracks, 2 model processes x 1 thread": (spec(S, {}, tracks=4, repeats=30, pool=[2, 1]),
                                                                 None),
        "edge default, ONNX Runtime, 1 thread": (spec(S, {"backend": "onnxruntime"}) | {"threads": 1}, None),
        "edge default, ONNX Runtime, 2 model processes x 1 thread": (spec(S, {"backend": "onnxruntime"}, pool=[2, 1]),
                                                                     None),
        "edge default, backend auto, 2 model processes x 1 thread (edge-predict's)": (
            spec(S, {"backend": "auto"}, pool=[2, 1]), None),
        "edge default, ONNX Runtime, 4 tracks, 2 model processes x 1 thread": (
            spec(S, {"backend": "onnxruntime"}, tracks=4, repeats=30, pool=[2, 1]), None),
        "one-block student (distilled, 1 step)": (spec(O, {}), {}),
        "one-block student, 4 tracks per call": (spec(O, {}, tracks=4, repeats=30), None),
    }
    if args.configs:
        configs = {k: v for k, v in configs.items() if any(c in k for c in args.configs)}
    rows = {}
    for name, (timing, acc) in configs.items():
        if timing["checkpoint"] != "paper-baseline" and not Path(timing["checkpoint"]).exists():
            print(f"skip {name}: {timing['checkpoint']} not found", file=sys.stderr)
            continue
        print(f"timing {name} ...", file=sys.stderr, flush=True)
        rows[name] = run_worker(timing)
        if acc is not None and not args.no_accuracy:
            reference = "100 DDIM" in name and args.reference_json
            if reference:
                r = json.loads(Path(args.reference_json).read_text())
                rows[name] |= {k: r["model"][k] for k in ACCURACY} | {"windows": r["config"]["windows"]}
            else:
                print(f"accuracy {name} ...", file=sys.stderr, flush=True)
                rows[name] |= accuracy(timing["checkpoint"], args.data, acc, args.samples, args.threads)
    base = rows.get("baseline: paper size, 100 DDIM, fp32 eager")
    ref = rows.get("best model, 100 DDIM")
    head = ["configuration", "p50 ms", "p99 ms", "x faster (p99)", "start-up s", "peak MB"] + \
           [f"{k}" for k in ("ADE", "FDE", "MMADE", "MMFDE", "ADE-M", "FDE-M")] + ["vs 100-step"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        ratio = f"{base['p99_ms'] / r['p99_ms']:.0f}x" if base else ""
        cells = [name, f"{r['p50_ms']:.1f}", f"{r['p99_ms']:.1f}", ratio, f"{r['startup_s']:.1f}",
                 f"{r['peak_rss_mb']:.0f}"]
        cells += [f"{r[k]:.3f}" if k in r else "" for k in ("ADE", "FDE", "MMADE", "MMFDE", "ADE-M", "FDE-M")]
        if ref and "ADE" in r and "ADE" in ref:
            worst = max((r[k] - ref[k]) / ref[k] for k in ("ADE", "FDE", "MMADE", "MMFDE"))
            cells.append(f"{100 * worst:+.1f}% (worst of ADE/FDE/MMADE/MMFDE)")
        else:
            cells.append("")
        lines.append("| " + " | ".join(cells) + " |")
    print("\n".join(lines))
    print(f"\n{args.samples} hypotheses x 100 frames, {args.threads} threads, {os.cpu_count()} CPUs; "
          f"p99 over up to {args.repeats} predictions per configuration; best model's temperature "
          f"{'as its checkpoint records' if tau is None else tau}.")
    save(args.json, {"samples": args.samples, "threads": args.threads, "repeats": args.repeats,
                     "temperature": tau, "rows": rows}, "bench.model_call", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
