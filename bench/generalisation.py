"""Does a recipe hold up on people it has not seen, and on another lab's motion? Short training runs of the
shipped recipe (``configs/train-cmu.yaml``) with keys changed, each scored on two labs side by side: CMU's
held-out people (leave-subjects-out: whole training subjects held out by ``data.validation_subjects``,
``trainer eval --subjects validation``) and another lab's motion (``--other``, evaluation only, never
trained on), each beside zero velocity and constant velocity on the same windows, at each sampling
temperature. A choice that helps one lab and hurts the other is not a win: each variant gets a verdict on
both against the baseline run of the same length.
Existing checkpoints (``--checkpoints NAME=PATH``) are scored the same way without training.

    .venv/bin/python -m bench.generalisation --iterations 3000 --temperatures 0.8 0.5 \
        --json runs/generalisation.json

Runs are kept under ``--work``: training is skipped when the run's checkpoint matches its configuration and
length, each evaluation when its JSON exists and is newer than the checkpoint (``--fresh`` redoes both).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import re
import subprocess
import sys
import time
from pathlib import Path

import yaml

from bench.cells import ROOT, machine, save

SHARED = ROOT.parent / "shared" / "data"
PY = sys.executable
log = logging.getLogger("bench.generalisation")

# chosen before any run (every sixth of the seventeen training subjects in the metadata's order, from the
# fourth): held out whole, so validation measures people the runs never saw
VALIDATION_SUBJECTS = ["S08", "S16", "S60"]
EXTRA_SUBJECTS = ["S10", "S11", "S14"]  # cmu-extra's training subjects (its test subject S13 is CMU's too)
EXTRA = "extra"  # data.mix: the cmu-extra mix (its path is --extra)
BONES = {"optim": {"bones": 0.3}, "model": {"proportions": "own"}}  # canonical proportions would undo them
NOISE = {"optim": {"observation_noise": 0.01, "drop_joints": 0.3}}
MIX = {"data": {"mix": EXTRA}}


def stack(*parts: dict) -> dict:
    """Overrides merged section by section (later parts win)."""
    out: dict = {}
    for part in parts:
        for section, keys in part.items():
            out[section] = {**out.get(section, {}), **keys}
    return out


# each variant is the shipped recipe (the residual target, canonical proportions) with these data / model /
# optim keys changed: the recipe's own choices one at a time (its ablation, on validation subjects, not
# test windows), then what is tried on top of it
VARIANTS = {
    "baseline": {},
    "target window": {"model": {"target": "window"}},
    "proportions own": {"model": {"proportions": "own"}},
    "target window, proportions own": {"model": {"target": "window", "proportions": "own"}},
    "eps prediction": {"model": {"prediction": "eps"}},
    "heading none": {"model": {"heading": "none"}},
    "no condition rows": {"model": {"condition_rows": False}},
    "root-relative": {"model": {"coordinates": "root_relative"}},
    "+extra": MIX,
    "+bones 0.3": BONES,
    "+tilt 5": {"optim": {"tilt": 5}},
    "+noise": NOISE,
    "+scale/speed": {"optim": {"scale": 0.1, "speed": 0.2}},
    "+depth 2": {"model": {"depth": 2}},
    "+width 192": {"model": {"width": 192}},
    "+extra+noise": stack(MIX, NOISE),
}
LABS = ("cmu", "other")
TABLE = ("ADE", "FDE", "ADE-M", "FDE-M", "E@0.5s-median", "E@1s-median", "E@2s-median")
KEPT = TABLE + ("MMADE", "MMFDE", "APD", "E@0.5s", "E@1s", "E@2s")  # what the JSON summary keeps of each eval
JUDGED = ("ADE", "ADE-M")


def parse(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(SHARED / "cmu" / "clips.npz"), help="CMU (trained on, validated on)")
    p.add_argument("--other", default=str(SHARED / "bandai-eval" / "clips.npz"),
                   help="another lab's motion: evaluation only, never trained on")
    p.add_argument("--other-subjects", nargs="+", help="of --other (default: its metadata's test split)")
    p.add_argument("--extra", default=str(SHARED / "cmu-extra" / "clips.npz"), help="the data.mix of '+extra'")
    p.add_argument("--iterations", type=int, default=3000)
    p.add_argument("--validation-subjects", nargs="+", default=VALIDATION_SUBJECTS)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--checkpoints", nargs="+", default=[], metavar="NAME=PATH",
                   help="also score these checkpoints, without training")
    p.add_argument("--temperatures", nargs="+", type=float, default=[0.8], help="trainer eval --temperature")
    p.add_argument("--max-windows", type=int, default=300,
                   help="of each lab: N windows evenly spaced over all of them (0: all)")
    p.add_argument("--samples", type=int, default=50, help="hypotheses K per window")
    p.add_argument("--train-threads", type=int, default=1, help="run.threads of each training run")
    p.add_argument("--eval-threads", type=int, help="trainer eval --threads (default: --train-threads)")
    p.add_argument("--tie", type=float, default=0.01, help="relative differences within this are ties")
    p.add_argument("--work", default="runs/generalisation")
    p.add_argument("--fresh", action="store_true")
    p.add_argument("--json")
    args = p.parse_args(argv)
    for key in ("data", "other", "extra"):
        setattr(args, key, str(Path(getattr(args, key)).resolve()))
    args.eval_threads = args.eval_threads or args.train_threads
    named = [c.partition("=") for c in args.checkpoints]
    bad = [c for c, (n, eq, path) in zip(args.checkpoints, named) if not (n and eq and path)]
    if bad:
        p.error(f"--checkpoints: expected NAME=PATH, got {bad[0]!r}")
    args.checkpoints = {n: str(Path(path).resolve()) for n, _, path in named}
    clash = set(args.checkpoints) & set(args.variants)
    if clash:
        p.error(f"--checkpoints: {min(clash)!r} is a variant's name")
    # the other lab's windows: its test split, or the named subjects (their own cache files)
    args.other_split = "test" if not args.other_subjects else \
        "subjects-" + hashlib.sha1(" ".join(args.other_subjects).encode()).hexdigest()[:8]
    return args


def variant_config(base: dict, name: str, args, here: Path) -> dict:
    """The shipped recipe with ``VARIANTS[name]``'s keys changed, run for ``--iterations`` into ``here`` and
    validated on the held-out subjects at the end (20 DDIM steps recorded as its sampling)."""
    over = VARIANTS[name]
    data = dict(base["data"], path=args.data, validation_subjects=args.validation_subjects, **over.get("data", {}))
    data.pop("validation_fraction", None)
    if data.get("mix") == EXTRA:
        data["mix"] = [{"path": args.extra, "weight": 0.2, "train_subjects": EXTRA_SUBJECTS}]
    return dict(base, data=data,
                model=dict(base["model"], **over.get("model", {})),
                optim=dict(base["optim"], iterations=args.iterations, **over.get("optim", {})),
                sampling=dict(base["sampling"], ddim_steps=20),
                run=dict(base["run"], out=str(here), validate_every=args.iterations, log_every=500,
                         threads=args.train_threads))


def _call(cmd: list[str], log_path: Path) -> str | None:
    """Runs ``cmd`` from the repository root, its output into ``log_path``; None, or the end of its log."""
    with open(log_path, "w") as out:
        rc = subprocess.run(cmd, check=False, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT).returncode
    if rc == 0:
        return None
    lines = log_path.read_text(errors="replace").strip().splitlines() or [""]
    return f"exit {rc}: " + re.sub(r"^\S+ \S+ [A-Z]+ [\w.]+: ", "", lines[-1])  # its last line, without the log prefix


def _info(ckpt: Path) -> dict | None:
    from edge.model.checkpoint import CheckpointError, load_checkpoint

    try:
        return load_checkpoint(ckpt).info
    except CheckpointError:
        return None


def train(name: str, args, base: dict, work: Path) -> tuple[Path, str | None]:
    """The variant's checkpoint, trained unless one of this configuration and length exists; and the error."""
    here = work / re.sub(r"[ /]", "", name).replace("+", "_")
    ckpt, spec = here / "model.safetensors", here / "train.yaml"
    text = yaml.safe_dump(variant_config(base, name, args, here), sort_keys=False)
    info = _info(ckpt) if ckpt.exists() else None
    if (not args.fresh and info and info.get("iterations") == args.iterations and spec.exists()
            and spec.read_text() == text):
        log.info("%s: trained before (%s)", name, ckpt)
        return ckpt, None
    here.mkdir(parents=True, exist_ok=True)
    spec.write_text(text)
    ckpt.unlink(missing_ok=True)
    log.info("%s: training %d iterations (log %s)", name, args.iterations, here / "train.log")
    t0 = time.time()
    error = _call([PY, "-m", "trainer.cli", "train", "--config", str(spec), "--no-resume"], here / "train.log")
    if error:
        log.error("%s: training failed: %s", name, error)
    else:
        log.info("%s: trained in %.1f min", name, (time.time() - t0) / 60)
    return ckpt, error


