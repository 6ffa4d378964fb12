"""ROS 2 native mode against code written elsewhere: rmw_zenoh's token rules (``tests/rmw_zenoh_port.py``, a
transcription of its C++), the type hashes of ROS 2's own generator (``rosidl_generator_type_description``), and a
second implementation of rmw_zenoh's protocol, zenoh-ros2-sdk (pure Python, in the ROS 2 environment).

A real predictor runs in ROS 2 mode on a random ROS domain; the ROS 2 sides run in ``.venv-ros2``
(``tests/ros2env.py``), on Zenoh peer sessions connected to the predictor over tcp/127.0.0.1, multicast and gossip
scouting off.
"""

from __future__ import annotations

import json
import random
import shutil
import time
from dataclasses import replace

import numpy as np
import pytest

from edge import messages
from edge.config import CellConfig
from edge.io.ros2_keys import qos_field, type_hash
from edge.runtime.app import EdgeApp
from edge.typedconfig import from_dict
from tests import rmw_zenoh_port as rmw
from tests.conftest import ROOT, SAMPLE, SHIPPED_CHECKPOINT, free_port
from tests.ros2env import VENV, ros2_python, run_ros2
from tests.zenoh_util import Collector, Streamer, open_client, wait_connected

MSG_DIR = ROOT / "edge" / "messages" / "msg"
BUILT = VENV / "transfusion_msgs" / "install" / "transfusion_msgs" / "share" / "transfusion_msgs" / "msg"
CELL = "interop"
TOPICS = {f"/hrc/{CELL}/predictions": messages.PREDICTION, f"/hrc/{CELL}/predictor_status": messages.PREDICTOR_STATUS,
          f"/hrc/{CELL}/skeletons": messages.SKELETON_FRAME}
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
# tokens as rmw_zenoh's docs/design.md shows them (the demo_nodes_cpp listener and talker)
DESIGN_EXAMPLES = [
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener",
    (f"@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
     f"{STRING_HASH}/::,10:,:,:,,"),
    (f"@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
     f"{STRING_HASH}/::,7:,:,:,,"),
]


# ---- the port itself --------------------------------------------------------------------------------------
@pytest.mark.parametrize("token", DESIGN_EXAMPLES)
def test_the_port_rebuilds_rmw_zenoh_documented_tokens_unchanged(token):
    entity = rmw.entity_from_keyexpr(token)
    assert entity is not None and entity.liveliness_keyexpr == token


def test_the_port_reads_the_documented_qos_as_rmw_zenoh_defaults_but_depth():
    for text, depth in (("::,10:,:,:,,", 10), ("::,7:,:,:,,", 7), ("::,:,:,:,,", 42)):
        qos = rmw.keyexpr_to_qos(text)
        assert qos == rmw.Qos(rmw.HISTORY_KEEP_LAST, depth, rmw.RELIABILITY_RELIABLE, rmw.DURABILITY_VOLATILE,
                              rmw.DURATION_INFINITE, rmw.DURATION_INFINITE, rmw.LIVELINESS_AUTOMATIC,
                              rmw.DURATION_INFINITE)
        assert rmw.qos_to_keyexpr(qos) == text
    for bad in ("1:2:1,10", "4::,10:,:,:,,", "::,x:,:,:,,", "::,10:,:,:,", "::01,10:,:,:,,"):
        assert rmw.keyexpr_to_qos(bad) is None, bad


def test_a_token_with_explicit_default_qos_gets_another_gid_from_a_peer():
    """Why the QoS field must be written as rmw_zenoh writes it: a peer hashes the token it rebuilds."""
    explicit = DESIGN_EXAMPLES[2].replace("::,7:,:,:,,", "1:2:1,7:,:,:,,")
    entity = rmw.entity_from_keyexpr(explicit)
    assert entity.liveliness_keyexpr == DESIGN_EXAMPLES[2] != explicit
    assert entity.gid == rmw.entity_from_keyexpr(DESIGN_EXAMPLES[2]).gid


