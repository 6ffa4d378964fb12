"""ROS 2 native mode against rmw_zenoh's documented format (ros2/rmw_zenoh docs/design.md).

The expected keys and tokens are written out here from that document (the type hashes are
``edge.io.ros2_keys.type_hash``, which ``tests/test_ros2_interop.py`` checks against ROS 2's own generator). Then
a real ``edge-predict`` in ROS 2 mode is driven as a ROS 2 mocap driver and a ROS 2 subscriber would drive it.
"""

from __future__ import annotations

import re
import struct
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import xxhash

from edge import messages
from edge.config import CellConfig, load_config
from edge.io.ros2_keys import type_hash
from edge.runtime.app import EdgeApp
from edge.typedconfig import ConfigError, from_dict
from tests.conftest import ROOT, SAMPLE, SHIPPED_CHECKPOINT, free_port
from tests.zenoh_util import Collector, Streamer, open_client, wait_connected

MSG_DIR = ROOT / "edge" / "messages" / "msg"


# ---- the ROS 2 package ----------------------------------------------------------------------------------
def test_the_ros_package_builds_every_message_and_depends_on_what_they_use():
    pkg = ET.parse(ROOT / "edge" / "messages" / "package.xml").getroot()
    assert pkg.get("format") == "3" and pkg.findtext("name") == messages.PACKAGE
    depends = {d.text for d in pkg.findall("depend")}
    used = set()
    for p in MSG_DIR.glob("*.msg"):
        for line in p.read_text().splitlines():
            kind = line.split("#", 1)[0].split()[:1]
            if kind and "/" in kind[0]:
                used.add(kind[0].split("/")[0])
    assert used <= depends and "rosidl_default_generators" in {d.text for d in pkg.findall("buildtool_depend")}
    cmake = (ROOT / "edge" / "messages" / "CMakeLists.txt").read_text()
    assert re.search(rf"project\({messages.PACKAGE}\)", cmake)
    listed = set(re.findall(r'"msg/(\w+)\.msg"', cmake))
    assert listed == {p.stem for p in MSG_DIR.glob("*.msg")} == set(messages.NAMES)
    assert all(dep in cmake for dep in used)
    # rosbags hashes char as 13, rosidl as 3: our messages must not use it
    assert not any(re.search(r"^\s*char\s", p.read_text(), re.MULTILINE) for p in MSG_DIR.glob("*.msg"))


# ---- configuration ----------------------------------------------------------------------------------------
def test_ros2_section_defaults_and_refusals(tmp_path):
    head = f"predictor:\n  checkpoint: {SHIPPED_CHECKPOINT}\nsource:\n  kind: zenoh\n"
    (tmp_path / "a.yaml").write_text(head + "ros2:\n  enabled: true\n  domain_id: 3\n")
    r = load_config(tmp_path / "a.yaml").ros2
    assert (r.predictions_topic, r.status_topic, r.skeletons_topic) == (
        "/hrc/cell1/predictions", "/hrc/cell1/predictor_status", "/hrc/cell1/skeletons")
    for text, key in (("ros2:\n  enabled: true\n  domain_id: 300\n", "ros2.domain_id"),
                      ("ros2:\n  enabled: true\n  predictions_topic: hrc/x\n", "ros2.predictions_topic"),
                      ("ros2:\n  node: 9lives\n", "ros2.node"),
                      ("zenoh:\n  cell: cell-1\nros2:\n  enabled: true\n", "ros2.predictions_topic")):
        (tmp_path / "b.yaml").write_text(head + text)
        with pytest.raises(ConfigError, match=rf"b.yaml: key '{re.escape(key)}'"):
            load_config(tmp_path / "b.yaml")


# ---- a real predictor in ROS 2 mode ------------------------------------------------------------------------
DOMAIN, NODE = 7, "transfusion_edge"
QOS = "::,10:,:,:,,"  # keep last 10; reliable, volatile, infinite durations: rmw_zenoh's defaults, empty


def dds(name: str) -> str:
    return f"transfusion_msgs::msg::dds_::{name}_"


