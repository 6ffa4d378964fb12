"""The whole edge pipeline under 120 Hz input per person from an independent publisher process.

    .venv/bin/python -m bench.pipeline [--seconds 20] [--tracks 1 2 4 8] [--hypotheses 50] [--rate 10] [--json out.json]

For each track count, in one run: starts ``edge-predict`` (Zenoh source, the shipped model) and
``edge-replay`` (the shipped clips at 120 Hz, N people) as separate processes, and subscribes from this
one, like a robot would. Reports per track count:

- the achieved prediction rate per track (while tracked: the replay's 1 s pauses between clips are left
  out) for the slowest and the fastest track, and the predictor's ``keeping_up``;
- capture-time-to-prediction latency p50/p99 (the prediction's stamp is the capture time of the newest
  frame it used; latency = arrival here minus that stamp, so it includes Zenoh transport both ways) of
  the predictions made while their person's input flowed. A
  prediction whose frame was the last before a pause of the input (the replay's 1 s between clips: no
  newer frame for over 0.25 s among those edge-predict accepted, read from its recording) was
  made from the newest frame there was, which was already up to a prediction period old when its round
  began (a stopped input, not the predictor's delay). Those are counted and their latency is reported
  apart (``after_pause``), not left out unsaid (with ``--no-recording`` none is told apart);
- the model call's time inside the pipeline (p50, and tracks per call) against the same call with the
  same batch made alone in this process after the pipeline runs (``PredictStage.run``, same config),
  back to back and at the pipeline's own call rate (the calls per second the row made while its people
  were tracked, the idle between them kept: on some machines a call after an idle spell is slower than a
  back-to-back one, with nothing else running);
- the CPU each of the predictor's threads used over the measured seconds (% of one core), beside it the
  replay's and this process's (the subscriber) and how busy the whole machine was (% of all its cores), its resident
  memory and peak (with its model process: the sum of each process's), and whether any valid frame was lost
  (frames published vs frames accepted).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.cells import EDGE_REPLAY, ROOT, edge_predict, free_port, save, wait_alive
from bench.procs import cpu_by_thread, machine_cpu, machine_shares, memory_mb, process_cpu, thread_cpu


def run_once(args, tracks: int) -> dict:
    from edge import messages
    from edge.io.zenoh_session import open_peer

    port = free_port()
    tmp = Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    extra = f", {args.extra}" if args.extra else ""
    cfg = tmp / "cell.yaml"
    cfg.write_text(f"""
