"""Hostile input against the real ``edge-predict`` (real Zenoh on loopback, the shipped model, real MCAP).

One predictor runs for the module while a valid person, ``good``, streams at 120 Hz from an independent
publisher, and an attacker on the same session sends what a hostile publisher would try: a track id
with a final newline, attachments with a negative source timestamp, keys that forge log lines, a flood
of 20,000 frames on other keys, a 20 MB payload, and more tracks than allowed. Each test then checks
one defence on what a robot would see (predictions, health), on the recording and on the log.
"""

from __future__ import annotations

import json
import logging
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from edge import messages
from edge.runtime.app import EdgeApp
from edge.config import CellConfig
from edge.typedconfig import from_dict
from tests.conftest import SAMPLE, SHIPPED_CHECKPOINT, free_port
from tests.zenoh_util import Collector, Streamer, open_client, wait_connected

BASE = "hrc/hostile"
INJECTED = "x\n2026-12-15 00:00:00,000 ERROR edge: predictor stopped"
FLOOD_KEYS, FLOOD_PER_KEY = 200, 100  # 20,000 frames
FLOODER = """
import sys, time, zenoh
from tests.zenoh_util import open_client
frame, huge = (bytes.fromhex(sys.stdin.readline().strip()) for _ in range(2))
session = open_client({port})
print("flooding", flush=True)
for _ in range({per_key}):
    for j in range({keys}):
        session.put(f"{base}/skeleton/flood{{j}}", frame)
session.put("{base}/skeleton/huge", huge + bytes(20_000_000), congestion_control=zenoh.CongestionControl.BLOCK)
time.sleep(2.0)  # closing at once could drop what is still being sent
session.close()
"""


def _strict_json(text: str):
    def refuse(name):
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def _health(client):
    replies = [r.ok for r in client.get(f"{BASE}/predictor/health", timeout=5) if r.ok]
    assert replies, "no health reply"
    return replies[0]


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    from trainer.data.dataset import load_dataset

    tmp = tmp_path_factory.mktemp("hostile")
    port = free_port()
    cfg = from_dict(CellConfig, {
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "cell": "hostile"},
        "source": {"kind": "zenoh"},
        "filter": {"track_timeout_s": 1.0, "max_tracks": 8},
        "predictor": {"checkpoint": str(SHIPPED_CHECKPOINT), "hypotheses": 8, "rate_hz": 5, "seed": 0},
        "recording": {"folder": str(tmp / "rec"), "flush_s": 0.25, "prediction_every": 1},
        "log": {"status_line": False},
    }, "test")
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record)

    keep = Keep(logging.INFO)
    logging.getLogger().addHandler(keep)
    app = EdgeApp(cfg).start()
    client = open_client(port)
    wait_connected(client, f"{BASE}/alive/predictor")
    early_health = _health(client)
    preds = Collector(client, f"{BASE}/prediction/**")
    data = load_dataset(SAMPLE)
    joints = list(data.skeleton.joint_names)
    walk = data.clips["S35"]["35_02"]
    s = Streamer(client, BASE, joints)
    now = time.time
    pose = walk[0]

    def frame(track, t=None):
        return s.frame(track, now() if t is None else t, pose)

    flood_payload = frame("flood")
    publishers_seen = []
    flood_started = []

    def flood():  # another process, as an attacker would be (in this one it would also take this GIL)
        script = FLOODER.format(port=port, base=BASE, keys=FLOOD_KEYS, per_key=FLOOD_PER_KEY)
        with subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True) as proc:
            proc.stdin.write(flood_payload.hex() + "\n" + frame("huge").hex() + "\n")
            proc.stdin.flush()
            assert proc.stdout.readline().strip() == "flooding"
            flood_started.append(now())
            proc.communicate(timeout=120)

    flooder = threading.Thread(target=flood)
    t0 = now()

    def between(i):
        if 60 <= i < 200:  # a forged track id with a final newline, on a key that ends in one
            client.put(f"{BASE}/skeleton/evil\n", frame("evil\n", t0 + i / 120))
        if 60 <= i < 200:  # valid frames whose attachment carries a negative source timestamp
            att = struct.pack("<qqB", 0, -1, 16) + bytes(16)
            client.put(f"{BASE}/skeleton/negative", frame("negative", t0 + i / 120), attachment=att)
        if i == 30:  # keys that would forge a log line, or put a NUL into it
            client.put(f"{BASE}/skeleton/{INJECTED}", b"\x00\x01junk")
            client.put(f"{BASE}/skeleton/nul\x00byte", b"\x00\x01junk")
        if 120 <= i < 200:  # a short-lived track: it appears, is predicted, and expires
            s.put("shortlived", frame("shortlived", t0 + i / 120))
        if i == 200:  # from another process, while good streams on: 20,000 frames as fast as possible on 200
            flooder.start()  # other keys, then one 20 MB payload
        if i % 60 == 0:
            publishers_seen.append((i, _strict_json(_health(client).payload.to_string())["publishers"]))

    s.stream({"good": walk}, seconds=7.0, between=between)
    flooder.join()
    time.sleep(1.5)
    late_health = _health(client)
    app.stop()
    logging.getLogger().removeHandler(keep)
    yield {"app": app, "sent": s.sent, "preds": preds.samples, "early_health": early_health, "t0": t0,
           "late_health": late_health, "files": app.recorder.files, "records": records,
           "publishers_seen": publishers_seen, "flood_started": flood_started[0]}
    preds.close()
    s.close()
    client.close()