@pytest.mark.parametrize("profile", [
    {}, {"depth": 42}, {"depth": 1, "reliability": 2}, {"durability": 1}, {"history": 2, "depth": 0},
    {"reliability": 2, "durability": 1, "history": 2, "depth": 1000},
])
def test_our_qos_field_is_what_rmw_zenoh_writes(profile):
    p = {"depth": 10, "reliability": 1, "durability": 2, "history": 1} | profile
    qos = replace(rmw.DEFAULT_QOS, depth=p["depth"], reliability=p["reliability"], durability=p["durability"],
                      history=p["history"])
    assert qos_field(**p) == rmw.qos_to_keyexpr(qos)
    assert rmw.keyexpr_to_qos(qos_field(**p)) == qos


# ---- a running predictor's tokens and attachments ------------------------------------------------------------
def start_native(domain: int):
    """EdgeApp in ROS 2 mode (in-process torch model: the ROS layer does not depend on how the model runs) and a
    peer session connected to it: (app, client, port)."""
    port = free_port()
    cfg = from_dict(CellConfig, {
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "cell": CELL},
        "source": {"kind": "zenoh"},
        "filter": {"track_timeout_s": 30.0},
        "predictor": {"checkpoint": str(SHIPPED_CHECKPOINT), "hypotheses": 4, "rate_hz": 5, "seed": 0,
                      "backend": "torch", "process": False},
        "recording": {"enabled": False},
        "log": {"status_line": False},
        "ros2": {"enabled": True, "domain_id": domain, "per_track_keys": False},
    }, "test")
    cfg.ros2.fill(cfg.zenoh)
    app = EdgeApp(cfg).start()
    client = open_client(port)
    wait_connected(client, f"hrc/{CELL}/alive/predictor")
    return app, client, port


def data_key(domain: int, topic: str) -> str:
    typename = TOPICS[topic]
    return f"{domain}/{topic.strip('/')}/{typename.replace('/msg/', '::msg::dds_::')}_/{type_hash(typename)}"


def walker_clip() -> tuple[list[str], np.ndarray]:
    from trainer.data.dataset import load_dataset

    data = load_dataset(SAMPLE)
    return list(data.skeleton.joint_names), data.clips["S35"]["35_02"]


@pytest.fixture(scope="module")
def native():
    domain = random.randint(1, 100)
    app, client, _ = start_native(domain)
    try:
        tokens = sorted(str(r.ok.key_expr) for r in client.liveliness().get(f"@ros2_lv/{domain}/**", timeout=2)
                        if r.ok)
        outputs = {t: Collector(client, data_key(domain, t)) for t in list(TOPICS)[:2]}
        joints, clip = walker_clip()
        s = Streamer(client, "unused", joints, key=data_key(domain, f"/hrc/{CELL}/skeletons"))
        s.stream({"walker": clip}, seconds=8.0,
                 until=lambda: all(len(c.samples) >= 3 for c in outputs.values()))
        yield {"tokens": tokens, "samples": {data_key(domain, t): c.samples for t, c in outputs.items()}}
        for c in outputs.values():
            c.close()
        s.close()
    finally:
        app.stop()
        client.close()


@pytest.mark.e2e
def test_a_rmw_zenoh_peer_reads_our_tokens_as_written_and_our_gids_as_announced(native):
    tokens = native["tokens"]
    assert len(tokens) == 4  # the node, two publishers, one subscription
    publishers = 0
    for token in tokens:
        entity = rmw.entity_from_keyexpr(token)
        assert entity is not None, token
        assert entity.liveliness_keyexpr == token  # the peer writes it again exactly: the same gid
        if entity.kind == "NN":
            continue
        info = entity.topic_info
        assert info.qos == replace(rmw.DEFAULT_QOS, depth=10)  # reliable, volatile, keep last 10
        assert rmw.qos_to_keyexpr(info.qos) == token.rsplit("/", 1)[1]
        assert info.type == TOPICS[info.name].replace("/msg/", "::msg::dds_::") + "_"
        if entity.kind == "MP":
            key = f"{entity.domain_id}/{info.name.strip('/')}/{info.type}/{info.type_hash}"
            samples = native["samples"][key]
            assert samples, f"nothing published on {key}"
            gids = {messages.Attachment.decode(a).source_gid for _, _, a, _ in samples}
            assert gids == {entity.gid}, token
            publishers += 1
    assert publishers == 2