def data_key(topic: str, name: str, hash_: str | None = None) -> str:
    return f"{DOMAIN}/{topic.strip('/')}/{dds(name)}/{hash_ or type_hash(f'transfusion_msgs/msg/{name}')}"


@pytest.fixture(scope="module")
def ros_run(tmp_path_factory):
    from trainer.data.dataset import load_dataset

    tmp = tmp_path_factory.mktemp("ros2")
    port = free_port()
    cfg = from_dict(CellConfig, {
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "cell": "testcell"},
        "source": {"kind": "zenoh"},
        "filter": {"track_timeout_s": 30.0},
        "predictor": {"checkpoint": str(SHIPPED_CHECKPOINT), "hypotheses": 4, "rate_hz": 5, "seed": 0},
        "recording": {"folder": str(tmp / "rec")},
        "log": {"status_line": False},
        "ros2": {"enabled": True, "domain_id": DOMAIN, "per_track_keys": False},
    }, "test")
    cfg.ros2.fill(cfg.zenoh)
    app = EdgeApp(cfg).start()
    client = open_client(port)
    wait_connected(client, "hrc/testcell/alive/predictor")
    tokens_up = sorted(str(r.ok.key_expr) for r in client.liveliness().get(f"@ros2_lv/{DOMAIN}/**", timeout=2)
                       if r.ok)
    preds = Collector(client, data_key("/hrc/testcell/predictions", "Prediction"))
    status = Collector(client, data_key("/hrc/testcell/predictor_status", "PredictorStatus"))
    per_track = Collector(client, "hrc/testcell/prediction/*")
    # a ROS 2 mocap driver: one topic, every person on it, rmw_zenoh's attachment on every sample
    driver_token = (f"@ros2_lv/{DOMAIN}/{client.info.zid()}/0/1/MP/%/%/mocap_driver/%hrc%testcell%skeletons/"
                    f"{dds('SkeletonFrame')}/{type_hash('transfusion_msgs/msg/SkeletonFrame')}/{QOS}")
    token = client.liveliness().declare_token(driver_token)
    gid = xxhash.xxh3_128(driver_token.encode()).intdigest().to_bytes(16, "little")
    seq = iter(range(1, 10**9))
    data = load_dataset(SAMPLE)
    joints = list(data.skeleton.joint_names)
    key = data_key("/hrc/testcell/skeletons", "SkeletonFrame")
    s = Streamer(client, "unused", joints, key=key,
                 attachment=lambda _: struct.pack("<qqB", next(seq), time.time_ns(), 16) + gid)
    other_hash = Streamer(client, "unused", joints, key=data_key("/hrc/testcell/skeletons", "SkeletonFrame",
                                                                 "RIHS01_" + "0" * 64))

    def between(i):
        if i == 20:
            other_hash.put("walker", other_hash.frame("walker", time.time(), data.clips["S35"]["35_02"][0]))
        if i == 30:
            s.put("x", s.frame("evil\n", time.time(), data.clips["S35"]["35_02"][0]))

    s.stream({"walker": data.clips["S35"]["35_02"], "other": data.clips["S01"]["01_01"]}, seconds=3.0,
             between=between)
    time.sleep(1.0)
    snapshot = app.status.snapshot()
    app.stop()
    time.sleep(0.5)
    tokens_down = [str(r.ok.key_expr) for r in client.liveliness().get(f"@ros2_lv/{DOMAIN}/**", timeout=2) if r.ok]
    yield {"tokens": tokens_up, "tokens_down": tokens_down, "preds": preds.samples, "status": status.samples,
           "per_track": per_track.samples, "snapshot": snapshot, "driver_token": driver_token,
           "files": app.recorder.files, "key": key}
    token.undeclare()
    for c in (preds, status, per_track):
        c.close()
    s.close()
    other_hash.close()
    client.close()


