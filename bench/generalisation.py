"""Does the recipe hold up on people it has not seen? Short training runs of the shipped recipe
(``configs/train-cmu.yaml``) with and without the body-size and speed augmentations, each validated
leave-subjects-out: whole training subjects held out (``data.validation_subjects``), never the test
subjects. Each run is scored by ``trainer eval --subjects validation`` on those subjects; the table gives
each variant's metrics and their ratio to the baseline run of the same length in the same invocation.

    .venv/bin/python -m bench.generalisation --data ../shared/data/cmu/clips.npz --iterations 3000 \
        --json runs/generalisation.json

Runs are kept under ``--work`` and skipped when their checkpoint exists (``--fresh`` redoes them).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
# chosen before any run (every sixth of the seventeen training subjects in the metadata's order, from the
# fourth): held out whole, so validation measures people the runs never saw
VALIDATION_SUBJECTS = ["S08", "S16", "S60"]
# each variant is the shipped recipe with these optim / model keys changed: the augmentations, then the
# recipe's own choices, one at a time (its ablation, rerun here on validation subjects, not test windows)
VARIANTS = {
    "baseline": {},
    "scale 0.1": {"optim": {"scale": 0.1}},
    "speed 0.2": {"optim": {"speed": 0.2}},
    "scale 0.1 + speed 0.2": {"optim": {"scale": 0.1, "speed": 0.2}},
    "eps prediction": {"model": {"prediction": "eps"}},
    "heading none": {"model": {"heading": "none"}},
    "target window": {"model": {"target": "window"}},
    "no condition rows": {"model": {"condition_rows": False}},
    "root-relative": {"model": {"coordinates": "root_relative"}},
}
METRICS = ("ADE", "FDE", "MMADE", "MMFDE", "ADE-M", "FDE-M")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "cmu" / "clips.npz"))
    p.add_argument("--iterations", type=int, default=3000)
    p.add_argument("--validation-subjects", nargs="+", default=VALIDATION_SUBJECTS)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--max-windows", type=int, default=300)
    p.add_argument("--work", default="runs/generalisation")
    p.add_argument("--fresh", action="store_true")
    p.add_argument("--json")
    args = p.parse_args(argv)
    work = (ROOT / args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    base = yaml.safe_load((ROOT / "configs" / "train-cmu.yaml").read_text())
    rows = {}
    for name in args.variants:
        here = work / name.replace(" ", "").replace("+", "_")
        ckpt = here / "model.safetensors"
        cfg = dict(base, data=dict(base["data"], path=str(Path(args.data).resolve()),
                                   validation_subjects=args.validation_subjects),
                   model=dict(base["model"], **VARIANTS[name].get("model", {})),
                   optim=dict(base["optim"], iterations=args.iterations, **VARIANTS[name].get("optim", {})),
                   sampling=dict(base["sampling"], ddim_steps=20),
                   run=dict(base["run"], out=str(here), validate_every=args.iterations, log_every=500))
        cfg["data"].pop("validation_fraction", None)
        t0 = time.time()
        if args.fresh or not ckpt.exists():
            here.mkdir(parents=True, exist_ok=True)
            (here / "train.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
            subprocess.run([PY, "-m", "trainer.cli", "train", "--config", str(here / "train.yaml"), "--no-resume"],
                           cwd=ROOT, check=True)
        minutes = (time.time() - t0) / 60
        score = here / "eval-validation.json"
        if args.fresh or not score.exists():
            subprocess.run([PY, "-m", "trainer.cli", "eval", "--checkpoint", str(ckpt), "--data", args.data,
                            "--subjects", "validation", "--samples", "50", "--max-windows", str(args.max_windows),
                            "--no-progress", "--json", str(score)], cwd=ROOT, check=True,
                           stdout=subprocess.DEVNULL)
        r = json.loads(score.read_text())
        rows[name] = {"minutes": round(minutes, 1), "windows": r["config"]["windows"],
                      "model": {k: r["model"][k] for k in METRICS if k in r["model"]},
                      "zero_velocity": {k: r["baseline"][k] for k in METRICS if k in r["baseline"]}}
        print(f"{name}: {rows[name]}", flush=True)
    ref = rows.get("baseline")
    print(f"\nleave-subjects-out validation ({', '.join(args.validation_subjects)}), {args.iterations} iterations "
          "each, K = 50, 20 DDIM steps; ratio to the baseline run")
    print("| variant | " + " | ".join(METRICS) + " |")
    print("|---|" + "---:|" * len(METRICS))
    for name, row in rows.items():
        cells = []
        for k in METRICS:
            v = row["model"].get(k)
            ratio = f" ({v / ref['model'][k]:.3f}x)" if ref and name != "baseline" and v is not None else ""
            cells.append(f"{v:.4f}{ratio}" if v is not None else "-")
        print(f"| {name} | " + " | ".join(cells) + " |")
    if ref:
        print("| zero velocity | " + " | ".join(f"{ref['zero_velocity'].get(k, float('nan')):.4f}" for k in METRICS)
              + " |")
    if args.json:
        Path(args.json).write_text(json.dumps({"iterations": args.iterations, "validation_subjects":
                                               args.validation_subjects, "runs": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
