"""The edge pipeline with real Zenoh sessions on loopback, the real model and real MCAP files.

One predictor runs for the module; an independent publisher streams two people at 120 Hz while it
also sends every kind of bad input, and a third person whose joints disappear; the tests then look
at what an independent subscriber received and at what the recording holds.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from edge import messages
from tests.conftest import SAMPLE, SHIPPED_CHECKPOINT
from tests.zenoh_util import Collector, Streamer, start_cell

pytestmark = pytest.mark.e2e

BASE = "hrc/testcell"
K = 8
LOST = [13, 16]  # LWrist, RWrist of person3 disappear after one second


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from trainer.data.dataset import load_dataset

    tmp = tmp_path_factory.mktemp("pipeline")
    app, client = start_cell("testcell", {"checkpoint": str(SHIPPED_CHECKPOINT), "hypotheses": K, "rate_hz": 5,
                                          "seed": 0},
                             {"folder": str(tmp / "rec"), "flush_s": 0.25, "prediction_every": 1,
                              "full_predictions": True})
    preds = Collector(client, f"{BASE}/prediction/*")
    status = Collector(client, f"{BASE}/predictor/status")
    data = load_dataset(SAMPLE)
    joints = list(data.skeleton.joint_names)
    walk, other = data.clips["S35"]["35_02"], data.clips["S01"]["01_01"]
    # every message sent is counted below: the flood must not be dropped by this client's own Zenoh (on a loaded
    # machine its default congestion control drops some there, before the predictor could see or count them)
    s = Streamer(client, BASE, joints, block=True)
    now = time.time
    bad = {  # frame index -> the bad input sent then (on the track "bad" or as the named fault)
        30: ("malformed", lambda: s.put("bad", b"\x00\x01\x00\x00not cdr")),
        40: ("joint_count", lambda: s.put("bad", messages.encode(messages.skeleton_frame(
            now(), "bad", joints[:10], walk[0, :10]), messages.SKELETON_FRAME))),
        50: ("joint_names", lambda: s.put("bad", messages.encode(messages.skeleton_frame(
            now(), "bad", joints[:-1] + ["Tail"], walk[0]), messages.SKELETON_FRAME))),
        60: ("nan", lambda: s.put("nan", s.frame("nan", now(), np.full((17, 3), np.nan)))),
        70: ("absurd", lambda: s.put("absurd", s.frame("absurd", now(), walk[0] * 1e5))),
        80: ("future_timestamp", lambda: s.put("future", s.frame("future", now() + 3600, walk[0]))),
        90: ("stale_timestamp", lambda: s.put("stale", s.frame("stale", now() - 3600, walk[0]))),
        100: ("unknown_track", lambda: s.put("bad", s.frame("impostor", now(), walk[0]))),
        110: ("duplicate", lambda: s.put("person1", next(p for k, p, _ in reversed(s.sent)
                                                         if k.endswith("person1")))),  # its last frame again
        130: ("out_of_order", lambda: s.put("person1", s.frame("person1", now() - 0.5, walk[0]))),
    }

    def between(i):
        if i in bad:
            bad[i][1]()
        if i == 150:  # a flood: 3000 frames as fast as possible on one track
            for k in range(3000):
                s.put("flood", s.frame("flood", now(), walk[k % 50]))

    def valid_fn(track, i):
        v = np.ones(17, np.uint8)
        if track == "person3" and i >= 120:
            v[LOST] = 0
        return v

    s.stream({"person1": walk, "person2": other, "person3": walk}, seconds=4.0, valid_fn=valid_fn, between=between)
    time.sleep(2.0)  # the truth of the first predictions is in, and a status message has said so
    health = [r.ok.payload.to_string() for r in client.get(f"{BASE}/predictor/health", timeout=5) if r.ok]
    alive = [str(r.ok.key_expr) for r in client.liveliness().get(f"{BASE}/alive/**", timeout=2) if r.ok]
    snapshot = app.status.snapshot()
    app.stop()
    time.sleep(0.2)
    yield {"app": app, "sent": s.sent, "preds": preds.samples, "status": status.samples, "health": health,
           "alive": alive, "snapshot": snapshot, "files": app.recorder.files, "kinds": [v[0] for v in bad.values()]}
    preds.close()
    status.close()
    s.close()
    client.close()


def decode_predictions(run, track):
    return [(messages.decode(p, messages.PREDICTION), a, t) for k, p, a, t in run["preds"] if k.endswith(track)]


def test_predictions_have_the_documented_shape(run):
    preds = decode_predictions(run, "person1")
    assert len(preds) >= 5
    msg, att, _ = preds[-1]
    assert msg.track_id == "person1" and msg.hypotheses == K and msg.horizon == 100
    assert len(msg.joint_names) == 17
    assert msg.positions.shape == (K * 100 * 17 * 3,) and msg.mean.shape == (100 * 17 * 3,)
    assert msg.radius90.shape == (100 * 17,) and (msg.radius90 >= 0).all()
    assert messages.seconds(msg.step) == pytest.approx(0.02)
    hyps = msg.positions.reshape(K, 100, 17, 3)
    # the centre and the hypotheses: the model's, moved toward the newest observed pose by the safety net's shares
    for w in (msg.centre_share, msg.hypotheses_share):
        assert w.shape == (100,) and ((0 <= w) & (w <= 1)).all()
    same = msg.centre_share == msg.hypotheses_share  # there the centre is the published hypotheses' mean
    np.testing.assert_allclose(hyps.mean(0)[same], msg.mean.reshape(100, 17, 3)[same], atol=1e-4)
    # the stamp is the capture time of a frame that was sent, and the prediction starts near it
    sent = {messages.seconds(messages.decode(p, messages.SKELETON_FRAME).header.stamp): p
            for k, p, _ in run["sent"] if k.endswith("person1") and len(p) > 100}
    t = messages.seconds(msg.header.stamp)
    assert t in sent
    last = messages.decode(sent[t], messages.SKELETON_FRAME).positions.reshape(17, 3)
    jump = np.linalg.norm(hyps[:, 0] - last, axis=-1).mean()
    assert jump < 0.25, jump  # no jump from the newest frame
    # rmw_zenoh attachments: numbered from 0 without gaps, source time after the capture time
    seqs = [messages.Attachment.decode(a).sequence_number for _, a, _ in preds]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert messages.Attachment.decode(att).source_timestamp / 1e9 > t


def test_two_people_at_once(run):
    assert len(decode_predictions(run, "person1")) >= 5 and len(decode_predictions(run, "person2")) >= 5


def test_every_bad_input_is_counted_and_the_process_keeps_serving(run):
    faults = run["snapshot"]["faults"]
    for kind in run["kinds"] + ["flood"]:
        assert faults.get(kind, 0) >= 1, (kind, faults)
    # predictions for the valid people kept coming after the flood (sent at 150/120 = 1.25 s)
    t_flood = run["sent"][0][2] + 1.25
    late = [t for _, _, t in decode_predictions(run, "person1") if t > t_flood + 1.0]
    assert len(late) >= 3


def test_status_health_and_liveliness(run):
    assert len(run["status"]) >= 3
    st = messages.decode(run["status"][-1][1], messages.PREDICTOR_STATUS)
    assert st.frames_received > 1000 and st.predictions_published >= 5 and st.active_tracks >= 3
    assert "malformed" in list(st.fault_kinds)
    health = json.loads(run["health"][0])
    assert health["predictions_published"] >= st.predictions_published and "latency_p99_ms" in health
    assert f"{BASE}/alive/predictor" in run["alive"]


def test_the_predictor_scores_itself_against_the_truth_that_arrives_later(run):
    """Predictions made in the first ~1.5 s have their 2 s of truth before the stream ends: they are scored."""
    health = json.loads(run["health"][0])
    live, env = health["live_scores"], health["envelope"]
    assert live["session"]["scored"] >= 3 and {"person1", "person2"} <= set(live["tracks"])
    cell = live["last_window"]
    assert 0 < cell["ade"] <= cell["ade_median"] and cell["zero_velocity_ade"] > 0 and 0 <= cell["coverage"] <= 1
    assert env["mode"] == "joint" and env["coverage_target"] == 0.9 and env["online"]
    assert env["updates"] >= live["session"]["scored"]  # every scored prediction fed the recalibration
    assert env["safety_net"] and env["centre_updates"] == env["updates"]  # ... and the safety net
    assert all(0 <= w <= 1 for w in env["model_share"].values()) and len(env["model_share"]) == 4
    assert 0 <= cell["still_coverage"] <= 1 and {"coverage_0.5s", "still_coverage_2s"} <= set(cell)
    st = messages.decode(run["status"][-1][1], messages.PREDICTOR_STATUS)
    assert st.envelope_mode == "joint" and st.coverage_target == pytest.approx(0.9)
    assert st.predictions_scored >= 1 and len(st.envelope_multiplier) == 4
    assert len(st.envelope_model_share) == 4 and 0 <= st.still_coverage_last_minute <= 1
    assert list(st.scored_tracks) and len(st.track_ade_last_minute) == len(st.scored_tracks)
    msg, _, _ = decode_predictions(run, "person1")[-1]
    assert msg.envelope.startswith("joint 0.90 (conformal, adapted online")


def _read(files):
    from mcap_ros2.decoder import DecoderFactory

    out = []
    for f in files:
        with open(f, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            assert reader.get_summary() is not None  # finalised, with summary
            for schema, channel, message in reader.iter_messages():
                out.append((schema.name, channel.topic, message))
    return out


def test_recording_holds_every_frame_byte_for_byte(run):
    records = _read(run["files"])
    raw = [(topic, m.data) for name, topic, m in records if "/skeleton/" in topic]
    rejected = [messages.decode(m.data, messages.REJECTED_FRAME) for name, topic, m in records
                if topic.endswith("/rejected")]
    refused = [("/" + r.key, bytes(r.payload)) for r in rejected if "(frame used)" not in r.detail]
    sent = sorted(("/" + k, p) for k, p, _ in run["sent"])
    # every message is on its track's channel (accepted) or on the rejected one (refused), byte for byte; only
    # what the flood pushed past its track's queue is dropped unrecorded, and counted
    dropped = run["snapshot"]["faults"].get("backlog", 0)
    assert len(raw) + len(refused) + dropped == len(sent)
    recorded = sorted(raw + refused)
    i = 0
    for item in recorded:  # recorded is a sub-multiset of sent
        while i < len(sent) and sent[i] < item:
            i += 1
        assert i < len(sent) and sent[i] == item
        i += 1
    # valid people lost nothing
    for person in ("person1", "person2", "person3"):
        mine = [p for k, p in sent if k.endswith("/" + person) and len(p) > 100]
        assert sorted(p for k, p in raw + refused if k.endswith("/" + person)) == sorted(mine)
    malformed = [r for r in rejected if r.reason == "malformed"]
    assert malformed and bytes(malformed[0].payload) == b"\x00\x01\x00\x00not cdr"
    assert {r.reason for r in rejected} >= set(run["kinds"])


def test_recording_decodes_without_this_project(run):
    from mcap_ros2.decoder import DecoderFactory

    topics = set()
    with open(run["files"][0], "rb") as fh:
        for schema, channel, message, decoded in make_reader(fh, decoder_factories=[DecoderFactory()]) \
                .iter_decoded_messages(topics=[f"/{BASE}/prediction/person1", f"/{BASE}/predictor/status",
                                               f"/{BASE}/filtered/person1"]):
            topics.add(channel.topic)
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            if "prediction" in channel.topic:
                assert decoded.hypotheses == K and len(decoded.positions) == K * 100 * 17 * 3
    assert len(topics) == 3


def test_missing_joints_are_filled_and_their_variance_grows(run):
    records = _read(run["files"])
    filtered = [messages.decode(m.data, messages.SKELETON_FRAME) for _, topic, m in records
                if topic == f"/{BASE}/filtered/person3"]
    assert len(filtered) > 300
    start = messages.seconds(filtered[0].header.stamp)
    before = [f for f in filtered if messages.seconds(f.header.stamp) - start < 0.95]
    after = [f for f in filtered if messages.seconds(f.header.stamp) - start > 1.05]
    var_before = np.array([f.variance[LOST] for f in before[-10:]]).mean()
    var_after = np.array([f.variance[LOST] for f in after])
    assert var_after[10].min() > 10 * var_before
    assert (np.diff(var_after[:200], axis=0) > 0).all()  # keeps growing while they stay missing
    assert all(np.isfinite(f.positions).all() for f in after)  # and are filled
    preds = decode_predictions(run, "person3")
    assert any(messages.seconds(p.header.stamp) - start > 2.0 for p, _, _ in preds)  # still predicted


def test_recordings_become_a_training_dataset(run, tmp_path):
    import shutil

    from trainer.cli import main
    from trainer.data.dataset import DatasetError, load_dataset

    # three sessions (one in a subfolder) and a truncated file, as a cell's recordings folder would hold
    src = run["files"][0]
    folder = tmp_path / "recordings"
    for name in ("edge-20261201-090000-11-000", "edge-20261202-090000-12-000", "day3/edge-20261203-090000-13-000"):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, folder / f"{name}.mcap")
    (folder / "edge-20261204-090000-14-000.mcap").write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    out, report_path = tmp_path / "cell.npz", tmp_path / "report.json"
    assert main(["import-recordings", str(folder), "--out", str(out), "--min-seconds", "2.0",
                 "--report", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    assert len(report["skipped_files"]) == 1 and "20261204" in report["skipped_files"][0]  # skipped, with why
    data = load_dataset(out)
    assert data.split == {"train": ["edge-20261201-090000-11"], "validation": ["edge-20261202-090000-12"],
                          "test": ["edge-20261203-090000-13"]}  # by session: the last is the test
    assert data.subjects(None) == ["edge-20261203-090000-13"]
    assert report["splits"]["test"]["clips"] == len(data.clips["edge-20261203-090000-13"]) > 0
    assert 0 < report["filled_fraction"] < 0.2  # person3's wrists went missing after 1 s; tracks' first frames
    clips = data.clips["edge-20261201-090000-11"]
    assert {c.split("_")[-3] for c in clips} >= {"person1", "person2", "person3"}
    assert data.rate == 50.0 and data.skeleton.joint_names[0] == "Hip"
    longest = max(len(c) for c in clips.values())
    assert 3.5 * 50 <= longest <= 4.1 * 50  # the 4 s streamed, at the model's rate
    for clip in clips.values():  # smoothed offline: no joint jumps at a track's start (no centroid guesses)
        assert np.linalg.norm(np.diff(clip, axis=0), axis=-1).max() * 50 < 12.0
    one = tmp_path / "one.npz"  # a single session: no test split, and eval refuses to score training data
    assert main(["import-recordings", str(folder / "edge-20261201-090000-11-000.mcap"), "--out", str(one),
                 "--min-seconds", "2.0"]) == 0
    with pytest.raises(DatasetError, match="test split is empty"):
        load_dataset(one).subjects(None)


def test_a_z_up_cell_gets_its_predictions_in_its_own_frame(tmp_path):
    """A cell whose up axis is z (as ROS cells are) streams the y-up clip turned to z-up: the model sees it
    upright (turned to its frame on the way in) and the predictions come back turned to the cell's frame,
    the head above the hip along z, and the first predicted frame where the person is."""
    from edge.io.axes import CellRotation
    from trainer.data.dataset import load_dataset

    data = load_dataset(SAMPLE)
    names = list(data.skeleton.joint_names)
    turn = CellRotation("z", data.skeleton.up_axis)
    clip = turn.to_cell(data.clips["S35"]["35_02"].astype(np.float32))  # the clip as a z-up cell sees it
    assert clip[:, names.index("Head"), 2].mean() > 1.2  # z is up now
    app, client = start_cell("zup", {"checkpoint": str(SHIPPED_CHECKPOINT), "hypotheses": K, "seed": 0},
                             {"enabled": False}, {"up_axis": "z"})
    preds = Collector(client, "hrc/zup/prediction/*")
    s = Streamer(client, "hrc/zup", names)
    try:
        s.stream({"p": clip}, seconds=3.0)
        assert preds.wait(3, timeout=10)
    finally:
        app.stop()
        s.close()
        client.close()
    sent = {messages.seconds(f.header.stamp): f for f in (messages.decode(p, messages.SKELETON_FRAME)
                                                          for _, p, _ in s.sent)}
    head, hip, joints = names.index("Head"), names.index("Hip"), len(names)
    for _, payload, _, _ in preds.samples[-3:]:
        m = messages.decode(payload, messages.PREDICTION)
        mean = m.mean.reshape(m.horizon, joints, 3)
        hyps = m.positions.reshape(m.hypotheses, m.horizon, joints, 3)
        assert (mean[:, head, 2] > mean[:, hip, 2] + 0.3).all()  # upright along the cell's z
        assert (np.abs(mean[:, head, :2] - mean[:, hip, :2]) < 0.4).all()  # not lying along y
        now = sent[messages.seconds(m.header.stamp)].positions.reshape(joints, 3)  # the frame it started from
        jump = np.linalg.norm(hyps[:, 0] - now, axis=-1).mean()
        assert jump < 0.25, jump  # the first predicted frame where the person is, in the cell's frame