# ---- type hashes: ROS 2's generator -----------------------------------------------------------------------------
GENERATOR = """
import json, sys, tempfile
from pathlib import Path
from rosidl_adapter import convert_to_idl
from rosidl_generator_type_description import generate_type_hash

msg_dir, share = Path(sys.argv[1]), Path(sys.argv[2])
with tempfile.TemporaryDirectory() as tmp:
    out, tuples = Path(tmp) / "idl", []
    for p in sorted(msg_dir.glob("*.msg")):
        convert_to_idl(msg_dir.parent, "transfusion_msgs", Path("msg") / p.name, out)
        tuples.append(f"{out}:msg/{p.stem}.idl")
    args = {"package_name": "transfusion_msgs", "output_dir": str(Path(tmp) / "json"), "idl_tuples": tuples,
            "include_paths": [f"{d.name}:{d}" for d in share.iterdir() if (d / "msg").is_dir()]}
    (Path(tmp) / "args.json").write_text(json.dumps(args))
    hashes = {}
    for path in generate_type_hash(str(Path(tmp) / "args.json")):
        first = json.loads(path.read_text())["type_hashes"][0]
        hashes[first["type_name"]] = first["hash_string"]
print(json.dumps(hashes))
"""


def built_hashes(path) -> dict[str, str]:
    return {h["type_name"]: h["hash_string"] for h in json.loads(path.read_text())["type_hashes"]}


@pytest.mark.e2e
def test_type_hashes_are_those_of_ros2_generator_run_on_our_msg_files():
    ros2_python()
    done = run_ros2(GENERATOR, random.randint(1, 100), args=(MSG_DIR, VENV / "share"))
    generated = json.loads(done.stdout.strip().splitlines()[-1])
    assert set(generated) == {f"{messages.PACKAGE}/msg/{n}" for n in messages.NAMES}
    for typename, hash_ in generated.items():
        assert type_hash(typename) == hash_, typename


@pytest.mark.parametrize("name", messages.NAMES)
def test_type_hashes_are_those_colcon_build_wrote(name):
    ros2_python()  # the build's digest matches the .msg files
    built = built_hashes(BUILT / f"{name}.json")  # the type and every type it uses
    for typename, hash_ in built.items():
        assert type_hash(typename) == hash_, typename
    assert f"{messages.PACKAGE}/msg/{name}" in built


# ---- zenoh-ros2-sdk: a second implementation of rmw_zenoh's protocol ----------------------------------------------
SDK_SIDE = """
import json, os, sys, time
import numpy as np

port, domain, messages_dir, clip_file, cell = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5]
# its rmw_zenoh-like peer session, pointed at the predictor alone: loopback, nothing scouted, nothing listened on
os.environ["ZENOH_CONFIG_OVERRIDE"] = ('listen/endpoints=[];scouting/multicast/enabled=false;'
                                       'scouting/gossip/enabled=false;transport/shared_memory/enabled=false')
from zenoh_ros2_sdk import (ROS2Publisher, ROS2Subscriber, ZenohSession, get_registry, get_topic_info,
                            get_topic_names_and_types)
from zenoh_ros2_sdk.qos import QosProfile

get_registry(messages_dir)  # the .msg files from here, none downloaded
session = ZenohSession.get_instance("127.0.0.1", port)
topics = [f"/hrc/{cell}/{leaf}" for leaf in ("predictions", "predictor_status", "skeletons")]
end = time.time() + 10
while time.time() < end:
    graph = dict(get_topic_names_and_types(domain_id=domain, router_port=port, timeout=1.0))
    if all(t in graph for t in topics):
        break
infos = {t: get_topic_info(t, domain_id=domain, router_port=port, verbose=True) for t in topics}
endpoints = {t: [(e.node_name, e.node_namespace, e.topic_type, e.type_hash, e.qos)
                 for e in (i.publishers + i.subscribers)] if i else [] for t, i in infos.items()}
counts = {t: [i.publisher_count, i.subscriber_count] if i else None for t, i in infos.items()}
qos = {t: [[q.reliability.name, q.durability.name, q.history_kind.name, q.history_depth]
           for q in (QosProfile.decode(e[4]) for e in es)] for t, es in endpoints.items()}

received = []
sub = ROS2Subscriber(topics[0], "transfusion_msgs/msg/Prediction", lambda m: received.append(
    [m.track_id, int(m.hypotheses), int(m.horizon), len(m.positions)]), domain_id=domain, router_port=port,
    node_name="sdk_listener")
pub = ROS2Publisher(topics[2], "transfusion_msgs/msg/SkeletonFrame", domain_id=domain, router_port=port,
                    node_name="sdk_driver")
Header = session.store.types["std_msgs/msg/Header"]
Time = session.store.types["builtin_interfaces/msg/Time"]
clip = np.load(clip_file)
joints, frames = [str(j) for j in clip["joints"]], clip["frames"]
start, sent = time.time(), 0
while time.time() - start < 10 and not any(r[0] == "sdk_walker" for r in received):
    t = start + sent / 60.0
    time.sleep(max(0.0, t - time.time()))
    pos = frames[sent % len(frames)]
    pub.publish(header=Header(stamp=Time(sec=int(t), nanosec=int(t % 1 * 1e9)), frame_id="cell"),
                track_id="sdk_walker", joint_names=joints, positions=pos.reshape(-1).astype(np.float32),
                valid=np.ones(len(joints), np.uint8), variance=np.zeros(0, np.float32))
    sent += 1
time.sleep(0.5)
print(json.dumps({"graph": graph, "counts": counts, "endpoints": endpoints, "qos": qos, "received": received,
                  "sent": sent, "hashes": {"Prediction": sub.type_hash, "SkeletonFrame": pub.type_hash}}))
sub.close()
pub.close()
session.close()
"""


