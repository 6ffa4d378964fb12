"""Speed and separation monitoring: the human's share of the protective separation distance, ISO's against the
calibrated occupied space's, on CMU test windows.

ISO/TS 15066 (5.5.4) sums the protective separation distance as ``S_h + S_r + S_s + C + Z``; the human's
contribution ``S_h`` is the distance the person may travel while the robot reacts and stops, ``v_h (T_r + T_s)``
with ``v_h`` = 1.6 m/s (ISO 13855). Here the same contribution is read from the prediction instead: the bone
capsules (:func:`edge.pipeline.capsules.bone_capsules`, without the limb radius: the body's own thickness is
``C``'s in both) of every future frame up to ``T = T_r + T_s``, as a cell publishes them at each level: the
windows in order through the edge's envelope (:class:`trainer.stream.StreamedCell`: the online adaptation and
the safety net learning from each truth), one cell per level and mode. A window's
``S_h`` is the farthest any capsule reaches from the same bone in the newest observed pose (per bone
``max(|mean - last|)`` over its two joints plus its radius), so every point of the predicted space lies within
``S_h`` of the current body.

Per stopping time and approach: the separation each requires (``S_h``: ISO's constant; the prediction's mean,
95th percentile and largest over the windows) and how often the true person went beyond it: ``beyond`` (a true
joint, at a frame up to ``T``, further from its newest observed position than ``S_h``) and, for the prediction,
``outside`` (a true joint outside its bones' capsules at such a frame: the space itself, not its radius)::

    .venv/bin/python -m bench.separation --data ../shared/data/cmu/clips.npz

Beside it, the capsules' own coverage at 0.5 / 1 / 1.5 / 2 s (``capsules`` in the JSON), per level and mode: how
often a true bone (the segment between its two true joints) lay inside its capsule without the limb radius, per
bone (the share of the bones, and each bone's own: ``each_bone``, named by its child joint) and for the whole
body (every bone of the frame at once): what the capsules promise (docs/planning.md) measured.

``--live`` measures the same live, on a replayed cell: ``edge-predict`` (a process of its own, the shipped model,
``--samples`` hypotheses at ``--rate`` per second, recording every prediction in full) replays a test subject's
clips (``--replay``, by default the shipped clips of S02, a CMU test subject) for ``--seconds`` at each of
``--levels`` (``predictor.coverage``, the first of ``--modes`` as ``predictor.envelope``); the recording then gives each published prediction (its envelope and
capsules) and the replayed frames that came after it (the truth)::

    .venv/bin/python -m bench.separation --live --seconds 150 --json bench/results/separation-live.json
"""

from __future__ import annotations

import argparse
import logging
import signal
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from bench.cells import ROOT, edge_predict, free_port, save
from edge.model.calibration import checkpoint_calibration
from edge.model.checkpoint import load_checkpoint
from edge.model.predictor import MotionPredictor, SamplingConfig
from edge.pipeline.capsules import bone_capsules, bones
from trainer.evaluate import select_windows
from trainer.stream import StreamedCell

log = logging.getLogger("bench.separation")
HUMAN_SPEED = 1.6  # m/s, ISO 13855's approach speed of the body
COVERAGE_AT = (0.5, 1.0, 1.5, 2.0)  # s: where the capsules' coverage is read