def _good_predictions(run):
    out = []
    for key, payload, _, arrived in run["preds"]:
        if key == f"{BASE}/prediction/good":
            msg = messages.decode(payload, messages.PREDICTION)
            out.append((messages.seconds(msg.header.stamp), arrived))
    return out


def _recording(run):
    topics, rejected, raw = {}, [], []
    for f in run["files"]:
        with open(f, "rb") as fh:
            reader = make_reader(fh)
            assert reader.get_summary() is not None  # finalised, readable by the plain mcap reader
            for schema, channel, message in reader.iter_messages():
                topics[channel.topic] = topics.get(channel.topic, 0) + 1
                if channel.topic.endswith("/rejected"):
                    rejected.append(messages.decode(message.data, messages.REJECTED_FRAME))
                elif "/skeleton/" in channel.topic:
                    raw.append((channel.topic, message.data))
    return topics, rejected, raw


@pytest.mark.e2e
def test_a_track_id_with_a_final_newline_is_refused(attacked):
    keys = {k for k, *_ in attacked["preds"]}
    assert not any("evil" in k for k in keys), keys
    faults = _strict_json(attacked["late_health"].payload.to_string())["faults"]
    assert faults.get("unknown_key", 0) >= 100


@pytest.mark.e2e
def test_a_negative_attachment_timestamp_does_not_stop_the_recording(attacked):
    topics, rejected, raw = _recording(attacked)
    good_sent = [p for k, p, _ in attacked["sent"] if k == f"{BASE}/skeleton/good"]
    good_recorded = [p for topic, p in raw if topic == f"/{BASE}/skeleton/good"]
    assert good_recorded == good_sent  # every valid frame, in order, also those after the attack
    negative = [p for topic, p in raw if topic == f"/{BASE}/skeleton/negative"]
    assert len(negative) == 140  # the frames themselves are valid: recorded, with the receive time instead
    assert any(r.reason == "attachment" for r in rejected)
    health = _strict_json(attacked["late_health"].payload.to_string())
    assert health["recording"]["state"] == "ok" and health["recording"]["dropped"] == 0


