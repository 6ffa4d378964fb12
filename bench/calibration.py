"""Online recalibration and live self-scoring, through the real pipeline, from a deliberately wrong start.

    .venv/bin/python -m bench.calibration [--data ../shared/data/cmu/clips.npz] [--scales 0.5 2] [--tracks 2]
        [--minutes M] [--json out.json]

For each start scale: ``edge-predict`` (a subprocess: Zenoh on loopback, the shipped model, 50
hypotheses at 10/s per track, recording on) with ``predictor.envelope_scale`` set to it, and this
process as the mocap source, streaming the dataset's test clips in real time at their own rate (the
clips split between ``--tracks`` people, one after another, 1 s apart, so each clip starts a fresh
track; with ``--minutes``, every n-th clip so that they span the test clips and stream for about that
long), while it asks ``health`` every 5 s. It reports the envelope's coverage of the truth over the
last 60 s as streaming goes on, and, when every test clip was streamed, the live self-score over the
whole session against ``trainer eval`` on the same clips (the paper's windows, one every 25 frames; the
live ones are one every prediction, 0.1 s). The truth the live score uses is the filtered frames.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.cells import ROOT, edge_predict, free_port, open_client, save, wait_alive

SCORED_S = 2.5  # a clip shorter than the observed window and the horizon gives no scored prediction


def spread(clips: list[np.ndarray], rate: float, minutes: float) -> list[np.ndarray]:
    """Every n-th of ``clips``, in order, so that they span all of them (subjects and styles alike) and last
    about ``minutes`` of motion together."""
    every = max(1, int(sum(map(len, clips)) / rate // (minutes * 60)))
    picked, total = [], 0.0
    for clip in clips[::every]:
        if total >= minutes * 60:
            break
        picked.append(clip)
        total += len(clip) / rate
    return picked


def stream(session, base: str, joints: list[str], playlists: list[list[np.ndarray]], rate: float,
           stop: threading.Event) -> None:
    """Each track plays its clips in real time, 1 s of silence between clips (the track resets: no teleport)."""
    from edge import messages

    pubs = [session.declare_publisher(f"{base}/skeleton/person{k + 1}") for k in range(len(playlists))]
    frames = []  # per track: (offset s, pose) for every frame, silences skipped
    for clips in playlists:
        t, seq = 0.0, []
        for clip in clips:
            seq += [(t + i / rate, pose) for i, pose in enumerate(clip)]
            t += len(clip) / rate + 1.0
        frames.append(seq)
    start, idx = time.time(), [0] * len(frames)
    while not stop.is_set() and any(i < len(f) for i, f in zip(idx, frames)):
        now = time.time() - start
        for k, seq in enumerate(frames):
            while idx[k] < len(seq) and seq[idx[k]][0] <= now:
                off, pose = seq[idx[k]]
                msg = messages.skeleton_frame(start + off, f"person{k + 1}", joints, pose)
                pubs[k].put(messages.encode(msg, messages.SKELETON_FRAME))
                idx[k] += 1
        time.sleep(0.002)
    for p in pubs:
        p.undeclare()


def run_case(args, scale: float, clips: list[np.ndarray], joints: list[str], rate: float) -> dict:
    port = free_port()
    tmp = Path(tempfile.mkdtemp(prefix="bench-calibration-"))
    cfg = tmp / "cell.yaml"
    cfg.write_text(f"""
zenoh: {{listen: ["tcp/127.0.0.1:{port}"], cell: calib}}
source: {{kind: zenoh}}
predictor: {{checkpoint: {Path(args.checkpoint).resolve()}, hypotheses: {args.hypotheses}, rate_hz: 10,
             envelope_scale: {scale}}}