def _cached(score: Path, ckpt: Path) -> bool:
    """Whether ``score`` is an evaluation of ``ckpt`` as it is now."""
    if not score.exists() or score.stat().st_mtime < ckpt.stat().st_mtime:
        return False
    return json.loads(score.read_text())["config"]["checkpoint"] == str(ckpt)


def evaluate(ckpt: Path, here: Path, lab: str, split: str, temperature: float, args) -> tuple[dict | None, str | None]:
    """``trainer eval`` of ``ckpt`` on one lab at one temperature, cached in ``here``."""
    data = args.data if lab == "cmu" else args.other
    score = here / f"eval-{lab}-{split}-t{temperature:g}-w{args.max_windows}s-k{args.samples}.json"
    fresh = args.fresh or not _cached(score, ckpt)
    if fresh:
        cmd = [PY, "-m", "trainer.cli", "eval", "--checkpoint", str(ckpt), "--data", data, "--samples",
               str(args.samples), "--max-windows", str(args.max_windows), "--spread", "--temperature", f"{temperature:g}",
               "--threads", str(args.eval_threads), "--no-progress", "--json", str(score)]
        if lab == "cmu" and split == "validation":
            cmd += ["--subjects", "validation"]
        elif lab == "other" and args.other_subjects:
            cmd += ["--subjects", *args.other_subjects]
        score.unlink(missing_ok=True)
        error = _call(cmd, score.with_suffix(".log"))
        if error:
            return None, error
    r = json.loads(score.read_text())
    pick = lambda part: {k: r[part][k] for k in KEPT if k in r[part]}
    return {"windows": r["config"]["windows"], "subjects": r["config"]["subjects"], "model": pick("model"),
            "zero_velocity": pick("baseline"), "constant_velocity": pick("constant_velocity"),
            "seconds": r["seconds"]}, None