@pytest.mark.e2e
def test_a_flood_on_other_keys_costs_only_its_own_frames(attacked):
    _, rejected, _ = _recording(attacked)
    refused = [(r.reason, r.detail) for r in rejected if r.key == f"{BASE}/skeleton/good"
               and "(frame used)" not in r.detail]
    assert not refused, refused[:5]  # none of good's frames refused
    flood_start = attacked["flood_started"]
    during = [arrived - stamp for stamp, arrived in _good_predictions(attacked)
              if flood_start <= arrived <= flood_start + 4.0]
    assert len(during) >= 8, during  # good kept its rate (5/s) through the flood ...
    # ... and its latency (a flood queued ahead of good's frames would add seconds); what remains is this
    # process's GIL, shared with 20,000 callbacks. The bounds leave room for a loaded 2-core machine
    assert np.median(during) < 0.5 and max(during) < 2.0, f"good's latency during the flood: {during}"
    faults = _strict_json(attacked["late_health"].payload.to_string())["faults"]
    counted = sum(faults.values())
    # the flood was counted: what reached the predictor (the attacker's Zenoh drops part of its 20,000 under
    # congestion, more on a busier machine) is refused or dropped, and counted
    assert counted >= 5_000 and faults.get("unknown_track", 0) + faults.get("backlog", 0) >= 5_000, faults


@pytest.mark.e2e
def test_an_oversized_payload_is_refused_before_decoding(attacked):
    _, rejected, _ = _recording(attacked)
    huge = [r for r in rejected if r.key == f"{BASE}/skeleton/huge"]
    assert [r.reason for r in huge] == ["oversized"]
    assert len(huge[0].payload) <= 4096 and "20000" in huge[0].detail


@pytest.mark.e2e
def test_the_health_reply_is_strict_json_with_its_encoding(attacked):
    early = attacked["early_health"]
    body = _strict_json(early.payload.to_string())  # before any prediction: no NaN in it
    assert body["latency_p99_ms"] is None and body["predictions_published"] == 0
    assert str(early.encoding).startswith("application/json")
    late = _strict_json(attacked["late_health"].payload.to_string())
    assert late["latency_p99_ms"] > 0


@pytest.mark.e2e
def test_untrusted_strings_are_logged_escaped_and_faults_sparingly(attacked):
    lines = [r.getMessage() for r in attacked["records"]]
    assert not [m for m in lines if "\n" in m or "\x00" in m]
    assert any(r"\n2026-12-15" in m for m in lines)  # the forged key is there, escaped
    warnings = [r for r in attacked["records"] if r.levelno >= logging.WARNING and r.getMessage().startswith("fault")]
    assert len(warnings) <= 20, [w.getMessage()[:120] for w in warnings]  # once per kind (per minute), not per key


@pytest.mark.e2e
def test_expired_tracks_release_their_publishers_and_channels_stay_bounded(attacked):
    seen = dict(attacked["publishers_seen"])
    # shortlived was predicted (a publisher of its own) and expired one second after its last frame (i = 200)
    # (status, good, negative, shortlived), and later only status and good
    assert seen[240] >= 4 and seen[600] <= seen[240] - 2, seen
    assert "shortlived" not in attacked["app"].tracks
    topics, _, _ = _recording(attacked)
    assert len(topics) <= 30, sorted(topics)  # not one channel per key that was ever tried (200+)


def test_ingest_refuses_names_that_only_match_up_to_a_newline():
    from edge.io.decode import FrameDecoder
    from edge.types import RawMessage

    joints = ["Hip", "Spine"]
    dec = FrameDecoder("hrc/c", joints, joints)
    ok = messages.encode(messages.skeleton_frame(1000.0, "p1", joints, np.zeros((2, 3))), messages.SKELETON_FRAME)
    assert dec.decode(RawMessage("hrc/c/skeleton/p1", ok, None, 1000.0))[0] is not None
    bad = messages.encode(messages.skeleton_frame(1000.0, "p1\n", joints, np.zeros((2, 3))), messages.SKELETON_FRAME)
    frame, faults = dec.decode(RawMessage("hrc/c/skeleton/p1\n", bad, None, 1000.0))
    assert frame is None and faults[0].kind == "unknown_key" and "\\n" in faults[0].detail
    assert "\n" not in faults[0].detail
