"""The adaptation walk-through with the shipped models: a cell's sessions recorded through the real pipeline,
imported, the teacher fine-tuned, distilled, calibrated, compared against the shipped student (on the
cell's held-out session and on the CMU test subjects the cell did not use), and swapped into a running
``edge-predict`` while frames stream at 120 Hz. Every step is the command a user runs; each is skipped
when its output exists (``--fresh`` redoes them).

The cell: one CMU test subject the shipped model never saw (``--subject``, default S05, dance), each of
its clips dealt by name, three to the training session, one to the validation session, one to the
held-out (test) session, repeating; each session played through ``edge-replay`` with dropped joints and
noise, as a mocap system would deliver it.

The recipe is chosen on validation data only: each candidate in ``RECIPES`` (a fine-tune of the shipped
teacher, distilled into the serving student) is compared with the serving student on the cell's
validation session and on the shipped teacher's CMU validation clips (which no fine-tune mixes in and no
distillation samples); the one within ``--cmu-tolerance`` on CMU with the best ADE on the cell's
validation session goes on to the test comparisons and the swap.

    .venv/bin/python -m bench.adaptation --cmu ../shared/data/cmu/clips.npz --work runs/adaptation [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from bench.cells import EDGE_REPLAY, ROOT, edge_predict, free_port, save

PY = sys.executable
# The student the adaptation starts from and is gated against: the shipped default, whose teacher held out the
# CMU people the gate's CMU part is scored on (leave-subjects-out).
SHIPPED = ROOT / "edge" / "assets" / "transfusion-cmu.safetensors"
TEACHER = ROOT / "edge" / "assets" / "transfusion-cmu-teacher.safetensors"


def step(name: str, done: Path, fresh: bool) -> bool:
    if done.exists() and not fresh:
        print(f"== {name}: done before ({done})", flush=True)
        return False
    print(f"== {name}", flush=True)
    return True


def sh(*cmd, **kw) -> subprocess.CompletedProcess:
    t0 = time.time()
    r = subprocess.run([str(c) for c in cmd], cwd=ROOT, check=True, **kw)
    print(f"   ({time.time() - t0:.0f} s) {' '.join(str(c) for c in cmd)[:160]}", flush=True)
    return r


# Candidate recipes, fixed before either is measured: configs/finetune-cell.yaml's (lr 1e-4, half of every batch
# from CMU) and a gentler fine-tune (half that learning rate, three quarters of every batch from CMU). Both are
# distilled into the serving student (student_init), not into a fresh one.
RECIPES = {
    "lr1e-4-cmu0.5": {"lr": 1.0e-4, "cmu_weight": 0.5},
    "lr5e-5-cmu0.75": {"lr": 5.0e-5, "cmu_weight": 0.75},
}


SESSION_OF_CLIP = ("train", "train", "train", "validation", "heldout")  # by clip, in name order, repeating


def sessions(cmu: Path, subject: str, work: Path) -> dict[str, Path]:
    """The subject's clips dealt, in name order, three to the training session, one to the validation session
    and one to the held-out session, repeating (whole clips: a clip cut in three would leave pieces shorter
    than a window)."""
    with np.load(cmu, allow_pickle=True) as d:
        clips = d["positions_3d"].item()[subject]
    meta = json.loads((cmu.parent / "meta.json").read_text())
    out = {}
    for name in ("train", "validation", "heldout"):
        part = {c: clips[c] for i, c in enumerate(sorted(clips)) if SESSION_OF_CLIP[i % len(SESSION_OF_CLIP)] == name}
        path = work / f"session-{name}.npz"
        np.savez(path, positions_3d=np.array({subject: part}, dtype=object))
        m = dict(meta, split={"train": [subject], "test": []})
        path.with_suffix(".meta.json").write_text(json.dumps(m))
        out[name] = path
    return out


def record(session: Path, subject: str, folder: Path, port: int) -> None:
    cfg = folder.parent / f"record-{folder.name}.yaml"
    cfg.write_text(f"""zenoh: {{listen: ["tcp/127.0.0.1:{port}"]}}