recording: {{folder: {tmp / 'rec'}}}
log: {{status_line: false}}
""")
    edge = edge_predict(cfg, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log_lines: list[str] = []
    threading.Thread(target=lambda: log_lines.extend(edge.stdout), daemon=True).start()
    session = open_client(port)
    if not wait_alive(session, "hrc/calib/alive/predictor"):
        edge.kill()
        raise RuntimeError("edge-predict did not start:\n" + "".join(log_lines)[-3000:])
    playlists = [clips[k::args.tracks] for k in range(args.tracks)]
    stop = threading.Event()
    source = threading.Thread(target=stream, args=(session, "hrc/calib", joints, playlists, rate, stop))
    start = time.time()
    source.start()
    samples = []
    while source.is_alive():
        source.join(5.0)
        replies = [r.ok for r in session.get("hrc/calib/predictor/health", timeout=5) if r.ok]
        if replies:
            h = json.loads(replies[0].payload.to_string())
            live = h["live_scores"]
            samples.append({"t": round(time.time() - start, 1), "coverage_60s": live["last_window"]["coverage"],
                            "scored_60s": live["last_window"]["scored"],
                            "multiplier": h["envelope"]["multiplier"], "latency_p99_ms": h["latency_p99_ms"]})
            if args.verbose:
                print(f"  scale {scale:g} t {samples[-1]['t']:6.1f} s coverage(60 s) {samples[-1]['coverage_60s']} "
                      f"multiplier {samples[-1]['multiplier']}", flush=True)
    time.sleep(3.0)  # the last predictions' truth is in (or their tracks expired)
    final = json.loads([r.ok for r in session.get("hrc/calib/predictor/health", timeout=5) if r.ok][0]
                       .payload.to_string())
    edge.send_signal(signal.SIGINT)
    edge.wait(120)
    session.close()
    (tmp / "edge.log").write_text("".join(log_lines))
    at = {m: next((s["coverage_60s"] for s in samples if s["t"] >= m), None) for m in (60, 90, 120, 150, 180, 240)}
    in_band = [s for s in samples if s["coverage_60s"] is not None and 0.88 <= s["coverage_60s"] <= 0.92]
    after_2_min = [s["coverage_60s"] for s in samples if s["t"] >= 120 and s["coverage_60s"] is not None]
    return {"scale": scale, "streamed_s": round(time.time() - start, 1), "coverage_60s_at": at,
            "first_in_band_s": in_band[0]["t"] if in_band else None,
            "coverage_60s_after_2_min_min": min(after_2_min) if after_2_min else None,
            "coverage_60s_after_2_min_max": max(after_2_min) if after_2_min else None,
            "session": final["live_scores"]["session"], "unscored": final["live_scores"]["unscored"],
            "multiplier_end": final["envelope"]["multiplier"], "latency_p99_ms": final["latency_p99_ms"],
            "samples": samples, "log": str(tmp / "edge.log")}


def main(argv=None) -> int:
    from trainer.data.dataset import load_dataset
    from trainer.evaluate import evaluate

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared/data/cmu/clips.npz"))
    p.add_argument("--checkpoint", default=str(ROOT / "edge/assets/transfusion-cmu.safetensors"))
    p.add_argument("--scales", type=float, nargs="+", default=[0.5, 2.0])
    p.add_argument("--tracks", type=int, default=2)
    p.add_argument("--hypotheses", type=int, default=50)
    p.add_argument("--minutes", type=float, help="stream about this long per scale (default: every test clip)")
    p.add_argument("--eval-json", help="reuse this trainer eval result of the same checkpoint and clips")
    p.add_argument("--json")
    p.add_argument("--verbose", action="store_true")
    args = p.parse_args(argv)

    data = load_dataset(args.data)
    seqs = data.sequences(data.subjects("test"))
    every_clip = [c for _, _, c in seqs if len(c) >= SCORED_S * data.rate]
    clips = every_clip if args.minutes is None else spread(every_clip, data.rate, args.minutes * args.tracks)
    whole = len(clips) == len(every_clip)
    joints = list(data.skeleton.joint_names)
    print(f"{len(clips)} of {len(every_clip)} test clips, {sum(map(len, clips)) / data.rate / 60:.1f} min, over "
          f"{args.tracks} tracks", flush=True)
    offline = None
    if whole and args.eval_json:
        offline = json.loads(Path(args.eval_json).read_text())
    elif whole:
        offline = evaluate(args.checkpoint, args.data, samples=args.hypotheses, seed=0, progress=False)
    cases = [run_case(args, s, clips, joints, data.rate) for s in args.scales]
    names = {"ade": "ADE", "fde": "FDE", "ade_median": "ADE-M", "zero_velocity_ade": ("baseline", "ADE"),
             "zero_velocity_fde": ("baseline", "FDE")}
    agreement = []
    for c in cases if offline else []:
        row = {"scale": c["scale"]}
        for live, off in names.items():
            part, key = off if isinstance(off, tuple) else ("model", off)
            ref = offline[part][key]
            row[live] = {"live": c["session"][live], "trainer_eval": round(ref, 4),
                         "difference": f"{(c['session'][live] / ref - 1) * 100:+.1f}%"}
        agreement.append(row)
    result = {"checkpoint": args.checkpoint, "data": args.data, "tracks": args.tracks, "hypotheses": args.hypotheses,
              "clips": len(clips), "test_clips": len(every_clip),
              "minutes_of_motion": sum(map(len, clips)) / data.rate / 60,
              "cases": cases, "agreement": agreement}
    for c in cases:
        print(f"start scale {c['scale']:g}: coverage over the last 60 s at 60/90/120/150/180/240 s = "
              f"{list(c['coverage_60s_at'].values())}; first in 0.88-0.92 at {c['first_in_band_s']} s; after 2 min "
              f"{c['coverage_60s_after_2_min_min']}-{c['coverage_60s_after_2_min_max']}; multiplier at the end "
              f"{c['multiplier_end']}; {c['session']['scored']} scored, {c['unscored']} unscored")
    for row in agreement:
        print(f"scale {row['scale']:g}: " + "; ".join(f"{k} live {v['live']} eval {v['trainer_eval']} "
                                                       f"({v['difference']})" for k, v in row.items() if k != "scale"))
    save(args.json, result, "bench.calibration", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
