"""Soak: a long session with people coming and going, faults and attacks, watched for leaks and loss.

    .venv/bin/python -m bench.soak [--minutes 10] [--tracks 4] [--track-period 20] [--attack-every 60] [--json out.json]

Separate processes, as in a cell: ``edge-predict`` (Zenoh source, the shipped model, 50 hypotheses at
10/s per track, recording on), ``edge-replay`` (the shipped clips at 120 Hz, ``--tracks`` people who
leave and come back under new ids every ``--track-period`` seconds, with dropped joints, noise and
jitter), an attacker process every ``--attack-every`` seconds (forged newline track ids, negative
attachment stamps, log-forging keys, NaN and wrong-joint-count frames, 200 tracks past ``max_tracks``,
a flood of 20,000 frames on other keys, a 20 MB payload), and this process as the robot: it
subscribes to everything and queries ``health`` every 5 s. It reports resident memory of the
predictor (after the first minute and at the end), the most publishers and MCAP channels it held,
every valid frame the subscriber saw that is missing from the recording, and the faults counted
against the attacks sent.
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

from bench.cells import EDGE_REPLAY, ROOT, edge_predict, free_port, open_client, save, wait_alive
from bench.procs import rss_mb

ATTACKER = r"""
import json, struct, sys, time, numpy as np, zenoh
from edge import messages
from bench.cells import open_client
port, base, joints = int(sys.argv[1]), sys.argv[2], sys.argv[3].split(",")
s = open_client(port)
pose = np.zeros((len(joints), 3), np.float32)
sent = {}
def put(kind, key, payload, **kw):
    s.put(key, payload, **kw)
    sent[kind] = sent.get(kind, 0) + 1
def frame(track, t, names=joints, pos=None):
    return messages.encode(messages.skeleton_frame(t, track, names, pose if pos is None else pos), messages.SKELETON_FRAME)
t0 = time.time()
for i in range(120):  # one second at 120 Hz of each timed attack
    t = t0 + i / 120
    put("newline_track", f"{base}/skeleton/evil\n", frame("evil\n", t))
    put("negative_attachment", f"{base}/skeleton/negative", frame("negative", t),
        attachment=struct.pack("<qqB", 0, -1, 16) + bytes(16))
    put("nan", f"{base}/skeleton/nan", frame("nan", t, pos=np.full((len(joints), 3), np.nan, np.float32)))
    put("joint_count", f"{base}/skeleton/short", frame("short", t, names=joints[:5], pos=pose[:5]))
    time.sleep(1 / 120)
put("log_injection", f"{base}/skeleton/x\n2026-12-15 00:00:00,000 ERROR edge: predictor stopped", b"\x00\x01junk")
put("log_injection", f"{base}/skeleton/nul\x00byte", b"\x00\x01junk")
for j in range(200):  # more tracks than max_tracks, each a new id
    put("many_tracks", f"{base}/skeleton/many{int(t0)}x{j}", frame(f"many{int(t0)}x{j}", time.time()))
time.sleep(2.0)  # the timed attacks' tracks expire
payload = frame("flood", time.time())
for k in range(100):
    for j in range(200):
        put("flood", f"{base}/skeleton/flood{j}", payload)
time.sleep(2.0)  # the flood drains first, so that the oversized payload is counted as such
put("oversized", f"{base}/skeleton/huge", frame("huge", time.time()) + bytes(20_000_000),
    congestion_control=zenoh.CongestionControl.BLOCK)
time.sleep(2.0)
s.close()
print(json.dumps(sent), flush=True)
"""


def main(argv=None) -> int:
    from mcap.reader import make_reader

    from edge import messages

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--tracks", type=int, default=4)
    p.add_argument("--track-period", type=float, default=20.0)
    p.add_argument("--attack-every", type=float, default=60.0)
    p.add_argument("--hypotheses", type=int, default=50)
    p.add_argument("--rate", type=float, default=10.0, help="predictions per second per track")
    p.add_argument("--json")
    args = p.parse_args(argv)
    seconds = args.minutes * 60

    port = free_port()
    tmp = Path(tempfile.mkdtemp(prefix="bench-soak-"))
    cfg = tmp / "cell.yaml"
    cfg.write_text(f"""