def score(ckpt: Path, here: Path, cmu_split: str, args) -> dict:
    """One run or checkpoint on both labs at every temperature (the evaluations cached in ``here``):
    ``{"labs": {lab: {"split", "scores": {temperature: summary}}}}``, with ``"error"`` where one failed."""
    row: dict = {"checkpoint": str(ckpt), "labs": {}}
    info = _info(ckpt) or {}
    minutes = info.get("minutes")
    row["iterations"], row["minutes"] = info.get("iterations"), None if minutes is None else round(minutes, 1)
    for lab in LABS:
        split = cmu_split if lab == "cmu" else args.other_split
        part = row["labs"][lab] = {"split": split, "scores": {}}
        for t in args.temperatures:
            summary, error = evaluate(ckpt, here, lab, split, t, args)
            if error:
                row["error"] = f"eval {lab} T {t:g}: {error}"
                log.error("%s: %s", ckpt, row["error"])
                return row
            part["scores"][f"{t:g}"] = summary
    return row


def lab_name(row: dict, lab: str, args) -> str:
    if lab == "cmu":
        return "CMU " + ("validation" if row["labs"]["cmu"]["split"] == "validation" else "test")
    return f"other lab ({Path(args.other).parent.name})"


def _cells(values: dict, zero: dict) -> str:
    out = []
    for k in TABLE:
        v, z = values.get(k), zero.get(k)
        out.append("-" if v is None else f"{v:.4f}" + (f" ({v / z:.2f}x)" if z else ""))
    return " | ".join(out)


def table(rows: dict, temperature: str, args) -> list[str]:
    """The markdown table at one temperature: each run on each lab (ratio to zero velocity of the same
    windows), then zero velocity and constant velocity on each lab's windows."""
    lines = [f"| run | lab | windows | {' | '.join(TABLE)} |", "|---|---|---:|" + "---:|" * len(TABLE)]
    trivial: dict = {}
    for name, row in rows.items():
        if "error" in row:
            lines.append(f"| {name} | failed: {row['error'][:240].replace('|', '/')} |" + " |" * (len(TABLE) + 1))
            continue
        for lab in LABS:
            s = row["labs"][lab]["scores"][temperature]
            where = lab_name(row, lab, args)
            trivial.setdefault((where, s["windows"]), s)
            lines.append(f"| {name} | {where} | {s['windows']} | {_cells(s['model'], s['zero_velocity'])} |")
    for who, key in (("zero velocity", "zero_velocity"), ("constant velocity", "constant_velocity")):
        for (where, windows), s in trivial.items():
            lines.append(f"| {who} | {where} | {windows} | {_cells(s[key], s['zero_velocity'])} |")
    return lines


