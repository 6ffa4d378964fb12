"""The envelope's safety net, live: a dataset streamed through ``edge-predict`` in real time, with
``predictor.safety_net`` on and off, each session's envelope against a ball of the same radii around the
person's last observed pose (standing still).

    .venv/bin/python -m bench.safety_net --data ../shared/data/bandai-eval/clips.npz --minutes 5 [--json out.json]

Each case is one ``edge-predict`` (a subprocess: Zenoh on loopback, the checkpoint, 50 hypotheses at 10/s,
recording on) with this process as the mocap source, streaming the dataset's clips (its test subjects, in
the metadata's order, every n-th so that ``--minutes`` of them span the dataset) one after another as one
person, 1 s of silence between clips (each starts a fresh track). The cases run in turn (``--order``), on
the same clips. From the live self-score over the whole session it reports, at 0.5, 1 and 2 s and over
the horizon: the coverage of the truth by the published envelope and by the stand-still ball of the same
radii, the mean radius published, the distance of the published centre and of the last pose from the truth, and the model's share of the
centre at the end; and the coverage of both over the session's last minute (``last_minute``: the live score's
window, what the status line and the health report as the cell's current coverage; the session's figure
includes the minutes the online recalibration spent adapting from the calibrated radius). The truth the live
score uses is the filtered frames.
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

from bench.calibration import SCORED_S, spread, stream
from bench.cells import ROOT, edge_predict, free_port, machine, open_client, save, wait_alive

HORIZONS = ("0.5s", "1s", "2s")


def run_case(args, safety_net: bool, clips, joints: list[str], rate: float) -> dict:
    port = free_port()
    tmp = Path(tempfile.mkdtemp(prefix="bench-safety-net-"))
    cfg = tmp / "cell.yaml"
    cfg.write_text(f"""
zenoh: {{listen: ["tcp/127.0.0.1:{port}"], cell: net}}
source: {{kind: zenoh}}
predictor: {{checkpoint: {Path(args.checkpoint).resolve()}, hypotheses: {args.hypotheses}, rate_hz: 10,
             threads: {args.threads}, safety_net: {str(safety_net).lower()}}}
recording: {{folder: {tmp / 'rec'}}}
log: {{status_line: false}}
""")
    edge = edge_predict(cfg, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log_lines: list[str] = []
    threading.Thread(target=lambda: log_lines.extend(edge.stdout), daemon=True).start()
    session = open_client(port)
    try:
        if not wait_alive(session, "hrc/net/alive/predictor"):
            raise RuntimeError("edge-predict did not start:\n" + "".join(log_lines)[-3000:])
        start = time.time()
        stream(session, "hrc/net", joints, [clips], rate, threading.Event())
        time.sleep(3.0)  # the last predictions' truth is in (or their track expired)
        replies = [r.ok for r in session.get("hrc/net/predictor/health", timeout=5) if r.ok]
        health = json.loads(replies[0].payload.to_string())
    finally:
        edge.send_signal(signal.SIGINT)
        edge.wait(120)
        session.close()
        (tmp / "edge.log").write_text("".join(log_lines))
    s, last = health["live_scores"]["session"], health["live_scores"]["last_window"]
    return {"safety_net": safety_net, "streamed_s": round(time.time() - start, 1), "scored": s["scored"],
            "unscored": health["live_scores"]["unscored"],
            "coverage": {h: s.get(f"coverage_{h}") for h in HORIZONS} | {"all": s["coverage"]},
            "still_coverage": {h: s.get(f"still_coverage_{h}") for h in HORIZONS} | {"all": s["still_coverage"]},
            "radius": {h: s.get(f"radius_{h}") for h in HORIZONS},
            "last_minute": {"scored": last["scored"],
                            "coverage": {h: last.get(f"coverage_{h}") for h in HORIZONS}
                            | {"all": last.get("coverage")},
                            "still_coverage": {h: last.get(f"still_coverage_{h}") for h in HORIZONS}
                            | {"all": last.get("still_coverage")}},
            "centre_error": s["centre_error"], "still_error": s["still_error"],
            "ade": s["ade"], "ade_median": s["ade_median"], "zero_velocity_ade": s["zero_velocity_ade"],
            "model_share_end": health["envelope"]["model_share"],
            "multiplier_end": health["envelope"]["multiplier"], "latency_p99_ms": health["latency_p99_ms"],
            "log": str(tmp / "edge.log")}


def pick_clips(path: str, minutes: float):
    """The dataset's test clips long enough for a scored prediction (2.5 s), every n-th of them in order so that
    they span the dataset (its subjects and styles alike) and last about ``minutes``."""
    from trainer.data.dataset import load_dataset

    data = load_dataset(path)
    clips = [clip for _, _, clip in data.sequences(data.subjects("test")) if len(clip) >= SCORED_S * data.rate]
    picked = spread(clips, data.rate, minutes)
    return picked, list(data.skeleton.joint_names), data.rate, sum(map(len, picked)) / data.rate


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared/data/bandai-eval/clips.npz"))
    p.add_argument("--checkpoint", default=str(ROOT / "edge/assets/transfusion-cmu.safetensors"))
    p.add_argument("--minutes", type=float, default=5.0, help="of the dataset's test clips, streamed per case")
    p.add_argument("--hypotheses", type=int, default=50)
    p.add_argument("--threads", type=int, default=2, help="predictor.threads of edge-predict")
    p.add_argument("--order", choices=("on-off", "off-on"), default="off-on")
    p.add_argument("--json")
    args = p.parse_args(argv)
    clips, joints, rate, total = pick_clips(args.data, args.minutes)
    print(f"{len(clips)} clips, {total / 60:.1f} min per case, one person", flush=True)
    cases = [run_case(args, on, clips, joints, rate) for on in ((True, False) if args.order == "on-off"
                                                                 else (False, True))]
    where = machine()
    print(f"\n{Path(args.data).parent.name}, {Path(args.checkpoint).name}, K = {args.hypotheses}, commit "
          f"{where['commit']}{' with uncommitted changes' if where['uncommitted_changes'] else ''}, {where['cpu']}, "
          f"{where['cpu_count']} CPUs")
    print("| safety net | coverage 0.5 s / 1 s / 2 s / all | stand-still ball, same radii | mean radius (m) | "
          "centre error | last pose error | model share 0.5 / 1 / 2 s | scored | last minute: coverage | "
          "stand-still ball |")
    print("|---|---|---|---|---:|---:|---|---:|---|---|")
    for c in cases:
        fmt = lambda d: " / ".join("-" if d.get(h) is None else f"{d[h]:.3f}" for h in (*HORIZONS, "all"))
        share = " / ".join(f"{c['model_share_end'].get(h, float('nan')):.2f}" for h in HORIZONS)
        radius = " / ".join("-" if c["radius"].get(h) is None else f"{c['radius'][h]:.3f}" for h in HORIZONS)
        print(f"| {'on' if c['safety_net'] else 'off'} | {fmt(c['coverage'])} | {fmt(c['still_coverage'])} | "
              f"{radius} | "
              f"{c['centre_error']:.3f} | {c['still_error']:.3f} | {share if c['safety_net'] else '-'} | "
              f"{c['scored']} | {fmt(c['last_minute']['coverage'])} | {fmt(c['last_minute']['still_coverage'])} |")
    save(args.json, {"data": args.data, "checkpoint": args.checkpoint, "hypotheses": args.hypotheses,
                     "threads": args.threads, "clips": len(clips), "minutes_per_case": total / 60, "cases": cases},
         "bench.safety_net", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