source: {{kind: zenoh}}
predictor: {{checkpoint: {SHIPPED}, hypotheses: 20}}
recording: {{folder: {folder}}}
log: {{status_line: false}}
""")
    edge = edge_predict(cfg, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    time.sleep(6)
    sh(*EDGE_REPLAY, session, "--subject", subject, "--rate", "120", "--drop-joints", "0.03",
       "--noise", "0.003", "--connect", f"tcp/127.0.0.1:{port}", "--seed", "1")
    time.sleep(1.0)
    edge.send_signal(signal.SIGTERM)
    edge.wait(60)


def pause(frames: np.ndarray, t0: float, t1: float) -> float:
    """The longest time without a frame between ``t0`` and ``t1`` (frames' arrival times, sorted)."""
    inside = frames[(frames > t0) & (frames < t1)]
    return float(np.diff(np.concatenate([[t0], inside, [t1]])).max())


def swap_check(work: Path, student: Path, port: int) -> dict:
    """The held-out session streamed at 120 Hz into edge-predict serving the shipped student; 6 s in, the new
    student replaces the configured file. From what a subscriber received and the predictor's status:
    the switch, the longest gap between predictions, resets, frames accepted."""
    import os
    import threading

    from edge import messages
    from edge.io.zenoh_session import open_peer
    from edge.recording.loaders import load_mcap_frames

    model = work / "serving.safetensors"
    shutil.copyfile(SHIPPED, model)
    folder = work / "swap-rec"
    shutil.rmtree(folder, ignore_errors=True)
    cfg = work / "swap.yaml"
    cfg.write_text(f"""zenoh: {{listen: ["tcp/127.0.0.1:{port}"]}}
source: {{kind: zenoh}}
predictor: {{checkpoint: {model}, hypotheses: 50, rate_hz: 10}}
recording: {{folder: {folder}}}
log: {{status_line: false}}
""")
    edge = edge_predict(cfg, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in edge.stdout:
        lines.append(line)
        if "running: SIGHUP loads" in line:
            break
    threading.Thread(target=lambda: lines.extend(edge.stdout), daemon=True).start()
    session = open_peer([f"tcp/127.0.0.1:{port}"])
    got, statuses = [], []
    subs = [session.declare_subscriber("hrc/cell1/prediction/*", lambda s: got.append(
                (time.time(), messages.decode(s.payload.to_bytes(), messages.PREDICTION).model))),
            session.declare_subscriber("hrc/cell1/predictor/status", lambda s: statuses.append(
                messages.decode(s.payload.to_bytes(), messages.PREDICTOR_STATUS)))]
    replay = subprocess.Popen([*EDGE_REPLAY, str(work / "session-heldout.npz"), "--subject", "S05",
                               "--rate", "120", "--connect", f"tcp/127.0.0.1:{port}"], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(6.0)
    shutil.copyfile(student, f"{model}.new")
    os.replace(f"{model}.new", model)
    replaced = time.time()
    replay.wait(300)
    time.sleep(2.0)
    edge.send_signal(signal.SIGTERM)
    edge.wait(60)
    for s in subs:
        s.undeclare()
    session.close()
    # when the predictor received each frame (the recording's log times; the same clock as ``got``'s)
    frames = np.array(sorted(t for f in sorted(folder.glob("*.mcap")) for t, _, _ in load_mcap_frames(f))) / 1e9
    models = [m for _, m in got]
    switch = next(i for i, m in enumerate(models) if m != models[0])
    times = np.array([t for t, _ in got])
    # the replay pauses 1 s between clips (no frames, the track resets): gaps there are the input's, so the
    # gap that counts is the one at the switch, and the predictions in the 3 s around it
    gaps = np.diff(times)
    near = (times[1:] > replaced - 1.5) & (times[1:] < replaced + 1.5)
    last = statuses[-1]
    faults = dict(zip(last.fault_kinds, (int(c) for c in last.fault_counts)))
    return {"predictions": len(models), "switched_at_prediction": switch, "models": sorted(set(models)),
            "switches": int(sum(a != b for a, b in zip(models, models[1:]))),
            "gap_at_the_switch_s": float(times[switch] - times[switch - 1]),
            # the input's own pause in that gap (the replay's between two clips), if the switch fell after one
            "frames_paused_before_the_switch_s": pause(frames, times[switch - 1], times[switch]),
            "longest_gap_within_1.5_s_of_the_replacement_s": float(gaps[near].max()), "prediction_period_s": 0.1,
            "file_replaced_to_first_new_prediction_s": float(times[switch] - replaced),
            "frames_received": int(last.frames_received), "frames_accepted": int(last.frames_accepted),
            "faults": faults, "model_swaps": int(last.model_swaps),
            "track_events": [ln.split("edge.pipeline.tracks: ", 1)[1].strip() for ln in lines if "edge.pipeline.tracks: " in ln][:40]}


def cmu_validation(cmu: Path, teacher: Path, out: Path) -> Path:
    """The shipped teacher's held-out CMU validation clips as a dataset of their own (its test split)."""
    from edge.model.checkpoint import load_checkpoint

    held = load_checkpoint(teacher).info["validation_clips"]
    with np.load(cmu, allow_pickle=True) as d:
        clips = d["positions_3d"].item()
    picked: dict = {}
    for sc in held:
        s, c = sc.split("/", 1)
        picked.setdefault(s, {})[c] = clips[s][c]
    np.savez(out, positions_3d=np.array(picked, dtype=object))
    meta = json.loads((cmu.parent / "meta.json").read_text())
    out.with_suffix(".meta.json").write_text(json.dumps(dict(meta, split={"train": [], "test": sorted(picked)})))
    return out


def candidate(name: str, recipe: dict, work: Path, cmu: Path, cell: Path, args) -> Path:
    """Fine-tune the shipped teacher by ``recipe`` and distil it into the serving student; the student's path."""
    here = work / "candidates" / name
    here.mkdir(parents=True, exist_ok=True)
    teacher = here / "teacher" / "model.safetensors"
    if step(f"{name}: fine-tune the shipped teacher (lr {recipe['lr']}, CMU weight {recipe['cmu_weight']})", teacher,
            args.fresh):
        cfg = here / "finetune.yaml"
        text = yaml.safe_load((ROOT / "configs" / "finetune-cell.yaml").read_text())  # the recipe, with this
        text["data"]["path"] = str(cell)  # candidate's learning rate and CMU share
        text["data"]["mix"] = [{"path": str(cmu), "weight": recipe["cmu_weight"]}]
        text["optim"].update(iterations=args.finetune_iterations, lr=recipe["lr"])
        text["run"].update(init_from=str(TEACHER), out=str(here / "teacher"))
        cfg.write_text(yaml.safe_dump(text, sort_keys=False))
        sh(PY, "-m", "trainer.cli", "train", "--config", cfg, "--no-resume")
    student = here / "student" / "model.safetensors"
    if step(f"{name}: distil it into the serving student (pairs from CMU's and the cell's training data)", student,
            args.fresh):
        cfg = here / "distill.yaml"
        text = yaml.safe_load((ROOT / "configs" / "distill-cell.yaml").read_text())
        text.update(teacher=str(teacher), student_init=str(SHIPPED), data=str(cmu), extra_data=[str(cell)],
                    iterations=args.distill_iterations, out=str(here / "student"))
        cfg.write_text(yaml.safe_dump(text, sort_keys=False))
        sh(PY, "-m", "trainer.cli", "distill", "--config", cfg)
    return student


def choose(work: Path, students: dict[str, Path], cell: Path, cell_validation: str, cmu_val: Path, args) -> str:
    """Each candidate against the serving student on validation data only; the choice and why."""
    rows = {}
    for name, student in students.items():
        out = work / "candidates" / name / "compare-validation.json"
        if step(f"{name}: compare on the cell's validation session and CMU's validation clips", out, args.fresh):
            from trainer.compare import compare, write_json

            cell_part = compare(str(SHIPPED), str(student), [str(cell)], seeds=args.seeds,
                                subjects=[cell_validation])
            cmu_part = compare(str(SHIPPED), str(student), [str(cmu_val)], seeds=args.seeds,
                               requirements={m: args.cmu_tolerance for m in ("ADE", "FDE", "MMADE", "MMFDE")})
            write_json({"cell_validation": cell_part, "cmu_validation": cmu_part}, str(out))
        r = json.loads(out.read_text())
        cell_m = next(iter(r["cell_validation"]["datasets"].values()))["metrics"]
        cmu_m = next(iter(r["cmu_validation"]["datasets"].values()))["metrics"]
        rows[name] = {"cell_validation_ade": cell_m["ADE"]["new"], "cell_validation_ade_change": cell_m["ADE"]["change"],
                      "cell_validation_verdict": cell_m["ADE"]["verdict"],
                      "cmu_validation": {k: cmu_m[k]["change"] for k in ("ADE", "FDE", "MMADE", "MMFDE", "ADE-M")},
                      "within_cmu_tolerance": not r["cmu_validation"]["refusals"]}
    ok = [n for n, r in rows.items() if r["within_cmu_tolerance"] and r["cell_validation_verdict"] == "better"]
    chosen = min(ok or rows, key=lambda n: rows[n]["cell_validation_ade"] if ok else
                 max(float(v.rstrip("%")) for v in rows[n]["cmu_validation"].values()))
    (work / "choice.json").write_text(json.dumps({"candidates": rows, "chosen": chosen, "rule": (
        f"within {args.cmu_tolerance:.0%} of the serving student on CMU's validation clips (ADE, FDE, MMADE, MMFDE) "
        "and better on the cell's validation session beyond the seed spread, the best cell validation ADE; "
        "if none: the one that loses least on CMU")}, indent=2) + "\n")
    for n, r in rows.items():
        print(f"   {n:14s} cell validation ADE {r['cell_validation_ade_change']} ({r['cell_validation_verdict']}); "
              f"CMU validation {r['cmu_validation']}")
    print(f"   chosen: {chosen}" + ("" if ok else " (none met the rule: the one that loses least on CMU)"))
    return chosen


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cmu", default=str(ROOT.parent / "shared" / "data" / "cmu" / "clips.npz"))
    p.add_argument("--subject", default="S05")
    p.add_argument("--work", default="runs/adaptation")
    p.add_argument("--finetune-iterations", type=int, default=1500)
    p.add_argument("--distill-iterations", type=int, default=2000)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--cmu-tolerance", type=float, default=0.02,
                   help="how much worse than the serving student a candidate may be on CMU's validation clips")
    p.add_argument("--recipes", nargs="+", default=list(RECIPES), choices=list(RECIPES))
    p.add_argument("--fresh", action="store_true")
    p.add_argument("--json", help="write the choice, the comparisons and the swap here")
    args = p.parse_args(argv)

    work = (ROOT / args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    cmu = Path(args.cmu).resolve()
    rec = work / "recordings"
    if step("record three sessions through edge-predict", rec / "done", args.fresh):
        shutil.rmtree(rec, ignore_errors=True)
        rec.mkdir()
        for name, path in sessions(cmu, args.subject, work).items():
            record(path, args.subject, rec / name, free_port())
            time.sleep(1.1)
        (rec / "done").write_text("")
    cell = work / "cell.npz"
    session_of = {name: sorted((rec / name).glob("*.mcap"))[0].stem.rsplit("-", 1)[0]
                  for name in ("validation", "heldout")}
    if step("import", cell, args.fresh):
        sh(PY, "-m", "trainer.cli", "import-recordings", rec, "--out", cell, "--validation", session_of["validation"],
           "--test", session_of["heldout"], "--report", work / "quality.json")
    cmu_val = work / "cmu-validation.npz"
    if step("the shipped teacher's CMU validation clips", cmu_val, args.fresh):
        cmu_validation(cmu, TEACHER, cmu_val)
    students = {name: candidate(name, RECIPES[name], work, cmu, cell, args) for name in args.recipes}
    chosen = choose(work, students, cell, session_of["validation"], cmu_val, args)
    student = work / "student" / "model.safetensors"
    if step(f"the chosen recipe ({chosen}): calibrate its student", student, args.fresh):
        student.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(students[chosen], student)
        # the envelope, on the original model's CMU validation clips (observations the cell did not add)
        subjects = json.loads(cmu_val.with_suffix(".meta.json").read_text())["split"]["test"]
        sh(PY, "-m", "trainer.cli", "calibrate", "--checkpoint", student, "--data", cmu_val, "--subjects", *subjects,
           "--max-windows", "400")
    others = [s for s in json.loads((cmu.parent / "meta.json").read_text())["split"]["test"] if s != args.subject]
    for name, data, extra in (("the cell's held-out session", cell, []),
                              (f"the CMU test subjects but {args.subject}", cmu, [
                                  "--subjects", *others, "--require",  # within --cmu-tolerance on CMU
                                  *(f"{m}={args.cmu_tolerance:.0%}" for m in ("ADE", "FDE", "MMADE", "MMFDE"))])):
        out = work / f"compare-{'cell' if data == cell else 'cmu'}.json"
        if step(f"compare on {name}", out, args.fresh):
            r = subprocess.run([PY, "-m", "trainer.cli", "compare", str(SHIPPED), str(student), "--data", str(data),
                                "--seeds", str(args.seeds), "--json", str(out), *extra], cwd=ROOT)
            print(f"   exit {r.returncode} ({'promote' if r.returncode == 0 else 'refused'})")
    swap = work / "swap.json"
    if step("swap the new student into a running edge-predict while frames stream at 120 Hz", swap, args.fresh):
        swap.write_text(json.dumps(swap_check(work, student, free_port()), indent=2) + "\n")
    print("\nhot swap:", swap.read_text())
    for name in ("cell", "cmu"):
        out = work / f"compare-{name}.json"
        if out.exists():
            r = json.loads(out.read_text())
            for path, d in r["datasets"].items():
                print(f"\n{Path(path).name} ({d['windows']} windows of {', '.join(d['subjects'])}): verdict "
                      f"{r['verdict']}")
                for k, m in d["metrics"].items():
                    print(f"  {k:14s} {m['old']:.4f} -> {m['new']:.4f} {m['change']:>8s}  spread {m['seed_spread']:.4f}"
                          f"  {m['verdict']}")
                for refusal in r["refusals"]:
                    print(f"  refused: {refusal}")
    save(args.json, summary(work, args), "bench.adaptation", argv)
    return 0


def summary(work: Path, args) -> dict:
    """What the walk-through's files in ``work`` say: the cell's data, the choice of recipe, the comparisons on
    the held-out session and on CMU, and the swap."""
    def read(name: str):
        path = work / name
        return json.loads(path.read_text()) if path.exists() else None

    return {"subject": args.subject, "finetune_iterations": args.finetune_iterations,
            "distill_iterations": args.distill_iterations, "seeds": args.seeds, "cmu_tolerance": args.cmu_tolerance,
            "recipes": {name: RECIPES[name] for name in args.recipes}, "quality": read("quality.json"),
            "choice": read("choice.json"), "compare_cell": read("compare-cell.json"),
            "compare_cmu": read("compare-cmu.json"), "swap": read("swap.json")}


if __name__ == "__main__":
    sys.exit(main())