def judge(row: dict, ref: dict, temperature: str, tie: float) -> str:
    """``row`` against ``ref`` on both labs at one temperature, by ADE and ADE-M: "wins both", "wins CMU,
    loses other lab", ... A lab is won when one metric wins and neither loses, lost the other way round,
    "mixed" when one wins and the other loses, tied when both are within ``tie``."""
    words, ratios = [], []
    for lab in LABS:
        mine = row["labs"][lab]["scores"][temperature]["model"]
        theirs = ref["labs"][lab]["scores"][temperature]["model"]
        ratio = {k: mine[k] / theirs[k] for k in JUDGED}
        signs = {"wins" if r < 1 - tie else "loses" if r > 1 + tie else "ties" for r in ratio.values()}
        if len(signs) > 1:
            signs.discard("ties")
        words.append(signs.pop() if len(signs) == 1 else "mixed on")
        ratios.append(", ".join(f"{k} {ratio[k]:.3f}x" for k in JUDGED))
    (a, b), (cmu, other) = words, ("CMU", "other lab")
    head = f"{a} both" if a == b and a != "mixed on" else f"{a} {cmu}, {b} {other}"
    return f"{head} ({cmu} {ratios[0]}; {other} {ratios[1]})"


def verdicts(rows: dict, args) -> dict:
    """Each trained variant against the baseline run of the same length."""
    out: dict = {}
    for name in args.variants:
        row = rows.get(name)
        if name == "baseline" or row is None or "error" in row:
            continue
        ref = rows.get("baseline")
        if ref is None or "error" in ref:
            continue
        out.setdefault(name, {})["baseline"] = {t: judge(row, ref, t, args.tie) for t in map("{:g}".format,
                                                                                        args.temperatures)}
    return out


def report(rows: dict, judged: dict, args, where: dict) -> None:
    """The tables (one per temperature) and one verdict line per variant, on stdout."""
    windows = f"at most {args.max_windows}" if args.max_windows else "all"
    changes = " with uncommitted changes" if where["uncommitted_changes"] else ""
    other = ", ".join(args.other_subjects) if args.other_subjects else "its test split"
    print(f"\n{args.iterations} iterations per run (train threads {args.train_threads}), sampled with 20 DDIM "
          f"steps (checkpoints: their own sampling); K = {args.samples}, {windows} windows per lab; CMU "
          f"validation: {', '.join(args.validation_subjects)} held out; other lab: "
          f"{other}; commit {where['commit']}{changes}; "
          f"{where['cpu']}, {where['cpu_count']} CPUs. In brackets: the ratio to zero velocity of the same windows.")
    for t in map("{:g}".format, args.temperatures):
        print(f"\ntemperature {t}\n")
        print("\n".join(table(rows, t, args)))
    if judged:
        print(f"\nverdicts (ADE and ADE-M on each lab; within {100 * args.tie:g}% is a tie):")
    for name, refs in judged.items():
        print(f"- {name}: " + "; ".join(f"at T {t}: " + "; ".join(f"vs {ref} {by_t[t]}" for ref, by_t in refs.items())
                                         for t in map("{:g}".format, args.temperatures)))
    if args.variants and ("baseline" not in rows or "error" in rows["baseline"]):
        print("\nno verdicts against the baseline: the baseline run is not among the scored runs")


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    args = parse(argv)
    work = (ROOT / args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    base = yaml.safe_load((ROOT / "configs" / "train-cmu.yaml").read_text())
    rows: dict = {}
    for name in args.variants:
        ckpt, error = train(name, args, base, work)
        rows[name] = {"error": f"train: {error}", "overrides": VARIANTS[name]} if error else \
            dict(score(ckpt, ckpt.parent, "validation", args), overrides=VARIANTS[name])
    for name, path in args.checkpoints.items():
        info = _info(Path(path))
        if info is None:
            rows[name] = {"error": f"{path}: not a readable checkpoint"}
            continue
        here = work / "checkpoints" / re.sub(r"[^A-Za-z0-9._-]", "_", name)
        here.mkdir(parents=True, exist_ok=True)
        # CMU's held-out people where the checkpoint records them, else the metadata's test subjects
        rows[name] = score(Path(path), here, "validation" if info.get("validation_clips") else "test", args)
    judged = verdicts(rows, args)
    where = machine()
    report(rows, judged, args, where)
    save(args.json, {
        "iterations": args.iterations, "validation_subjects": args.validation_subjects, "data": args.data,
        "other": args.other, "other_subjects": args.other_subjects, "temperatures": args.temperatures,
        "max_windows": args.max_windows, "samples": args.samples, "train_threads": args.train_threads,
        "tie": args.tie, "runs": rows, "verdicts": judged}, "bench.generalisation", argv)
    return 1 if any("error" in r for r in rows.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
