"""The whole edge pipeline under 120 Hz input from an independent publisher process.

    .venv/bin/python bench/pipeline.py [--seconds 30] [--hypotheses 50] [--rate 10] [--tracks 1]

Starts ``edge-predict`` (Zenoh source, the shipped model) and ``edge-replay`` (the shipped clips at
120 Hz) as separate processes, and subscribes from this one, like a robot would. Reports the
capture-time-to-prediction latency (the prediction's stamp is the capture time of the newest frame it
used; latency = arrival here minus that stamp, so it includes Zenoh transport), predictions per second,
and whether any valid frame was lost (frames this subscriber saw vs frames the predictor accepted).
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:

    from edge import messages
    from edge.session import open_peer
    from tests.zenoh_util import free_port

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--warmup", type=float, default=5.0)
    p.add_argument("--hypotheses", type=int, default=50)
    p.add_argument("--rate", type=float, default=10.0, help="predictions per second per track")
    p.add_argument("--tracks", type=int, default=1)
    p.add_argument("--input-rate", type=float, default=120.0)
    p.add_argument("--checkpoint", default=str(ROOT / "edge/assets/transfusion-cmu.safetensors"))
    p.add_argument("--extra", default="", help="extra YAML for the predictor section, e.g. 'warm_start_step: 300'")
    p.add_argument("--json")
    args = p.parse_args(argv)

    port = free_port()
    tmp = Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    extra = f", {args.extra}" if args.extra else ""
    cfg = tmp / "cell.yaml"
    cfg.write_text(f"""
zenoh: {{listen: ["tcp/127.0.0.1:{port}"], cell: bench}}
source: {{kind: zenoh}}
predictor: {{checkpoint: {args.checkpoint}, hypotheses: {args.hypotheses}, rate_hz: {args.rate}{extra}}}
recording: {{folder: {tmp / 'rec'}}}
log: {{status_line: false}}
""")
    edge = subprocess.Popen([sys.executable, "-m", "edge.cli", "--config", str(cfg)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    session = open_peer([f"tcp/127.0.0.1:{port}"])
    lock = threading.Lock()
    preds, frames, status = [], [], []

    def on_pred(s):
        t = time.time()
        with lock:
            preds.append((t, s.payload.to_bytes()))

    def on_frame(s):
        with lock:
            frames.append(s.payload.to_bytes())

    def on_status(s):
        with lock:
            status.append(s.payload.to_bytes())

    subs = [session.declare_subscriber("hrc/bench/prediction/*", on_pred),
            session.declare_subscriber("hrc/bench/skeleton/*", on_frame),
            session.declare_subscriber("hrc/bench/predictor/status", on_status)]
    deadline = time.time() + 120
    while time.time() < deadline:
        if any(r.ok for r in session.liveliness().get("hrc/bench/alive/predictor", timeout=0.5)):
            break
    else:
        edge.kill()
        print(edge.stdout.read(), file=sys.stderr)
        return 1
    replay = subprocess.Popen([sys.executable, "-m", "edge.replay", str(ROOT / "edge/assets/demo_clips.npz"),
                               "--subject", "S02", "--connect", f"tcp/127.0.0.1:{port}", "--cell", "bench",
                               "--rate", str(args.input_rate), "--loop", "--tracks", str(args.tracks),
                               "--duration", str(args.seconds + args.warmup)],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    replay_out, _ = replay.communicate(timeout=args.seconds + args.warmup + 60)
    time.sleep(1.5)
    edge.send_signal(signal.SIGINT)
    edge_out, _ = edge.communicate(timeout=60)
    for s in subs:
        s.undeclare()
    session.close()

    t_start = min(t for t, _ in preds) + args.warmup if preds else 0
    lat, stamps = [], []
    for t, payload in preds:
        if t < t_start:
            continue
        m = messages.decode(payload, messages.PREDICTION)
        stamps.append(t)
        lat.append(t - messages.seconds(m.header.stamp))
    lat = np.array(lat) * 1e3
    span = (max(stamps) - min(stamps)) if len(stamps) > 1 else float("nan")
    last = messages.decode(status[-1], messages.PREDICTOR_STATUS) if status else None
    published = int(replay_out.strip().split("published ")[-1].split()[0]) if "published" in replay_out else -1
    result = {
        "hypotheses": args.hypotheses, "target_rate_hz": args.rate, "tracks": args.tracks,
        "input_rate_hz": args.input_rate, "predictions": len(lat),
        "predictions_per_s": (len(lat) - 1) / span if len(lat) > 1 else 0.0,  # including the pauses
        "latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "latency_max_ms": float(lat.max()) if len(lat) else float("nan"),
        "longest_gap_between_predictions_ms": float(np.diff(stamps).max() * 1e3) if len(stamps) > 1 else float("nan"),
        "gaps_over_200ms": int((np.diff(stamps) > 0.2).sum()) if len(stamps) > 1 else 0,
        # the replay pauses 1 s between clips (the person leaves; the track resets and refills its 0.5 s
        # window): the rate while a track is there excludes gaps over 0.5 s
        "predictions_per_s_while_tracked": (len(lat) - 1) / (span - _long_gaps(stamps)) if len(lat) > 1 else 0.0,
        "frames_published": published,
        "frames_received_by_predictor": int(last.frames_received) if last else -1,
        "frames_accepted_by_predictor": int(last.frames_accepted) if last else -1,
        "faults": dict(zip(list(last.fault_kinds), [int(c) for c in last.fault_counts])) if last else {},
        "predictor_compute_p50_ms": float(last.compute_p50_ms) if last else float("nan"),
    }
    lost = result["frames_published"] - result["frames_accepted_by_predictor"]
    result["valid_frames_lost"] = lost
    for k, v in result.items():
        print(f"{k:32s} {v}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


def _long_gaps(stamps: list[float], longer_than: float = 0.5) -> float:
    gaps = np.diff(stamps)
    return float(gaps[gaps > longer_than].sum())


if __name__ == "__main__":
    sys.exit(main())