def sdk_messages(tmp) -> str:
    """The registry folder zenoh-ros2-sdk reads (<pkg>/msg/<Name>.msg): ours and the standard ones they use."""
    for pkg, names in (("std_msgs", ["Header"]), ("builtin_interfaces", ["Time", "Duration"])):
        (tmp / pkg / "msg").mkdir(parents=True)
        for name in names:
            shutil.copy(VENV / "share" / pkg / "msg" / f"{name}.msg", tmp / pkg / "msg")
    shutil.copytree(MSG_DIR, tmp / messages.PACKAGE / "msg")
    return str(tmp)


@pytest.fixture(scope="module")
def sdk_run(tmp_path_factory):
    ros2_python()
    tmp = tmp_path_factory.mktemp("sdk")
    joints, clip = walker_clip()
    np.savez(tmp / "clip.npz", joints=np.array(joints), frames=clip[::2])  # 25 Hz, played back at 60 Hz
    domain = random.randint(1, 100)
    app, client, port = start_native(domain)
    try:
        started = time.time()
        done = run_ros2(SDK_SIDE, domain, timeout=60,
                        args=(port, domain, sdk_messages(tmp / "msgs"), tmp / "clip.npz", CELL))
        yield {"result": json.loads(done.stdout.strip().splitlines()[-1]), "snapshot": app.status.snapshot(),
               "seconds": time.time() - started}
    finally:
        app.stop()
        client.close()


@pytest.mark.e2e
def test_zenoh_ros2_sdk_lists_our_topics_with_their_types_and_qos(sdk_run):
    r = sdk_run["result"]
    for topic, typename in TOPICS.items():
        assert r["graph"][topic] == [typename]
        assert r["endpoints"][topic] == [["transfusion_edge", "/", typename, type_hash(typename), "::,10:,:,:,,"]]
        assert r["qos"][topic] == [["RELIABLE", "VOLATILE", "KEEP_LAST", 10]]
    assert r["counts"] == {f"/hrc/{CELL}/predictions": [1, 0], f"/hrc/{CELL}/predictor_status": [1, 0],
                           f"/hrc/{CELL}/skeletons": [0, 1]}
    # the SDK computes the hashes itself, from the same .msg files
    assert r["hashes"] == {n: type_hash(f"{messages.PACKAGE}/msg/{n}") for n in ("Prediction", "SkeletonFrame")}


@pytest.mark.e2e
def test_a_zenoh_ros2_sdk_driver_is_predicted_and_its_subscriber_gets_the_prediction(sdk_run):
    r, snapshot = sdk_run["result"], sdk_run["snapshot"]
    mine = [p for p in r["received"] if p[0] == "sdk_walker"]
    assert mine, f"no prediction for the SDK's track after {r['sent']} frames; faults {snapshot['faults']}"
    assert all(p[1:] == [4, p[2], 4 * p[2] * 17 * 3] for p in mine)
    assert snapshot["frames_accepted"] >= 10 and not snapshot["faults"].get("type_hash")
