"""Soak: a long session with people coming and going, faults and attacks, watched for leaks and loss.

    .venv/bin/python -m bench.soak [--minutes 10] [--tracks 4] [--track-period 20] [--attack-every 60] [--json out.json]
    .venv/bin/python -m bench.soak --minutes 60 --router --swap-every 600 --swap-first 300 --kill-model-at 1200 \
        --restart-router-at 2400 --json bench/results/soak-hour.json      # the hour under load, faults of the box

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

Faults of the box itself, each at a time of the run: ``--router`` puts a Zenoh router (a process of its own)
between everyone, the cell a client of it, and ``--restart-router-at`` SIGKILLs it and starts it again on the same
port ``--router-outage`` seconds later; ``--swap-every`` asks for a hot swap (the shipped model and a copy of it
with one more metadata entry, so another digest, renamed in turn over the configured file); ``--kill-model-at``
SIGKILLs one of the model processes. Per minute it reports the predictions per person, the longest gap in a
person's predictions, the latency p99, the resident memory (median of the 5-s samples) and the valid frames seen
and lost; and whether every recording file was finalised.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from bench.cells import EDGE_REPLAY, ROOT, edge_predict, free_port, open_client, save, wait_alive
from bench.procs import children, rss_mb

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

ROUTER = """
import signal, sys, zenoh
from edge.io.zenoh_session import layered_config
session = zenoh.open(layered_config(mode="router", listen=[sys.argv[1]], multicast_scouting=False,
                                    shared_memory=False))