@pytest.mark.e2e
def test_node_publishers_and_subscription_are_announced_as_rmw_zenoh_does(ros_run):
    zid = r"[0-9a-f]{1,32}"  # Zenoh's id as it prints it (rmw_zenoh's too): hex, leading zeros dropped
    head = rf"@ros2_lv/{DOMAIN}/({zid})/0/(\d+)/"
    ours = [t for t in ros_run["tokens"] if t != ros_run["driver_token"]]
    expected = {
        "node": rf"{head}NN/%/%/{NODE}",
        "predictions": rf"{head}MP/%/%/{NODE}/%hrc%testcell%predictions/{dds('Prediction')}/"
                       rf"{type_hash('transfusion_msgs/msg/Prediction')}/{re.escape(QOS)}",
        "status": rf"{head}MP/%/%/{NODE}/%hrc%testcell%predictor_status/{dds('PredictorStatus')}/"
                  rf"{type_hash('transfusion_msgs/msg/PredictorStatus')}/{re.escape(QOS)}",
        "skeletons": rf"{head}MS/%/%/{NODE}/%hrc%testcell%skeletons/{dds('SkeletonFrame')}/"
                     rf"{type_hash('transfusion_msgs/msg/SkeletonFrame')}/{re.escape(QOS)}",
    }
    matched = {name: [t for t in ours if re.fullmatch(p, t)] for name, p in expected.items()}
    assert all(len(m) == 1 for m in matched.values()), (ours, matched)
    assert len(ours) == 4
    ids = [re.fullmatch(expected[n], matched[n][0]).groups() for n in expected]
    assert len({z for z, _ in ids}) == 1  # one session
    assert ids[0][1] == "0" and len({e for _, e in ids}) == 4  # the node is entity 0, every entity its own id
    assert not [t for t in ros_run["tokens_down"] if t in ours]  # stopping takes the node off the graph


@pytest.mark.e2e
def test_one_predictions_topic_carries_every_track_with_rmw_zenoh_attachments(ros_run):
    preds = ros_run["preds"]
    tracks = {messages.decode(p, messages.PREDICTION).track_id for _, p, _, _ in preds}
    assert tracks == {"walker", "other"}  # "evil\n" was refused, nothing else was invented
    token = next(t for t in ros_run["tokens"] if "%predictions/" in t)
    gid = xxhash.xxh3_128(token.encode()).intdigest().to_bytes(16, "little")
    atts = [messages.Attachment.decode(a) for _, _, a, _ in preds]
    assert all(a is not None and a.source_gid == gid for a in atts)
    seqs = [a.sequence_number for a in atts]
    assert seqs == list(range(1, len(seqs) + 1))  # numbered from 1, none lost on loopback
    msg = messages.decode(preds[-1][1], messages.PREDICTION)
    assert msg.hypotheses == 4 and msg.positions.shape == (4 * msg.horizon * 17 * 3,)
    assert np.isfinite(msg.positions).all()
    assert ros_run["status"], "no PredictorStatus on the ROS 2 status topic"
    assert not ros_run["per_track"]  # ros2.per_track_keys: false


@pytest.mark.e2e
def test_ros_topic_input_is_checked_as_untrusted(ros_run):
    faults = ros_run["snapshot"]["faults"]
    assert faults.get("type_hash") == 1  # a SkeletonFrame of another definition: refused, not misread
    assert faults.get("unknown_track") == 1  # a track id with a newline: refused as a whole string
    assert ros_run["snapshot"]["frames_accepted"] >= 2 * 3 * 120 * 0.9


@pytest.mark.e2e
def test_a_ros_cell_recording_replays_onto_per_track_keys(ros_run):
    from edge.recording.loaders import load_mcap_frames
    from edge.recording.replayers import RecordingReplayer

    frames = [f for path in ros_run["files"] for f in load_mcap_frames(path)]
    assert {k for _, k, _ in frames} == {ros_run["key"]}  # recorded on the key it arrived on
    replayer = RecordingReplayer(None, frames, base="hrc/cell2")
    assert {p.key for p in replayer.frames} == {"hrc/cell2/skeleton/walker", "hrc/cell2/skeleton/other"}
