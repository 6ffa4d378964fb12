"""The adaptation walk-through with the shipped models: a cell's sessions recorded through the real pipeline,
imported, the teacher fine-tuned, distilled, calibrated, compared against the shipped student (on the
cell's held-out session and on the CMU test subjects the cell did not use), and swapped into a running
``edge-predict`` while frames stream at 120 Hz. Every step is the command a user runs; each is skipped
when its output exists (``--fresh`` redoes them).

The cell: one CMU test subject the shipped model never saw (``--subject``, default S05, dance), each of
its clips cut in time: the first 70% played as the training session, the rest as the held-out session,
through ``edge-replay`` with dropped joints and noise, as a mocap system would deliver them.

    .venv/bin/python bench/adaptation.py --cmu ../shared/data/cmu/clips.npz --work runs/adaptation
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PY = sys.executable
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


def sessions(cmu: Path, subject: str, work: Path, cut: float) -> dict[str, Path]:
    with np.load(cmu, allow_pickle=True) as d:
        clips = d["positions_3d"].item()[subject]
    meta = json.loads((cmu.parent / "meta.json").read_text())
    out = {}
    for name, part in (("train", lambda c: c[: int(len(c) * cut)]), ("heldout", lambda c: c[int(len(c) * cut):])):
        path = work / f"session-{name}.npz"
        np.savez(path, positions_3d=np.array({subject: {k: part(v) for k, v in clips.items()}}, dtype=object))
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
    edge = subprocess.Popen([PY, "-m", "edge.cli", "--config", str(cfg)], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)
    time.sleep(6)
    sh(PY, "-m", "edge.replay", session, "--subject", subject, "--rate", "120", "--drop-joints", "0.03",
       "--noise", "0.003", "--connect", f"tcp/127.0.0.1:{port}", "--seed", "1")
    time.sleep(1.0)
    edge.send_signal(signal.SIGTERM)
    edge.wait(60)


def swap_check(work: Path, student: Path, port: int) -> dict:
    """The held-out session streamed at 120 Hz into edge-predict serving the shipped student; 6 s in, the new
    student replaces the configured file. From what a subscriber received and the predictor's status:
    the switch, the longest gap between predictions, resets, frames accepted."""
    import os
    import threading


    from edge import messages
    from edge.session import open_peer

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
    edge = subprocess.Popen([PY, "-m", "edge.cli", "--config", str(cfg)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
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
    replay = subprocess.Popen([PY, "-m", "edge.replay", str(work / "session-heldout.npz"), "--subject", "S05",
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
            "longest_gap_within_1.5_s_of_the_replacement_s": float(gaps[near].max()), "prediction_period_s": 0.1,
            "file_replaced_to_first_new_prediction_s": float(times[switch] - replaced),
            "frames_received": int(last.frames_received), "frames_accepted": int(last.frames_accepted),
            "faults": faults, "model_swaps": int(last.model_swaps),
            "track_events": [ln.split("edge.tracks: ", 1)[1].strip() for ln in lines if "edge.tracks: " in ln][:40]}


def merged(cmu: Path, cell: Path, out: Path) -> None:
    """CMU's training subjects and the cell's sessions in one dataset (the student learns from both)."""
    with np.load(cmu, allow_pickle=True) as d:
        a = d["positions_3d"].item()
    with np.load(cell, allow_pickle=True) as d:
        b = d["positions_3d"].item()
    meta = json.loads((cmu.parent / "meta.json").read_text())
    cell_meta = json.loads(cell.with_suffix(".meta.json").read_text()) if cell.with_suffix(".meta.json").exists() \
        else json.loads((cell.parent / "meta.json").read_text())
    train = list(meta["split"]["train"]) + list(cell_meta["split"]["train"])
    np.savez(out, positions_3d=np.array({**{s: a[s] for s in meta["split"]["train"]}, **b}, dtype=object))
    out.with_suffix(".meta.json").write_text(json.dumps(dict(meta, split={"train": train, "test": []})))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cmu", default=str(ROOT.parent / "shared" / "data" / "cmu" / "clips.npz"))
    p.add_argument("--subject", default="S05")
    p.add_argument("--cut", type=float, default=0.7)
    p.add_argument("--work", default="runs/adaptation")
    p.add_argument("--finetune-iterations", type=int, default=1500)
    p.add_argument("--distill-iterations", type=int, default=2000)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--fresh", action="store_true")
    args = p.parse_args(argv)
    from tests.zenoh_util import free_port

    work = (ROOT / args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    cmu = Path(args.cmu).resolve()
    rec = work / "recordings"
    if step("record two sessions through edge-predict", rec / "done", args.fresh):
        shutil.rmtree(rec, ignore_errors=True)
        rec.mkdir()
        for name, path in sessions(cmu, args.subject, work, args.cut).items():
            record(path, args.subject, rec / name, free_port())
            time.sleep(1.1)
        (rec / "done").write_text("")
    cell = work / "cell.npz"
    if step("import", cell, args.fresh):
        heldout = sorted((rec / "heldout").glob("*.mcap"))[0].stem.rsplit("-", 1)[0]
        sh(PY, "-m", "trainer.cli", "import-recordings", rec, "--out", cell, "--test", heldout, "--report",
           work / "quality.json")
    teacher = work / "teacher" / "model.safetensors"
    if step("fine-tune the shipped teacher", teacher, args.fresh):
        cfg = work / "finetune.yaml"
        text = (ROOT / "configs" / "finetune-cell.yaml").read_text()
        text = text.replace("path: ../runs/cell.npz", f"path: {cell}")
        text = text.replace("../../shared/data/cmu/clips.npz", str(cmu))
        text = text.replace("../edge/assets/transfusion-cmu-teacher.safetensors", str(TEACHER))
        text = text.replace("iterations: 3000", f"iterations: {args.finetune_iterations}")
        text = text.replace("out: runs/cell-teacher", f"out: {work / 'teacher'}")
        cfg.write_text(text)
        sh(PY, "-m", "trainer.cli", "train", "--config", cfg, "--no-resume")
    student = work / "student" / "model.safetensors"
    if step("distil it (pairs from CMU's training subjects and the cell's training session)", student, args.fresh):
        mix = work / "distill-data.npz"
        merged(cmu, cell, mix)
        cfg = work / "distill.yaml"
        text = (ROOT / "configs" / "distill-cmu.yaml").read_text()
        text = text.replace("teacher: ../runs/cmu/model.safetensors", f"teacher: {teacher}")
        text = text.replace("data: ../../shared/data/cmu/clips.npz", f"data: {mix}")
        text = text.replace("iterations: 4000", f"iterations: {args.distill_iterations}")
        text = text.replace("out: runs/student", f"out: {work / 'student'}")
        train = json.loads(mix.with_suffix(".meta.json").read_text())["split"]["train"]
        text += f"train_subjects: {json.dumps(train)}\nmeta: {mix.with_suffix('.meta.json')}\n"
        cfg.write_text(text)
        sh(PY, "-m", "trainer.cli", "distill", "--config", cfg)
        # the envelope, on the original model's held-out CMU subjects' clips (observations the cell did not add)
        sh(PY, "-m", "trainer.cli", "calibrate", "--checkpoint", student, "--data", cmu, "--subjects", "S01", "S07",
           "S16", "S60", "S61", "--max-windows", "400")
    others = [s for s in json.loads((cmu.parent / "meta.json").read_text())["split"]["test"] if s != args.subject]
    for name, data, extra in (("the cell's held-out session", cell, []),
                              (f"the CMU test subjects but {args.subject}", cmu, ["--subjects", *others])):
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