print("router up", flush=True)
signal.sigwait({signal.SIGINT, signal.SIGTERM})
session.close()
"""
RECONNECT_S = 0.5  # every client's retry period (the cell's default zenoh.reconnect_s)


def start_router(port: int) -> subprocess.Popen:
    """A Zenoh router on ``tcp/127.0.0.1:<port>``, a process of its own, once it listens."""
    proc = subprocess.Popen([sys.executable, "-c", ROUTER, f"tcp/127.0.0.1:{port}"], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)
    if proc.stdout.readline().strip() != "router up":
        raise RuntimeError(f"the router did not start (exit {proc.poll()})")
    return proc


def router_client_conf(port: int) -> dict:
    """A Zenoh client of the router on ``port`` that tries it again as often as the cell does (JSON5 as a dict)."""
    period = int(RECONNECT_S * 1000)
    return {"mode": "client", "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}},
            "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"],
                        "retry": {"period_init_ms": period, "period_max_ms": period, "period_increase_factor": 1.0}}}


def swap_copy(shipped: Path, out: Path) -> None:
    """``shipped`` re-saved with one more entry in its ``info`` metadata: the same network and calibration under
    another digest, so that swapping between the two is a full load, check, warm-up and switch."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(shipped), "pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118  (safe_open has no __iter__)
    info = json.loads(meta["info"])
    meta["info"] = json.dumps(info | {"copy_of": shipped.name})
    save_file(tensors, str(out), metadata=meta)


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
    p.add_argument("--router", action="store_true", help="everyone a client of a Zenoh router of its own")
    p.add_argument("--restart-router-at", type=float, default=0.0, help="seconds into the run (needs --router)")
    p.add_argument("--router-outage", type=float, default=5.0, help="seconds the router is gone")
    p.add_argument("--swap-every", type=float, default=0.0, help="seconds between hot swaps (0: none)")
    p.add_argument("--swap-first", type=float, help="seconds into the run of the first swap (default --swap-every)")
    p.add_argument("--kill-model-at", type=float, default=0.0, help="seconds into the run: SIGKILL a model process")
    p.add_argument("--json")
    args = p.parse_args(argv)
    if args.restart_router_at and not args.router:
        p.error("--restart-router-at needs --router")
    seconds = args.minutes * 60

    port = free_port()
    tmp = Path(tempfile.mkdtemp(prefix="bench-soak-"))
    shipped = ROOT / "edge/assets/transfusion-cmu.safetensors"
    models = [shipped]
    checkpoint = shipped
    if args.swap_every:
        models = [tmp / "model-a.safetensors", tmp / "model-b.safetensors"]
        shutil.copyfile(shipped, models[0])
        swap_copy(shipped, models[1])
        checkpoint = tmp / "model.safetensors"
        shutil.copyfile(models[0], checkpoint)
    router = start_router(port) if args.router else None
    zenoh_yaml = (f'mode: client, connect: ["tcp/127.0.0.1:{port}"], listen: []' if router
                  else f'listen: ["tcp/127.0.0.1:{port}"]')
    cfg = tmp / "cell.yaml"
    cfg.write_text(f"""
zenoh: {{{zenoh_yaml}, cell: soak}}
source: {{kind: zenoh}}
filter: {{max_tracks: 16}}
predictor: {{checkpoint: {checkpoint}, hypotheses: {args.hypotheses}, rate_hz: {args.rate}}}
recording: {{folder: {tmp / 'rec'}, prediction_every: 50}}
log: {{status_line: false}}
""")
    edge = edge_predict(cfg, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log_lines: list[str] = []
    threading.Thread(target=lambda: log_lines.extend(edge.stdout), daemon=True).start()
    print(f"predictor's recording and log: {tmp}", flush=True)
    robot_port = free_port()
    if router:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(router_client_conf(port))))
    else:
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

    predictions: list[tuple[float, str, float, str]] = []  # (time received, track, latency s, model)

    def on_pred(s):
        t = time.time()
        m = messages.decode(s.payload.to_bytes(), messages.PREDICTION)
        with lock:
            latencies.append(t - messages.seconds(m.header.stamp))
            predictions.append((t, str(s.key_expr).rsplit("/", 1)[-1], t - messages.seconds(m.header.stamp),
                                m.model))

    subs = [session.declare_subscriber("hrc/soak/skeleton/*", on_frame),
            session.declare_subscriber("hrc/soak/prediction/*", on_pred)]
    if not wait_alive(session, "hrc/soak/alive/predictor"):
        edge.kill()
        print("".join(log_lines)[-3000:], file=sys.stderr)
        return 1
    joints = json.loads((ROOT / "edge/assets/demo_clips.meta.json").read_text())["joint_names"]
    replay_conf = tmp / "replay.json5"
    replay_conf.write_text(json.dumps(router_client_conf(port) if router else {
        "mode": "peer", "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}", f"tcp/127.0.0.1:{robot_port}"]}}))
    replay = subprocess.Popen([*EDGE_REPLAY, str(ROOT / "edge/assets/demo_clips.npz"),
                               "--subject", "S02", "--zenoh-config", str(replay_conf), "--cell", "soak",
                               "--rate", "120", "--loop", "--tracks", str(args.tracks),
                               "--track-period", str(args.track_period), "--drop-joints", "0.05",
                               "--noise", "0.003", "--jitter", "0.001", "--duration", str(seconds)],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    start = time.time()
    samples, attacks_sent, attack_times = [], {}, []
    next_attack = start + 30.0
    events: dict = {"swaps": [], "model_killed": None, "router": None}
    first = args.swap_every if args.swap_first is None else args.swap_first
    next_swap = start + first if args.swap_every else float("inf")
    kill_at = start + args.kill_model_at if args.kill_model_at else float("inf")
    router_at = start + args.restart_router_at if args.restart_router_at else float("inf")
    while replay.poll() is None:
        time.sleep(5.0)
        now = time.time()
        if now >= next_swap and now - start < seconds - 30:
            serving = len(events["swaps"]) % 2  # models[serving] serves: rename the other over the configured file
            staged = checkpoint.with_suffix(".new")
            shutil.copyfile(models[1 - serving], staged)
            staged.replace(checkpoint)
            events["swaps"].append({"at_s": round(now - start, 1), "to": models[1 - serving].name})
            next_swap += args.swap_every
        if now >= kill_at:
            kill_at = float("inf")
            pid = children(edge.pid)[0]
            os.kill(pid, signal.SIGKILL)
            events["model_killed"] = {"at_s": round(now - start, 1), "pid": pid}
        if now >= router_at:
            router_at = float("inf")
            router.send_signal(signal.SIGKILL)
            router.wait()
            gone = time.time()
            time.sleep(args.router_outage)
            router = start_router(port)
            events["router"] = {"killed_at_s": round(gone - start, 2), "back_at_s": round(time.time() - start, 2)}
            continue
        try:
            replies = [r.ok for r in session.get("hrc/soak/predictor/health", timeout=5) if r.ok]
        except zenoh.ZError:  # the router is being restarted
            replies = []
        if replies:
            h = json.loads(replies[0].payload.to_string())
            samples.append({"t": now - start, "rss_mb": rss_mb(edge.pid), "publishers": h["publishers"],
                            "model_swaps": h.get("model_swaps"), "model": h.get("model"), "zenoh": h.get("zenoh"),
                            "channels": h["recording"]["channels"], "tracks": h["active_tracks"],
                            "faults": h["faults"], "recording": h["recording"]})
        if now >= next_attack and now - start < seconds - 20:
            next_attack = now + args.attack_every
            attack_times.append(now - start)
            out = subprocess.run([sys.executable, "-c", ATTACKER, str(port), "hrc/soak", ",".join(joints)], cwd=ROOT,
                                 capture_output=True, text=True, timeout=300, check=True)
            for k, v in json.loads(out.stdout.strip().splitlines()[-1]).items():
                attacks_sent[k] = attacks_sent.get(k, 0) + v
    time.sleep(6.0)  # the last tracks expire (track_timeout_s 3 s, checked once a second)
    final = None
    for _ in range(6):  # after a router restart the robot's session may still be finding its way back
        replies = [r.ok for r in session.get("hrc/soak/predictor/health", timeout=5) if r.ok]
        if replies:
            final = json.loads(replies[0].payload.to_string())
            break
    if final is None:
        raise RuntimeError("no health reply at the end of the run")
    rss_end = rss_mb(edge.pid)
    edge.send_signal(signal.SIGINT)
    stopped = time.time()
    edge.wait(120)
    exit_s = time.time() - stopped
    (tmp / "edge.log").write_text("".join(log_lines))
    for s in subs:
        s.undeclare()
    session.close()
    if router:
        router.send_signal(signal.SIGTERM)
        router.wait(10)

    recorded = set()
    refused_valid: dict[str, int] = {}  # the replay's frames refused (and recorded) by reason
    channels_per_segment, finalised = [], 0
    for f in sorted((tmp / "rec").glob("*.mcap")):
        with open(f, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()  # None: the file was not finalised (edge-recover would rebuild it)
            finalised += summary is not None
            channels_per_segment.append(len(summary.channels) if summary else 0)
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
    result["segments_finalised"] = finalised
    result["exit_s"] = round(exit_s, 2)
    result["exit_code"] = edge.returncode
    outage = None
    if events["router"]:
        outage = (events["router"]["killed_at_s"], events["router"]["back_at_s"] + 2.0)
    result["valid_frames_lost_outside_router_outage"] = sum(
        1 for h, t, _ in seen_valid if h not in recorded and not (outage and outage[0] <= t - start <= outage[1]))
    people = [x for x in predictions if x[1].startswith("person")]  # the replay's people, not the attacker's ids
    result["per_minute"] = per_minute(samples, people, seen_valid, recorded, start, args.tracks)
    result |= box_faults(events, people, log_lines, samples, start)
    if len(result["per_minute"]) >= 20:  # the last 10 minutes of streaming against minutes 10-20 (the first swap's)
        rss = [x["rss_mb"] for x in samples if 600 <= x["t"] < 1200]
        last = [x["rss_mb"] for x in streaming if x["t"] >= streaming[-1]["t"] - 600]
        result["rss_median_minutes_10_20_mb"] = round(float(np.median(rss)), 1)
        result["rss_median_last_10_minutes_mb"] = round(float(np.median(last)), 1)
        result["rss_last_10_against_10_20"] = f"{(np.median(last) / np.median(rss) - 1) * 100:+.1f}%"
    for k, v in result.items():
        print(f"{k:34s} {v}")
    save(args.json, {"hypotheses": args.hypotheses, "rate_hz": args.rate, "track_period_s": args.track_period,
                     "attack_every_s": args.attack_every} | result, "bench.soak", argv)
    return 0


def per_minute(samples: list, predictions: list, seen: list, recorded: set, start: float, tracks: int) -> list:
    """Per minute of the run, of the replay's people's ``predictions``: predictions per person (of ``tracks`` at
    once), the longest gap between two predictions of one track (each person comes back under a new id), the
    latency p50/p99, the
    resident memory (median of the samples), valid frames seen by the robot's subscriber and lost."""
    rows = []
    last_of: dict[str, float] = {}
    gaps: dict[int, float] = {}
    for t, track, _, _ in predictions:
        minute = int((t - start) // 60)
        if track in last_of:
            gaps[minute] = max(gaps.get(minute, 0.0), t - last_of[track])
        last_of[track] = t
    minutes = int(max(t for t, *_ in predictions) - start) // 60 + 1 if predictions else 0
    pred_minute = np.array([int((t - start) // 60) for t, *_ in predictions], np.int64)
    pred_latency = np.array([x[2] * 1e3 for x in predictions])
    seen_minute = np.array([int((t - start) // 60) for _, t, _ in seen], np.int64)
    seen_lost = np.array([h not in recorded for h, _, _ in seen], bool)
    for m in range(minutes):
        lat = pred_latency[pred_minute == m]
        rss = [x["rss_mb"] for x in samples if m * 60 <= x["t"] < (m + 1) * 60]
        in_minute = seen_minute == m
        rows.append({"minute": m, "predictions_per_person": round(len(lat) / tracks),
                     "longest_gap_s": round(gaps.get(m, 0.0), 2),
                     "latency_p50_ms": round(float(np.percentile(lat, 50)), 1) if len(lat) else None,
                     "latency_p99_ms": round(float(np.percentile(lat, 99)), 1) if len(lat) else None,
                     "rss_mb": round(float(np.median(rss)), 1) if rss else None,
                     "frames_seen": int(in_minute.sum()), "frames_lost": int((in_minute & seen_lost).sum())})
    return rows


def box_faults(events: dict, predictions: list, log_lines: list[str], samples: list, start: float) -> dict:
    """What each fault of the box did: every swap (when the first prediction of the new model came, the longest
    gap of a track around it), the model process killed (its restart in the log, the gap), the router (the
    outage, the first prediction after its return, the status line and health)."""
    log = "".join(log_lines)

    def longest_gap(t0: float, t1: float) -> float:
        last, worst = {}, 0.0
        for t, track, _, _ in predictions:
            if t0 <= t - start <= t1:
                if track in last:
                    worst = max(worst, t - last[track])
                last[track] = t
        return round(worst, 2)

    out: dict = {"swaps": []}
    for swap in events["swaps"]:
        before = next((model for t, _, _, model in reversed(predictions) if t - start < swap["at_s"]), None)
        first = next((t - start for t, _, _, model in predictions if t - start >= swap["at_s"] and model != before),
                     None)
        out["swaps"].append(swap | {"new_model_first_prediction_s": round(first, 1) if first else None,
                                    "longest_gap_s": longest_gap(swap["at_s"] - 5, swap["at_s"] + 15)})
    out["model_swaps_counted"] = samples[-1]["model_swaps"] if samples else None
    if events["model_killed"]:
        kill = events["model_killed"]
        again = re.search(rf"model process \d+ started again in ([\d.]+) s, in place of {kill['pid']}", log)
        out["model_process_killed"] = kill | {
            "restarted_in_s": float(again.group(1)) if again else None,
            "ended_line": bool(re.search(rf"model process {kill['pid']} ended \(killed by SIGKILL\)", log)),
            "longest_gap_s": longest_gap(kill["at_s"] - 5, kill["at_s"] + 30)}
    if events["router"]:
        r = events["router"]
        first = next((t - start for t, *_ in predictions if t - start > r["back_at_s"]), None)
        out["router_restart"] = r | {
            "first_prediction_after_return_s": round(first - r["back_at_s"], 2) if first else None,
            "log": [line.strip()[:240] for line in log_lines if "zenoh: disconnected" in line
                    or "zenoh: connected again" in line],
            "health_zenoh_end": samples[-1].get("zenoh") if samples else None}
    return out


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