zenoh: {{listen: ["tcp/127.0.0.1:{port}"], cell: bench}}
source: {{kind: zenoh}}
predictor: {{checkpoint: {args.checkpoint}, hypotheses: {args.hypotheses}, rate_hz: {args.rate}{extra}}}
recording: {{folder: {tmp / 'rec'}, enabled: {'false' if args.no_recording else 'true'}}}
log: {{status_line: false}}
""")
    edge = edge_predict(cfg, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    session = open_peer([f"tcp/127.0.0.1:{port}"])
    lock = threading.Lock()
    preds, status = [], []

    def on_pred(s):
        t = time.time()
        with lock:
            att = s.attachment.to_bytes() if s.attachment else None
            preds.append((t, str(s.key_expr), s.payload.to_bytes(), att))

    def on_status(s):
        with lock:
            status.append(s.payload.to_bytes())

    subs = [session.declare_subscriber("hrc/bench/prediction/*", on_pred),
            session.declare_subscriber("hrc/bench/predictor/status", on_status)]
    if not wait_alive(session, "hrc/bench/alive/predictor"):
        edge.kill()
        raise RuntimeError(edge.stdout.read())
    replay = subprocess.Popen([*EDGE_REPLAY, str(ROOT / "edge/assets/demo_clips.npz"),
                               "--subject", "S02", "--connect", f"tcp/127.0.0.1:{port}", "--cell", "bench",
                               "--rate", str(args.input_rate), "--loop", "--tracks", str(tracks),
                               "--duration", str(args.seconds + args.warmup + 1)],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(args.warmup)
    beside0 = process_cpu(replay.pid), sum(os.times()[:2]), machine_cpu()
    cpu0, t0 = thread_cpu(edge.pid), time.time()
    time.sleep(args.seconds)
    cpu1, t1 = thread_cpu(edge.pid), time.time()
    beside1 = process_cpu(replay.pid), sum(os.times()[:2]), machine_cpu()
    health = [r.ok.payload.to_string() for r in session.get("hrc/bench/predictor/health", timeout=5) if r.ok]
    rss, peak = memory_mb(edge.pid)
    replay_out, _ = replay.communicate(timeout=60)
    time.sleep(1.5)
    edge.send_signal(signal.SIGINT)
    edge_out, _ = edge.communicate(timeout=60)
    # backend auto: what each model process measured and chose (edge.runtime.host logs each choice)
    backends = [line.split("runs its network on ", 1)[1] for line in edge_out.splitlines()
                if "runs its network on " in line]
    # the pool's process count (edge.runtime.pool.PooledModel logs each count's first time) and torch's threads
    adapted = [line.split("] ", 1)[-1] for line in edge_out.splitlines() if "from now" in line]
    for s in subs:
        s.undeclare()
    session.close()

    snap = json.loads(health[0]) if health else {}
    machine_busy, machine_steal = machine_shares(beside0[2], beside1[2])
    by_track: dict[str, list[float]] = collections.defaultdict(list)
    lat, at_send, paused = [], [], []
    inputs = None if args.no_recording else input_stamps(tmp / "rec")
    for t, key, payload, att in preds:
        if t0 <= t <= t1:
            track = key.rsplit("/", 1)[-1]
            captured = messages.seconds(messages.decode(payload, messages.PREDICTION).header.stamp)
            by_track[track].append(t)
            if inputs is not None and after_pause(inputs.get(track), captured):
                paused.append(t - captured)
                continue
            lat.append(t - captured)
            sent = messages.Attachment.decode(att)
            at_send.append(messages.from_ns(sent.source_timestamp) - captured if sent else np.nan)
    lat, at_send, paused = np.array(lat) * 1e3, np.array(at_send) * 1e3, np.array(paused) * 1e3
    rates = {k: rate_while_tracked(v) for k, v in by_track.items() if len(v) > 1}
    last = messages.decode(status[-1], messages.PREDICTOR_STATUS) if status else None
    published = int(replay_out.strip().split("published ")[-1].split()[0]) if "published" in replay_out else -1
    accepted = int(last.frames_accepted) if last else -1
    return {
        "tracks": tracks, "seconds": t1 - t0, "predictions": int(len(lat)),
        "rate_per_track_min": min(rates.values()) if rates else float("nan"),
        "rate_per_track_max": max(rates.values()) if rates else float("nan"),
        "rate_per_track": rates,
        "keeping_up": snap.get("keeping_up"), "achieved_rate_hz_status": snap.get("achieved_rate_hz"),
        "latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "latency_max_ms": float(lat.max()) if len(lat) else float("nan"),
        # made from the last frame before a pause of the input (left out of the latency above)
        "after_pause": None if inputs is None else {
            "predictions": int(len(paused)), "latency_max_ms": float(paused.max()) if len(paused) else None},
        # the same up to the predictor's put (its attachment's source timestamp): the rest is Zenoh and this process
        "at_send_p50_ms": float(np.nanpercentile(at_send, 50)) if len(lat) else float("nan"),
        "at_send_p99_ms": float(np.nanpercentile(at_send, 99)) if len(lat) else float("nan"),
        "compute_p50_ms": snap.get("compute_p50_ms"), "compute_p99_ms": snap.get("compute_p99_ms"),
        "batch_tracks_mean": snap.get("batch_tracks_mean"),
        "cpu_percent": cpu_by_thread(cpu0, cpu1, t1 - t0), "rss_mb": rss, "peak_rss_mb": peak,
        # what else used the cores meanwhile (% of one core; the machine's busy share as % of all its cores)
        "cpu_beside_percent": {
            "replay": 100 * (beside1[0] - beside0[0]) / (t1 - t0),
            "subscriber": 100 * (beside1[1] - beside0[1]) / (t1 - t0),
            "machine_busy_of_all": machine_busy, "machine_steal_of_all": machine_steal},
        "frames_published": published, "frames_accepted": accepted, "valid_frames_lost": published - accepted,
        "faults": dict(zip(list(last.fault_kinds), [int(c) for c in last.fault_counts])) if last else {},
        "network_backends": backends,
        # the model's calls per second while the tracks were tracked (the replay's pauses left out, as in the rates)
        "calls_per_s": sum(rates.values()) / max(1.0, snap.get("batch_tracks_mean") or 1.0) if rates else None,
        "adapted": adapted,
    }


def input_stamps(folder: Path) -> dict[str, np.ndarray]:
    """Per track, the capture stamps (s, sorted) of the input frames edge-predict accepted, read from its
    recording (every accepted frame is recorded byte for byte, read here by edge-predict's own reader)."""
    from mcap.reader import make_reader

    from edge import messages
    from edge.messages.skeleton_cdr import SkeletonReader

    reader, stamps = SkeletonReader([]), collections.defaultdict(list)
    for path in sorted(folder.glob("**/*.mcap")):
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                if "/skeleton/" in channel.topic:
                    frame = reader.read(message.data)
                    stamps[frame.track_id].append(messages.from_ns(frame.sec * messages.NS_PER_S + frame.nanosec))
    return {k: np.sort(v) for k, v in stamps.items()}


def after_pause(stamps: np.ndarray | None, captured: float, pause_s: float = 0.25) -> bool:
    """Whether the frame stamped ``captured`` was the last before a pause of its input: no frame among
    ``stamps`` (the track's input, sorted) within ``pause_s`` after it (the replay pauses 1 s between clips;
    a shorter stall of the input stays in the latency figures)."""
    if stamps is None or not len(stamps):
        return False
    i = int(np.searchsorted(stamps, captured + 1e-6))
    return i == len(stamps) or stamps[i] - captured > pause_s


def rate_while_tracked(stamps: list[float], longer_than: float = 1.2) -> float:
    """Predictions per second, leaving out gaps over ``longer_than``: the replay's pauses between clips (1 s
    without frames, then 0.5 s to fill the window again: ~1.5 s without a prediction)."""
    gaps = np.diff(stamps)
    span = float(gaps[gaps <= longer_than].sum())
    return float((gaps <= longer_than).sum() / span) if span > 0 else float("nan")


def isolated(args, rows: list[dict], repeats: int = 60) -> list[dict[str, float]]:
    """Per row: p50 ms of ``PredictStage.run`` alone (from this process, the predictor's config: its model in
    its own process by default, as in the pipeline) on the row's tracks per call, back to back and at the
    row's calls per second (each call started a period after the one before, or at once when that one ran
    longer)."""
    from edge.config import load_config
    from edge.model.backend import FasterNetwork
    from edge.pipeline.predict_stage import PredictionJob, PredictStage
    from edge.recording.loaders import load_npz_clips

    with tempfile.TemporaryDirectory() as tmp:
        cfg_file = Path(tmp) / "cell.yaml"
        extra = f", {args.extra}" if args.extra else ""
        cfg_file.write_text(f"predictor: {{checkpoint: {args.checkpoint}, hypotheses: {args.hypotheses}{extra}}}\n"
                            f"recording: {{enabled: false}}\nsource: {{kind: zenoh}}\n")
        stage = PredictStage.from_config(load_config(cfg_file))
    clip = load_npz_clips(ROOT / "edge/assets/demo_clips.npz", "S02")[0][0]  # 50 Hz, the model's frame
    h = stage.checkpoint.model.observed

    def timed(jobs, period: float) -> float:
        times, start = [], time.perf_counter()
        for _ in range(repeats):
            t0 = time.perf_counter()
            stage.run(jobs)
            times.append(time.perf_counter() - t0)
            start = max(start + period, time.perf_counter())
            time.sleep(max(0.0, start - time.perf_counter()))
        return float(np.percentile(times, 50) * 1e3)

    out, back_to_back = [], {}
    for r in rows:
        b = max(1, round(r["batch_tracks_mean"] or 1))
        jobs = [PredictionJob(f"t{i}", 0.0, clip[10 * i: 10 * i + h]) for i in range(b)]
        if b not in back_to_back:
            stage.warm_up(b)
            for _ in range(2 * FasterNetwork.TRIALS + 4):  # backend auto: its first comparison done before timing
                stage.run(jobs)
            back_to_back[b] = timed(jobs, 0.0)
        period = 1.0 / r["calls_per_s"] if r.get("calls_per_s") else 0.0
        out.append({"back_to_back_ms": back_to_back[b], "paced_ms": timed(jobs, period), "period_ms": period * 1e3})
    stage.close()
    return out


def table(rows: list[dict], alone: list[dict[str, float]]) -> str:
    head = ["tracks", "pred/s per track (min-max)", "keeping up", "latency p50 / p99 ms", "at the put p50 / p99",
            "after a pause of the input (n, max ms)", "model call in pipeline p50 (tracks/call)",
            "same call alone p50: back to back / at the row's call rate", "ratio to each", "CPU % by thread",
            "beside it: replay / subscriber CPU %, machine busy %",
            "RSS / peak MB", "valid frames lost"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r, solo in zip(rows, alone):
        cpu = ", ".join(f"{k.removeprefix('edge-')} {v:.0f}" for k, v in r["cpu_percent"].items() if v >= 1)
        paused, beside = r["after_pause"], r["cpu_beside_percent"]
        call = r["compute_p50_ms"]  # None: the predictor made no prediction in the measured seconds
        lines.append("| " + " | ".join([
            str(r["tracks"]), f"{r['rate_per_track_min']:.1f}-{r['rate_per_track_max']:.1f}",
            "yes" if r["keeping_up"] else "no", f"{r['latency_p50_ms']:.0f} / {r['latency_p99_ms']:.0f}",
            f"{r['at_send_p50_ms']:.0f} / {r['at_send_p99_ms']:.0f}",
            "not told apart" if paused is None else
            f"{paused['predictions']}" + (f", {paused['latency_max_ms']:.0f}" if paused["predictions"] else ""),
            "none" if call is None else f"{call:.1f} ({r['batch_tracks_mean']:.1f})",
            f"{solo['back_to_back_ms']:.1f} / {solo['paced_ms']:.1f} (every {solo['period_ms']:.0f} ms)",
            "-" if call is None else f"{call / solo['back_to_back_ms']:.2f}x / {call / solo['paced_ms']:.2f}x",
            cpu, f"{beside['replay']:.0f} / {beside['subscriber']:.0f}, {beside['machine_busy_of_all']:.0f}%",
            f"{r['rss_mb']:.0f} / {r['peak_rss_mb']:.0f}",
            f"{r['valid_frames_lost']} of {r['frames_published']}"]) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds per track count")
    p.add_argument("--warmup", type=float, default=5.0)
    p.add_argument("--hypotheses", type=int, default=50)
    p.add_argument("--rate", type=float, default=10.0, help="predictions per second per track")
    p.add_argument("--tracks", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--input-rate", type=float, default=120.0)
    p.add_argument("--checkpoint", default=str(ROOT / "edge/assets/transfusion-cmu.safetensors"))
    p.add_argument("--extra", default="", help="extra YAML for the predictor section, e.g. 'threads: 1'")
    p.add_argument("--no-recording", action="store_true", help="edge-predict records nothing (what recording costs)")
    p.add_argument("--json")
    args = p.parse_args(argv)
    args.checkpoint = str(Path(args.checkpoint).resolve())

    rows = []
    for n in args.tracks:
        print(f"{n} tracks ...", file=sys.stderr, flush=True)
        rows.append(run_once(args, n))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    alone = isolated(args, rows)
    print(table(rows, alone))
    print(f"\n{args.hypotheses} hypotheses x 2 s, {args.rate:g} predictions/s per track asked, {args.input_rate:g} Hz "
          f"per person in, {args.seconds:g} s measured per row after {args.warmup:g} s, {os.cpu_count()} CPUs; "
          f"{'extra: ' + args.extra if args.extra else 'the shipped config'}.")
    save(args.json, {"checkpoint": args.checkpoint, "hypotheses": args.hypotheses, "rate_hz": args.rate,
                     "input_rate_hz": args.input_rate, "seconds": args.seconds, "warmup": args.warmup,
                     "extra": args.extra, "recording": not args.no_recording, "rows": rows, "alone_ms": alone},
         "bench.pipeline", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