def segment_distance(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points ``x`` from segments ``a``-``b`` (``[..., 3]`` each) -> ``[...]``."""
    ab = b - a
    t = np.clip(((x - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(x - (a + t[..., None] * ab), axis=-1)


def bones_inside(mean, radius, truth, parents) -> tuple[np.ndarray, np.ndarray]:
    """Frames of an envelope (``mean`` ``[F, J, 3]``, ``radius`` ``[F, J]``) and the truth ``[F, J, 3]`` -> (whether
    each true bone lies inside its capsule, without the limb radius, ``[F, B]``; the capsules' radius ``[F, B]``).
    A segment lies in a capsule (convex) when both its ends do."""
    p, c = bones(parents)
    a, b, r = bone_capsules(mean, radius, parents, np.zeros(len(parents), np.float32))  # [F, B, 3], [F, B]
    return (segment_distance(truth[:, p], a, b) <= r) & (segment_distance(truth[:, c], a, b) <= r), r


def window_figures(mean, radius, last, truth, parents, frames: int) -> tuple[float, float, bool]:
    """One window's first ``frames`` future frames -> (the prediction's ``S_h``, the truth's farthest travel,
    whether a true joint left its bones' capsules)."""
    mean, radius, truth = mean[:frames], radius[:frames], truth[:frames]
    p, c = bones(parents)
    inside, r = bones_inside(mean, radius, truth, parents)
    moved = np.linalg.norm(mean - last, axis=-1)  # [F, J]
    reach = float((np.maximum(moved[:, p], moved[:, c]) + r).max())
    travel = float(np.linalg.norm(truth - last, axis=-1).max())
    return reach, travel, not bool(inside.all())


def capsule_coverage(mean, radius, truth, parents, frames) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At future frames ``frames``: (the share of the bones whose true segment lies inside its capsule, without
    the limb radius; whether every bone does) ``[len(frames)]`` each, and each bone's ``[len(frames), B]``."""
    inside, _ = bones_inside(mean[frames], radius[frames], truth[frames], parents)
    return inside.mean(-1), inside.all(-1), inside


def run(args) -> dict:
    ckpt = load_checkpoint(args.checkpoint)
    cal = checkpoint_calibration(ckpt)
    windows, index, names = select_windows(ckpt, args.checkpoint, args.data, None, None)
    if args.max_windows and args.max_windows < len(windows):
        pick = np.unique(np.linspace(0, len(windows) - 1, args.max_windows).round().astype(int))
        windows, index = windows[pick], [index[i] for i in pick]
    h, parents = ckpt.model.observed, ckpt.skeleton.parents
    predictor = MotionPredictor(ckpt, SamplingConfig.for_checkpoint(ckpt))
    frames = {t: int(round((args.reaction + t) * ckpt.rate)) for t in args.stopping}
    cells = {}
    for c in cal.coverages:
        for mode in args.modes:
            cells[c, mode] = StreamedCell(cal.at(c), ckpt.model.horizon, h)
            cells[c, mode].envelope.mode = mode  # the cell's predictor.envelope
    gen = torch.Generator().manual_seed(0)
    at = {f"{s:g}s": int(round(s * ckpt.rate)) - 1 for s in COVERAGE_AT
          if int(round(s * ckpt.rate)) <= ckpt.model.horizon}  # the capsules' coverage read at these frames
    covered: dict = {}  # (level, mode) -> [(per bone [T], whole body [T], each bone [T, B])]
    rows: dict = {}  # (stopping, level, mode) -> [(reach, travel, outside)]
    for start in range(0, len(windows), 8):
        hyps = predictor.predict(windows[start:start + 8, :h], args.samples, generator=gen)
        for b, w in enumerate(range(start, start + len(hyps))):
            for (c, mode), cell in cells.items():
                _, centre, radius = cell.publish(index[w][:2], index[w][2], hyps[b], windows[w])
                covered.setdefault((c, mode), []).append(
                    capsule_coverage(centre, radius, windows[w, h:], parents, list(at.values())))
                for t, f in frames.items():
                    rows.setdefault((t, c, mode), []).append(window_figures(
                        centre, radius, windows[w, h - 1], windows[w, h:], parents, f))
    out = {"checkpoint": args.checkpoint, "subjects": names, "windows": len(windows), "reaction_s": args.reaction,
           "samples": args.samples, "rows": [], "capsules": []}
    bone_names = [ckpt.skeleton.joint_names[j] for j in bones(parents)[1]]  # a bone is named by its child joint
    for (c, mode), v in covered.items():
        bone, body, each = (np.mean([x[i] for x in v], axis=0) for i in (0, 1, 2))
        out["capsules"].append({"level": c, "mode": mode} | {f"bone@{k}": float(x) for k, x in zip(at, bone)}
                               | {f"body@{k}": float(x) for k, x in zip(at, body)}
                               | {"each_bone": {n: {k: float(each[i, b]) for i, k in enumerate(at)}
                                                for b, n in enumerate(bone_names)}})
    for t in args.stopping:
        travel = np.array([x[1] for x in rows[(t, cal.coverage, args.modes[0])]])
        iso = HUMAN_SPEED * (args.reaction + t)
        out["rows"].append({"stopping_s": t, "approach": "ISO 13855 1.6 m/s", "mean_m": iso, "p95_m": iso,
                            "max_m": iso, "beyond": float((travel > iso).mean()), "outside": None})
        for c in cal.coverages:
            for mode in args.modes:
                reach, travel, outside = (np.array(v) for v in zip(*rows[(t, c, mode)]))
                out["rows"].append({"stopping_s": t, "approach": f"{mode} {c:g}", "mean_m": float(reach.mean()),
                                    "p95_m": float(np.quantile(reach, 0.95)), "max_m": float(reach.max()),
                                    "beyond": float((travel > reach).mean()), "outside": float(outside.mean())})
    return out


def live_level(args, level: float, tmp: Path) -> tuple[list, int, float]:
    """One replayed cell at coverage ``level``: ([(stopping, reach, travel, outside)] per usable prediction,
    predictions read, the cell's achieved predictions per second)."""
    from mcap.reader import make_reader

    from edge import messages
    from edge.client import read_prediction

    folder = tmp / f"rec-{level:g}"
    cfg = tmp / f"cell-{level:g}.yaml"
    cfg.write_text(f"""
zenoh: {{listen: ["tcp/127.0.0.1:{free_port()}"], cell: separation}}
source: {{kind: replay, replay: {{path: "{args.replay}", subject: {args.subject}, loop: true}}}}
predictor: {{checkpoint: "{Path(args.checkpoint).resolve()}", hypotheses: {args.samples}, rate_hz: {args.rate},
             coverage: {level}, envelope: {args.modes[0]}, seed: 0}}
recording: {{folder: "{folder}", full_predictions: true, scene: false, filtered: false}}
log: {{status_line: false}}
""")
    edge = edge_predict(cfg, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(edge.stdout), daemon=True).start()
    deadline = time.time() + 180
    while not any("running:" in line for line in lines):
        if edge.poll() is not None or time.time() > deadline:
            edge.kill()
            raise RuntimeError("edge-predict did not start:\n" + "".join(lines)[-3000:])
        time.sleep(0.2)
    time.sleep(args.seconds)
    edge.send_signal(signal.SIGINT)
    edge.wait(60)
    frames: dict[str, list] = {}
    preds = []
    for path in sorted(folder.glob("*.mcap")):
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                if "/prediction/" in channel.topic:
                    preds.append(read_prediction(message.data))
                elif "/skeleton/" in channel.topic:
                    m = messages.decode(message.data, messages.SKELETON_FRAME)
                    frames.setdefault(m.track_id, []).append(
                        (messages.seconds(m.header.stamp), np.asarray(m.positions, np.float64).reshape(-1, 3)))
    truth = {}
    for track, rows in frames.items():
        rows.sort(key=lambda r: r[0])
        truth[track] = (np.array([r[0] for r in rows]), np.stack([r[1] for r in rows]))
    out = []
    for p in preds:
        times, poses = truth[p.track_id]
        f_max = max(round((args.reaction + t) / p.step) for t in args.stopping)
        at = p.stamp + p.step * np.arange(0, f_max + 1)  # the newest observed frame, then the future frames
        i = np.searchsorted(times, at - 1e-4)
        if i[-1] >= len(times) or np.abs(times[np.minimum(i, len(times) - 1)] - at).max() > 1e-3:
            continue  # the truth does not reach that far (the run's last second), or a frame is missing
        seen = poses[i]
        if np.linalg.norm(np.diff(seen, axis=0), axis=-1).max() > 0.3:
            continue  # the replay went on to the next clip (or looped) within the window: no true future
        for t in args.stopping:
            frames_t = round((args.reaction + t) / p.step)
            reach, travel, outside = window_figures(p.mean.astype(np.float64), p.radius90.astype(np.float64),
                                                    seen[0], seen[1:], p.parents, frames_t)
            out.append((t, reach, travel, outside))
    achieved = len(preds) / args.seconds
    return out, len(preds), achieved


def run_live(args) -> dict:
    rows: dict = {}
    counts = {}
    with tempfile.TemporaryDirectory(prefix="bench-separation-") as tmp:
        for level in args.levels:
            figures, n, achieved = live_level(args, level, Path(tmp))
            usable = len(figures) // len(args.stopping)
            counts[f"{level:g}"] = {"predictions": n, "usable": usable, "predictions_per_s": round(achieved, 2)}
            log.info("level %g: %d predictions (%.1f/s), %d with their truth", level, n, achieved, usable)
            for t, reach, travel, outside in figures:
                rows.setdefault((t, level), []).append((reach, travel, outside))
    out = {"checkpoint": args.checkpoint, "subjects": [args.subject], "replay": args.replay,
           "seconds_per_level": args.seconds, "rate_hz": args.rate, "reaction_s": args.reaction,
           "samples": args.samples, "live": counts, "windows": min(c["usable"] for c in counts.values()), "rows": []}
    for t in args.stopping:
        travel = np.array([x[1] for x in rows[(t, args.levels[0])]])
        iso = HUMAN_SPEED * (args.reaction + t)
        out["rows"].append({"stopping_s": t, "approach": "ISO 13855 1.6 m/s", "mean_m": iso, "p95_m": iso,
                            "max_m": iso, "beyond": float((travel > iso).mean()), "outside": None})
        for level in args.levels:
            reach, travel, outside = (np.array(v) for v in zip(*rows[(t, level)]))
            out["rows"].append({"stopping_s": t, "approach": f"live {args.modes[0]} {level:g}",
                                "mean_m": float(reach.mean()), "p95_m": float(np.quantile(reach, 0.95)),
                                "max_m": float(reach.max()), "beyond": float((travel > reach).mean()),
                                "outside": float(outside.mean())})
    return out


def table(out: dict) -> str:
    lines = [f"{out['windows']} windows of {', '.join(out['subjects'])}; reaction {out['reaction_s']:g} s; S_h in m",
             "| stopping (s) | human's contribution | S_h mean | S_h p95 | S_h max | beyond S_h | outside the capsules |",
             "|---:|---|---:|---:|---:|---:|---:|"]
    for r in out["rows"]:
        outside = "" if r["outside"] is None else f"{r['outside']:.4f}"
        lines.append(f"| {r['stopping_s']:g} | {r['approach']} | {r['mean_m']:.3f} | {r['p95_m']:.3f} | "
                     f"{r['max_m']:.3f} | {r['beyond']:.4f} | {outside} |")
    if out.get("capsules"):
        at = [k.split("@")[1] for k in out["capsules"][0] if k.startswith("bone@")]
        lines += ["", f"true bones inside their capsules (no limb radius) at {' / '.join(at)}",
                  "| envelope | per bone | whole body | the least covered bone |", "|---|---|---|---|"]
        for r in out["capsules"]:
            bone, body = (" / ".join(f"{r[part + '@' + k]:.3f}" for k in at) for part in ("bone", "body"))
            worst = min(r["each_bone"], key=lambda n: sum(r["each_bone"][n].values()))  # over the horizons
            lines.append(f"| {r['mode']} {r['level']:g} | {bone} | {body} | {worst} "
                         f"{' / '.join(f'{v:.3f}' for v in r['each_bone'][worst].values())} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="edge/assets/transfusion-cmu.safetensors")
    p.add_argument("--data", help="the CMU dataset (.npz): its test subjects (not with --live)")
    p.add_argument("--live", action="store_true", help="through edge-predict on a replayed cell (see above)")
    p.add_argument("--replay", default=str(ROOT / "edge/assets/demo_clips.npz"), help="--live: the clips replayed")
    p.add_argument("--subject", default="S02", help="--live: whose clips (a test subject)")
    p.add_argument("--seconds", type=float, default=150.0, help="--live: replayed seconds per level")
    p.add_argument("--levels", type=float, nargs="+", default=[0.9, 0.99, 0.999], help="--live: coverage levels")
    p.add_argument("--rate", type=float, default=10.0, help="--live: predictions per second")
    p.add_argument("--max-windows", type=int, default=0, help="test windows, evenly spread (0: all)")
    p.add_argument("--stopping", type=float, nargs="+", default=[0.2, 0.5, 1.0], help="robot stopping times T_s (s)")
    p.add_argument("--reaction", type=float, default=0.1, help="the robot's reaction time T_r (s)")
    p.add_argument("--modes", nargs="+", choices=["joint", "body"], default=["body", "joint"],
                   help="predictor.envelope: each a cell of its own (--live: the first)")
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(args.threads)
    if not args.live and not args.data:
        p.error("--data is required without --live")
    out = run_live(args) if args.live else run(args)
    log.info("%s", table(out))
    save(args.json, out, "bench.separation", argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
