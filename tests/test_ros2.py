"""ROS 2 native mode against rmw_zenoh's documented format (ros2/rmw_zenoh docs/design.md).

The expected keys and tokens are written out here from that document, and the type hashes are computed
here from scratch (REP 2011, from the .msg files' text), independently of ``edge.io.ros2_keys`` and rosbags;
the from-scratch hasher is first checked against hashes published for standard ROS 2 types. Then a real
``edge-predict`` in ROS 2 mode is driven as a ROS 2 mocap driver and a ROS 2 subscriber would drive it.
"""

from __future__ import annotations

import hashlib
import json
import re
import struct
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import xxhash

from edge import messages
from edge.runtime.app import EdgeApp
from edge.config import CellConfig, load_config
from edge.io.ros2_keys import type_hash
from edge.typedconfig import ConfigError, from_dict
from tests.conftest import ROOT, SAMPLE, SHIPPED_CHECKPOINT, free_port
from tests.zenoh_util import Collector, Streamer, open_client, wait_connected

MSG_DIR = ROOT / "edge" / "messages" / "msg"

# ---- REP 2011 (RIHS01) from scratch --------------------------------------------------------------------
BASE_TYPE_IDS = {"int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7, "int64": 8, "uint64": 9,
                 "float32": 10, "float64": 11, "char": 3, "bool": 15, "byte": 16, "string": 17}
STANDARD = {  # the definitions rosidl hashes for the standard types we use (comments and constants dropped)
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "builtin_interfaces/msg/Duration": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/msg/String": "string data\n",
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z\n",
}
PUBLISHED = {  # from rmw_zenoh's design.md (String) and the ROS 2 Jazzy share/*/msg/*.json files
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "std_msgs/msg/Header": "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
    "builtin_interfaces/msg/Time": "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
    "geometry_msgs/msg/Point": "RIHS01_6963084842a9b04494d6b2941d11444708d892da2f4b09843b9c43f42a7f6881",
}


def _definitions() -> dict[str, str]:
    return STANDARD | {f"transfusion_msgs/msg/{p.stem}": p.read_text() for p in MSG_DIR.glob("*.msg")}


def _fields(typename: str, text: str) -> list[dict]:
    pkg = typename.split("/")[0]
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or "=" in line.split()[1]:  # blank, comment or constant
            continue
        kind, name = line.split()[:2]
        m = re.fullmatch(r"([\w/]+)(\[(<=)?(\d*)\])?", kind)
        base, array, bounded, size = m.group(1), m.group(2), m.group(3), m.group(4)
        if base in BASE_TYPE_IDS:
            type_id, nested = BASE_TYPE_IDS[base], ""
        else:
            type_id = 1
            nested = "std_msgs/msg/Header" if base == "Header" else (
                f"{base.split('/')[0]}/msg/{base.split('/')[1]}" if "/" in base else f"{pkg}/msg/{base}")
        capacity = 0
        if array:
            type_id += 96 if bounded else 48 if size else 144
            capacity = int(size) if size else 0
        out.append({"name": name, "type": {"type_id": type_id, "capacity": capacity, "string_capacity": 0,
                                           "nested_type_name": nested}})
    return out


def rihs01(typename: str) -> str:
    defs = _definitions()
    described, todo = {}, [typename]
    while todo:
        t = todo.pop()
        if t not in described:
            described[t] = {"type_name": t, "fields": _fields(t, defs[t])}
            todo += [f["type"]["nested_type_name"] for f in described[t]["fields"] if f["type"]["nested_type_name"]]
    doc = {"type_description": described.pop(typename),
           "referenced_type_descriptions": [described[t] for t in sorted(described)]}
    text = json.dumps(doc, separators=(", ", ": "), ensure_ascii=True, allow_nan=False)
    return "RIHS01_" + hashlib.sha256(text.encode()).hexdigest()


def test_the_from_scratch_hasher_reproduces_published_hashes():
    for typename, published in PUBLISHED.items():
        assert rihs01(typename) == published, typename


@pytest.mark.parametrize("name", messages.NAMES)
def test_our_type_hashes_agree_with_an_independent_computation(name):
    typename = f"transfusion_msgs/msg/{name}"
    assert type_hash(typename) == rihs01(typename)
    assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", type_hash(typename))


def test_standard_type_hashes_of_the_typestore_are_the_published_ones():
    for typename, published in PUBLISHED.items():
        if typename in messages.typestore().types:
            assert type_hash(typename) == published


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
    assert not any(re.search(r"^\s*char\s", p.read_text(), re.M) for p in MSG_DIR.glob("*.msg"))  # rosbags hashes
    # char as 13, rosidl as 3: our messages must not use it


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
QOS = "1:2:1,10:,:,:,,"  # reliable, volatile, keep last 10, durations infinite


def dds(name: str) -> str:
    return f"transfusion_msgs::msg::dds_::{name}_"


def data_key(topic: str, name: str, hash_: str | None = None) -> str:
    return f"{DOMAIN}/{topic.strip('/')}/{dds(name)}/{hash_ or rihs01(f'transfusion_msgs/msg/{name}')}"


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
                    f"{dds('SkeletonFrame')}/{rihs01('transfusion_msgs/msg/SkeletonFrame')}/{QOS}")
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
                       rf"{rihs01('transfusion_msgs/msg/Prediction')}/{re.escape(QOS)}",
        "status": rf"{head}MP/%/%/{NODE}/%hrc%testcell%predictor_status/{dds('PredictorStatus')}/"
                  rf"{rihs01('transfusion_msgs/msg/PredictorStatus')}/{re.escape(QOS)}",
        "skeletons": rf"{head}MS/%/%/{NODE}/%hrc%testcell%skeletons/{dds('SkeletonFrame')}/"
                     rf"{rihs01('transfusion_msgs/msg/SkeletonFrame')}/{re.escape(QOS)}",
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