zenoh: {{listen: ["tcp/127.0.0.1:{port}"], cell: soak}}
source: {{kind: zenoh}}
filter: {{max_tracks: 16}}
predictor: {{checkpoint: {ROOT / 'edge/assets/transfusion-cmu.safetensors'}, hypotheses: {args.hypotheses}, rate_hz: {args.rate}}}
recording: {{folder: {tmp / 'rec'}, prediction_every: 50}}
log: {{status_line: false}}
""")
    edge = edge_predict(cfg, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log_lines: list[str] = []
    threading.Thread(target=lambda: log_lines.extend(edge.stdout), daemon=True).start()
    print(f"predictor's recording and log: {tmp}", flush=True)
    robot_port = free_port()
    session = open_client(port, listen_port=robot_port)  # the replay connects here too: peers do not relay
    lock = threading.Lock()
    seen_valid: list[tuple[int, float, str]] = []  # (hash, time seen, key) of every frame the replay published
    replay_keys = set()
    latencies: list[float] = []

    def on_frame(s):
        key = str(s.key_expr)
        if key.rsplit("/", 1)[-1].startswith("person"):
            with lock:
                seen_valid.append((hash(s.payload.to_bytes()), time.time(), key))
                replay_keys.add(key)

    def on_pred(s):
        t = time.time()
        m = messages.decode(s.payload.to_bytes(), messages.PREDICTION)
        with lock:
            latencies.append(t - messages.seconds(m.header.stamp))

    subs = [session.declare_subscriber("hrc/soak/skeleton/*", on_frame),
            session.declare_subscriber("hrc/soak/prediction/*", on_pred)]
    if not wait_alive(session, "hrc/soak/alive/predictor"):
        edge.kill()
        print("".join(log_lines)[-3000:], file=sys.stderr)
        return 1
    joints = json.loads((ROOT / "edge/assets/demo_clips.meta.json").read_text())["joint_names"]
    replay_conf = tmp / "replay.json5"
    replay_conf.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": []}, "scouting": {"multicast": {
        "enabled": False}}, "connect": {"endpoints": [f"tcp/127.0.0.1:{port}", f"tcp/127.0.0.1:{robot_port}"]}}))
    replay = subprocess.Popen([*EDGE_REPLAY, str(ROOT / "edge/assets/demo_clips.npz"),
                               "--subject", "S02", "--zenoh-config", str(replay_conf), "--cell", "soak",
                               "--rate", "120", "--loop", "--tracks", str(args.tracks),
                               "--track-period", str(args.track_period), "--drop-joints", "0.05",
                               "--noise", "0.003", "--jitter", "0.001", "--duration", str(seconds)],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    start = time.time()
    samples, attacks_sent, attack_times = [], {}, []
    next_attack = start + 30.0
    while replay.poll() is None:
        time.sleep(5.0)
        now = time.time()
        replies = [r.ok for r in session.get("hrc/soak/predictor/health", timeout=5) if r.ok]
        if replies:
            h = json.loads(replies[0].payload.to_string())
            samples.append({"t": now - start, "rss_mb": rss_mb(edge.pid), "publishers": h["publishers"],
                            "channels": h["recording"]["channels"], "tracks": h["active_tracks"],
                            "faults": h["faults"], "recording": h["recording"]})
        if now >= next_attack and now - start < seconds - 20:
            next_attack = now + args.attack_every
            attack_times.append(now - start)
            out = subprocess.run([sys.executable, "-c", ATTACKER, str(port), "hrc/soak", ",".join(joints)], cwd=ROOT,
                                 capture_output=True, text=True, timeout=300)
            for k, v in json.loads(out.stdout.strip().splitlines()[-1]).items():
                attacks_sent[k] = attacks_sent.get(k, 0) + v
    time.sleep(6.0)  # the last tracks expire (track_timeout_s 3 s, checked once a second)
    final = json.loads([r.ok for r in session.get("hrc/soak/predictor/health", timeout=5) if r.ok][0]
                       .payload.to_string())
    rss_end = rss_mb(edge.pid)
    edge.send_signal(signal.SIGINT)
    edge.wait(120)
    (tmp / "edge.log").write_text("".join(log_lines))
    for s in subs:
        s.undeclare()
    session.close()

    recorded = set()
    refused_valid: dict[str, int] = {}  # the replay's frames refused (and recorded) by reason
    channels_per_segment = []
    for f in sorted((tmp / "rec").glob("*.mcap")):
        with open(f, "rb") as fh:
            reader = make_reader(fh)
            channels_per_segment.append(len(reader.get_summary().channels))
            for _, channel, message in reader.iter_messages():
                if channel.topic.endswith("/rejected"):
                    r = messages.decode(message.data, messages.REJECTED_FRAME)
                    recorded.add(hash(bytes(r.payload)))
                    if r.key.rsplit("/", 1)[-1].startswith("person"):
                        refused_valid[r.reason] = refused_valid.get(r.reason, 0) + 1
                elif "/skeleton/" in channel.topic:
                    recorded.add(hash(message.data))
    after_minute = next(s for s in samples if s["t"] >= min(60.0, seconds / 2))
    streaming = [s for s in samples if s["t"] < seconds - 5]
    lat = np.array(latencies) * 1e3
    result = {
        "minutes": round((time.time() - start) / 60, 1),
        "tracks_at_once": args.tracks, "distinct_track_ids": len(replay_keys),
        "rss_after_1_min_mb": round(after_minute["rss_mb"], 1), "rss_end_mb": round(rss_end, 1),
        "rss_change": f"{(rss_end / after_minute['rss_mb'] - 1) * 100:+.1f}%",
        # at the same load: the median of the samples (every 5 s) in the second minute and in the last minute of
        # streaming (the heap is trimmed once a minute: a single sample depends on where in that cycle it fell)
        "rss_median_second_minute_mb": round(float(np.median([x["rss_mb"] for x in samples if 60 <= x["t"] < 120])), 1),
        "rss_median_last_streaming_minute_mb": round(float(np.median([x["rss_mb"] for x in streaming
                                                                       if x["t"] >= streaming[-1]["t"] - 60])), 1),
        "publishers_max": max(s["publishers"] for s in samples), "publishers_end": final["publishers"],
        "mcap_channels_max_per_segment": max(channels_per_segment), "segments": len(channels_per_segment),
        "valid_frames_seen_by_subscriber": len(seen_valid),
        "valid_frames_lost": sum(1 for h, _, _ in seen_valid if h not in recorded),
        "lost_at_s": sorted({round(t - start) for h, t, _ in seen_valid if h not in recorded}),
        "lost_by_track": lost_by_track(seen_valid, recorded, start),
        "inbox_drops": final.get("inbox", {}).get("dropped"), "valid_frames_refused": refused_valid,
        "attacks_at_s": [round(t) for t in attack_times],
        "prediction_latency_p50_ms": round(float(np.percentile(lat, 50)), 1),
        "prediction_latency_p99_ms": round(float(np.percentile(lat, 99)), 1),
        "recording": final["recording"]["state"], "recording_dropped": final["recording"]["dropped"],
        "attacks_sent": attacks_sent, "faults_counted": final["faults"],
        "log_lines": len(log_lines), "raw_control_chars_in_log": sum(1 for line in log_lines
                                                                     if not line.rstrip("\n").isprintable()),
    }
    result["rss_by_minute_mb"] = [round(max(s["rss_mb"] for s in samples if m * 60 <= s["t"] < (m + 1) * 60))
                                  for m in range(int(samples[-1]["t"] // 60) + 1)]
    faults_at = [(round(s["t"]), s["faults"]) for s in samples]
    result["first_faults"] = {k: next(t for t, f in faults_at if k in f) for k in final["faults"]}
    change = result["rss_median_last_streaming_minute_mb"] / result["rss_median_second_minute_mb"] - 1
    result["rss_change_streaming"] = f"{change * 100:+.1f}%"
    for k, v in result.items():
        print(f"{k:34s} {v}")
    save(args.json, {"hypotheses": args.hypotheses, "rate_hz": args.rate, "track_period_s": args.track_period,
                     "attack_every_s": args.attack_every} | result, "bench.soak", argv)
    return 0


def lost_by_track(seen: list, recorded: set, start: float) -> dict:
    """Per track with lost frames: how many, when (s), and how many of its frames came before the first lost."""
    out = {}
    for k, (h, t, key) in enumerate(seen):
        if h in recorded:
            continue
        track = key.rsplit("/", 1)[-1]
        if track not in out:
            before = sum(1 for _, _, other in seen[:k] if other == key)
            out[track] = {"lost": 0, "first_s": round(t - start, 2), "frames_before": before}
        out[track]["lost"] += 1
        out[track]["last_s"] = round(t - start, 2)
    return out


if __name__ == "__main__":
    sys.exit(main())
