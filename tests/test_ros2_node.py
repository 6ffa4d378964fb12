"""edge-ros2: the node's parts on real Zenoh sessions and real messages, then the node itself between a real
``edge-predict`` (this environment) and plain rclpy processes over Fast DDS (the ROS 2 environment,
``tests/ros2env.py``): predictions, status and RViz markers out; SkeletonFrame and Azure Kinect body markers in."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from edge import messages
from edge.config import load_config
from edge.io.skeletons import SkeletonMap, load_preset
from edge.messages import skeleton_cdr
from edge.recording.loaders import load_npz_clips
from edge.ros2 import markers
from edge.ros2.bridge import BridgePlan, node_zenoh_config
from edge.ros2.inputs import FaultLog, FrameRouter, InputPublisher, KinectConverter
from edge.ros2.node import messages_ready
from edge.typedconfig import ConfigError
from tests.conftest import ROOT, SAMPLE, SHIPPED_CHECKPOINT
from tests.ros2env import ros2_env, ros2_python, run_ros2
from tests.zenoh_util import Collector, free_port, open_client, wait_connected

KINECT = load_preset("azure_kinect32").joints
PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 8, 11, 12, 8, 14, 15]  # the shipped models' 17 joints


def prediction(track="p1", k=6, f=100, j=17, step=0.02, seed=0, radius=None, limb=0.0):
    rng = np.random.default_rng(seed)
    mean = rng.normal(0, 0.3, (f, j, 3)).astype(np.float32)
    return messages.msg_class(messages.PREDICTION)(
        header=messages.header(100.25, "cell"), track_id=track, joint_names=[f"j{i}" for i in range(j)],
        step=messages.duration(step), hypotheses=k, horizon=f,
        positions=(mean[None] + rng.normal(0, 0.05, (k, f, j, 3))).astype(np.float32).reshape(-1),
        mean=mean.reshape(-1), radius90=(np.full((f, j), 0.1, np.float32) if radius is None else radius).reshape(-1),
        centre_share=np.ones(f, np.float32), hypotheses_share=np.ones(f, np.float32), model="m", envelope="joint",
        parents=np.array(PARENTS[:j], np.int32), limb_radius=np.full(j, limb, np.float32))


# ---- the markers -------------------------------------------------------------------------------------------------
def test_a_prediction_is_drawn_as_bones_hypotheses_and_envelope_spheres():
    radius = np.full((100, 17), 0.1, np.float32)
    radius[49, 3] = np.nan  # one joint's radius unknown at 1 s: its sphere is left out
    msg = prediction(radius=radius)
    p = markers.predicted(messages.decode(messages.encode(msg, messages.PREDICTION), messages.PREDICTION), "p1")
    drawn = markers.shapes(p, markers.Drawing(hypotheses=3, horizons_s=(0.5, 1.0)))
    kinds = {}
    for s in drawn:
        kinds.setdefault(s.ns, []).append(s)
    assert sorted(kinds) == ["p1/capsules", "p1/centre", "p1/current", "p1/envelope", "p1/hypotheses"]
    assert [s.id for s in kinds["p1/hypotheses"]] == [0, 1, 2] and [s.id for s in kinds["p1/centre"]] == [0, 1]
    assert all(s.kind == markers.LINE_LIST and s.points.shape == (32, 3) for s in kinds["p1/current"])  # 16 bones
    current = kinds["p1/current"][0].points
    np.testing.assert_allclose(current[:2], p.mean[0, [1, 0]])  # the first bone: joint 1 to its parent, 0
    np.testing.assert_allclose(kinds["p1/hypotheses"][2].points[0], p.hypotheses[2, 99, 1], rtol=1e-6)
    spheres = kinds["p1/envelope"]
    assert len(spheres) == 2 * 17 - 1 and all(s.kind == markers.SPHERE for s in spheres)
    assert 17 + 3 not in {s.id for s in spheres}  # the unknown radius: id horizon * J + joint, not drawn
    at_half = next(s for s in spheres if s.id == 5)  # 0.5 s ahead is future frame 24 (0-based)
    np.testing.assert_allclose(at_half.points[0], p.mean[24, 5])
    np.testing.assert_allclose(at_half.scale, 0.2, rtol=1e-6)


def test_the_occupied_space_is_drawn_as_a_cylinder_and_two_spheres_per_bone():
    """Each capsule's markers are the capsule of edge.pipeline.capsules: a CYLINDER whose z axis, turned by its
    orientation, runs from one end to the other, and a SPHERE at each end, all of the capsule's diameter."""
    from edge.pipeline.capsules import bone_capsules

    radius = np.random.default_rng(1).uniform(0.05, 0.2, (100, 17)).astype(np.float32)
    radius[49, 3] = np.nan  # the bone to joint 3 at 1 s: left out
    msg = prediction(radius=radius, limb=0.04)
    p = markers.predicted(messages.decode(messages.encode(msg, messages.PREDICTION), messages.PREDICTION), "p1")
    drawn = [s for s in markers.shapes(p, markers.Drawing(capsules_s=(0.5, 1.0))) if s.ns == "p1/capsules"]
    assert len(drawn) == 3 * (2 * 16 - 1) and len({s.id for s in drawn}) == len(drawn)
    for h, f in enumerate((24, 49)):
        a, b, r = bone_capsules(p.mean[f].astype(np.float64), p.radius[f].astype(np.float64), p.parents,
                                p.limb_radius)
        for bone in range(16):
            got = [s for s in drawn if s.id // 3 == h * 16 + bone]
            if f == 49 and bone == 2:  # joint 3's bone is the third
                assert not got
                continue
            cylinder, end_a, end_b = sorted(got, key=lambda s: s.id)
            assert (cylinder.kind, end_a.kind, end_b.kind) == (markers.CYLINDER, markers.SPHERE, markers.SPHERE)
            x, y, z, w = cylinder.orientation
            axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])  # R @ +z
            half = axis * cylinder.scale[2] / 2
            np.testing.assert_allclose(cylinder.points[0] - half, a[bone], atol=1e-5)
            np.testing.assert_allclose(cylinder.points[0] + half, b[bone], atol=1e-5)
            np.testing.assert_allclose([cylinder.scale[0], end_a.scale[0], end_b.scale[0]], 2 * r[bone], rtol=1e-6)
            np.testing.assert_allclose(np.vstack([end_a.points, end_b.points]), [a[bone], b[bone]], atol=1e-6)
    none = prediction()
    none.limb_radius = np.zeros(0, np.float32)  # a message without limb radii: no capsules, the rest drawn
    p = markers.predicted(none, "p1")
    assert p.limb_radius is None and not any(s.ns == "p1/capsules" for s in markers.shapes(p, markers.Drawing()))


def test_the_book_deletes_what_a_track_no_longer_draws_and_a_silent_track():
    book = markers.MarkerBook(max_tracks=2)
    line = markers.Shape("a/current", 0, markers.LINE_LIST, np.zeros((2, 3)), (0.02, 0, 0), (1, 1, 1, 1))
    more = [line, line._replace(ns="a/hypotheses", id=1)]
    assert book.draw("a", more, now=0.0) == []
    assert book.draw("a", [line], now=1.0) == [("a/hypotheses", 1)]
    assert book.draw("b", [line._replace(ns="b/current")], now=2.0) == []
    assert book.silent(now=3.5, after_s=2.0) == [("a/current", 0)] and list(book.shown) == ["b"]
    book.draw("c", [line._replace(ns="c/current")], now=4.0)
    assert book.draw("d", [line._replace(ns="d/current")], now=5.0) == [("b/current", 0)]  # over max_tracks


def test_a_prediction_whose_sizes_disagree_is_refused_naming_the_field():
    msg = prediction()
    msg.mean = msg.mean[:-3]
    with pytest.raises(ValueError, match="mean has"):
        markers.predicted(msg, "p1")
    msg = prediction()
    msg.parents = np.array([-1] + [17] * 16, np.int32)
    with pytest.raises(ValueError, match="parents"):
        markers.predicted(msg, "p1")


# ---- the input: real Zenoh on loopback ------------------------------------------------------------------------------
@pytest.fixture
def zenoh_pair(port):
    from edge.io.zenoh_session import open_peer

    server = open_peer([], [f"tcp/127.0.0.1:{port}"])
    client = open_client(port)
    frames = Collector(server, "hrc/t/skeleton/*")
    time.sleep(0.3)
    yield client, frames
    frames.close()
    client.close()
    server.close()


def test_azure_kinect_markers_become_one_skeleton_frame_per_body(zenoh_pair):
    client, frames = zenoh_pair
    faults = FaultLog()
    out = InputPublisher(client, "hrc/t")
    conv = KinectConverter(out, KINECT, 0.001, "kinect", max_bodies=2, faults=faults)
    pose = np.random.default_rng(1).normal(0, 1, (2, 32, 3))
    items = [(body * 100 + j, 0, *pose[i, j]) for i, body in enumerate((3, 12)) for j in range(32)]
    items[5] = (305, 0, math.nan, 0.0, 1.0)  # one joint not finite: marked missing
    items += [(340, 0, 0.0, 0.0, 0.0), (-1, 0, 0.0, 0.0, 0.0), (301, 3, 0.0, 0.0, 0.0), (700, 0, 0.0, 0.0, 0.0)]
    assert conv.markers((12, 500), "depth_camera_link", items) == 2
    assert frames.wait(2, timeout=5)
    got = {k: skeleton_cdr.SkeletonReader(KINECT).read(p) for k, p, _, _ in frames.samples}
    assert sorted(got) == ["hrc/t/skeleton/kinect12", "hrc/t/skeleton/kinect3"]
    f = got["hrc/t/skeleton/kinect3"]
    assert (f.sec, f.nanosec, f.frame_id, f.track_id, f.joint_names) == (12, 500, "depth_camera_link", "kinect3", None)
    assert f.valid.tolist() == [1] * 5 + [0] + [1] * 26
    mm = f.positions.reshape(32, 3)
    np.testing.assert_allclose(np.delete(mm, 5, 0), np.delete(pose[0], 5, 0) * 1000, rtol=1e-6)  # metres -> mm
    assert all(messages.Attachment.decode(a) is not None for _, _, a, _ in frames.samples)
    assert faults.counts == {"kinect_marker_id": 2, "kinect_bodies": 1}  # 340, -1; body 7 over max_bodies


def test_skeleton_frames_are_routed_unchanged_and_bad_ones_refused(zenoh_pair):
    client, frames = zenoh_pair
    faults = FaultLog()
    names = ["a", "b"]
    router = FrameRouter(InputPublisher(client, "hrc/t"), names, max_bytes=400, faults=faults)
    good = messages.encode(messages.skeleton_frame(5.0, "walker", names, np.ones((2, 3))), messages.SKELETON_FRAME)
    other = messages.encode(messages.skeleton_frame(5.0, "x", ["c"], np.ones((1, 3))), messages.SKELETON_FRAME)
    evil = messages.encode(messages.skeleton_frame(5.0, "evil\n", names, np.ones((2, 3))), messages.SKELETON_FRAME)
    for payload in (good, other, evil, good[:-9], good + b"\0" * 500):
        router.frame(payload)
    assert frames.wait(2, timeout=5)
    time.sleep(0.3)
    assert [(k, p) for k, p, _, _ in frames.samples] == [("hrc/t/skeleton/walker", good), ("hrc/t/skeleton/x", other)]
    assert faults.counts == {"track_id": 1, "malformed": 1, "oversized": 1}


# ---- configuration ---------------------------------------------------------------------------------------------------
def _cell(tmp_path: Path, text: str, name="cell.yaml") -> Path:
    path = tmp_path / name
    path.write_text(f"predictor: {{checkpoint: {SHIPPED_CHECKPOINT}}}\nsource: {{kind: zenoh}}\n" + text)
    return path


def test_the_plan_names_topics_keys_and_refuses_a_kinect_without_its_preset(tmp_path):
    plan = BridgePlan.from_config(load_config(_cell(tmp_path, "zenoh: {cell: c2}\nskeleton: {frame_id: lab}\n")))
    assert (plan.predictions_topic, plan.status_topic, plan.markers_topic, plan.skeletons_topic) == (
        "/hrc/c2/predictions", "/hrc/c2/predictor_status", "/hrc/c2/markers", "/hrc/c2/skeletons")
    assert (plan.prediction_key, plan.status_key, plan.frame_id, plan.kinect) == (
        "hrc/c2/prediction/*", "hrc/c2/predictor/status", "lab", None)
    native = "ros2: {enabled: true, domain_id: 3, per_track_keys: false}\n"
    plan = BridgePlan.from_config(load_config(_cell(tmp_path, native)))
    assert plan.prediction_key.startswith("3/hrc/cell1/predictions/transfusion_msgs::msg::dds_::Prediction_/RIHS01_")
    assert not plan.per_track_keys  # native mode without per-track keys: the one rmw_zenoh topic key
    kinect = "ros2: {bridge: {azure_kinect_topic: /body_tracking_data}}\n"
    plan = BridgePlan.from_config(load_config(_cell(tmp_path, kinect + "skeleton: {preset: azure_kinect32}\n")))
    assert plan.kinect.joint_names == KINECT and plan.kinect.unit_m == 0.001 and plan.input_joints == KINECT
    with pytest.raises(ConfigError, match=r"cell.yaml: key 'ros2.bridge.azure_kinect_topic'.*azure_kinect32"):
        BridgePlan.from_config(load_config(_cell(tmp_path, kinect)))
    for text, key in (("ros2: {bridge: {node: 9x}}\n", "ros2.bridge.node"),
                      ("ros2: {bridge: {markers_topic: rviz}}\n", "ros2.bridge.markers_topic"),
                      ("ros2: {bridge: {marker_horizons_s: [0]}}\n", "ros2.bridge.marker_horizons_s")):
        with pytest.raises(ConfigError, match=rf"b.yaml: key '{key}'"):
            load_config(_cell(tmp_path, text, "b.yaml"))


def test_the_node_is_a_zenoh_client_of_the_predictor_or_of_its_router(tmp_path):
    def endpoints(text: str, connect=None) -> tuple[str, list[str]]:
        conf = node_zenoh_config(load_config(_cell(tmp_path, text)), connect)
        return json.loads(conf.get_json("mode")), json.loads(conf.get_json("connect/endpoints"))

    assert endpoints("zenoh: {listen: ['tcp/0.0.0.0:7500']}\n") == ("client", ["tcp/127.0.0.1:7500"])
    assert endpoints("zenoh: {mode: client, connect: ['tcp/10.0.0.2:7447']}\n") == ("client", ["tcp/10.0.0.2:7447"])
    assert endpoints("zenoh: {}\n", ["tcp/10.0.0.3:7447"]) == ("client", ["tcp/10.0.0.3:7447"])
    with pytest.raises(ConfigError, match="key 'zenoh.listen'.*--connect"):
        endpoints("zenoh: {listen: []}\n")


def test_a_missing_or_stale_message_build_is_refused(tmp_path):
    assert "runs in the ROS 2 environment" in messages_ready([], tmp_path)  # this environment has no rclpy
    (tmp_path / "transfusion_msgs" / "install").mkdir(parents=True)
    (tmp_path / "transfusion_msgs" / "install" / "sources.sha256").write_text("0" * 64 + "\n")
    assert "built from other .msg files" in messages_ready([], tmp_path)


def test_without_a_build_the_ros2_environment_refuses_and_with_one_imports(tmp_path):
    code = ("import sys; from pathlib import Path; from edge.ros2.node import messages_ready\n"
            "print(messages_ready([], Path(sys.argv[1])))")
    python = str(ros2_python())
    plain = subprocess.run([python, "-c", code, str(tmp_path)], env=_node_env(_domain()), cwd=ROOT, check=True,
                           capture_output=True, text=True, timeout=60)
    assert f"{tmp_path} holds no transfusion_msgs build" in plain.stdout
    built = run_ros2(code, _domain(), args=(tmp_path,))  # in its messages_env: nothing to refuse
    assert built.stdout.split()[-1] == "None"


# ---- the node between edge-predict and rclpy ---------------------------------------------------------------------
def test_the_node_imports_neither_torch_nor_filterpy(tmp_path):
    code = ("import sys, edge.ros2.node, edge.ros2.bridge as b, transfusion_msgs.msg, rclpy, visualization_msgs.msg\n"
            "from edge.config import load_config\n"
            "b.BridgePlan.from_config(load_config(sys.argv[1]))\n"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'filterpy', 'trainer'}))")
    config = _cell(tmp_path, "skeleton: {preset: azure_kinect32}\nros2: {bridge: {azure_kinect_topic: /k}}\n")
    assert run_ros2(code, _domain(), args=(config,)).stdout.split()[-1] == "[]"


def _domain() -> int:
    return random.randint(1, 100)


def _node_env(domain: int) -> dict:
    """A plain environment with the ROS 2 settings only: the node finds transfusion_msgs' build itself."""
    env = {k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH", "PYTHONPATH", "LD_LIBRARY_PATH")}
    return env | {"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp", "ROS_DOMAIN_ID": str(domain),
                  "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "PYTHONUNBUFFERED": "1"}


class Processes:
    """edge-predict, the node and an rclpy script, started together and stopped (SIGINT) whatever happens."""

    def __init__(self, config: Path, domain: int):
        self.config, self.domain, self.procs = config, domain, {}
        self.done: dict[str, tuple[int, str]] = {}  # name -> (exit status, output), once stopped

    def start(self, name: str, cmd: list[str], env: dict | None = None, out=subprocess.STDOUT) -> subprocess.Popen:
        self.procs[name] = subprocess.Popen([str(c) for c in cmd], cwd=ROOT, env=env or dict(os.environ),
                                            stdout=subprocess.PIPE, stderr=out, text=True)
        return self.procs[name]

    def predictor_and_node(self) -> None:
        self.start("edge-predict", [sys.executable, "-m", "edge.runtime.cli", "--config", self.config])
        self.start("edge-ros2", [ros2_python(), "-m", "edge.ros2.node", "--config", self.config], _node_env(self.domain))

    def script(self, code: str, *args, timeout: float) -> dict:
        proc = self.start("rclpy", [ros2_python(), "-c", code, *args], ros2_env(self.domain), subprocess.PIPE)
        out, err = proc.communicate(timeout=timeout)
        assert proc.returncode == 0, f"{err[-3000:]}\n{self.logs()}"
        return json.loads(out.strip().splitlines()[-1])

    def stop(self) -> dict[str, tuple[int, str]]:
        done = {}
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for name, p in self.procs.items():
            try:
                out, _ = p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                out, _ = p.communicate()
            done[name] = (p.returncode, out or "")
        self.done = done
        return done

    def logs(self) -> str:
        """The output of edge-predict and the node, once stopped."""
        return "\n".join(f"--- {n}\n{self.done[n][1][-3000:] if n in self.done else '(running)'}"
                         for n in self.procs if n != "rclpy")


SUBSCRIBER = r"""
import json, math, sys, time
import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile
from transfusion_msgs.msg import Prediction, PredictorStatus
from visualization_msgs.msg import MarkerArray
base, seconds, want = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
rclpy.init()
node = rclpy.create_node("test_subscriber")
got = {"predictions": [], "status": [], "markers": []}
node.create_subscription(Prediction, f"/{base}/predictions", lambda m: got["predictions"].append({
    "track": m.track_id, "stamp": [m.header.stamp.sec, m.header.stamp.nanosec], "frame_id": m.header.frame_id,
    "k": m.hypotheses, "f": m.horizon, "joints": len(m.joint_names), "values": len(m.positions),
    "sum": math.fsum(m.positions)}), 10)
node.create_subscription(PredictorStatus, f"/{base}/predictor_status", lambda m: got["status"].append(
    {"accepted": m.frames_accepted, "model": m.model}), QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
node.create_subscription(MarkerArray, f"/{base}/markers", lambda a: got["markers"].append(
    [[m.ns, m.id, m.type, m.action, m.header.frame_id, len(m.points), m.scale.x] for m in a.markers]), 10)
end = time.time() + seconds
while time.time() < end and not (len(got["predictions"]) >= want and got["status"] and len(got["markers"]) >= want):
    rclpy.spin_once(node, timeout_sec=0.1)
print(json.dumps(got))
"""


@pytest.mark.e2e
@pytest.mark.timeout(180)
def test_predictions_status_and_markers_reach_a_ros2_subscriber(tmp_path):
    ros2_python()  # skips (or fails under CI) before anything starts where the ROS 2 environment is missing
    port, cell, domain = free_port(), f"node{random.randint(0, 9999)}", _domain()
    config = tmp_path / "cell.yaml"
    config.write_text(f"""
zenoh: {{listen: ["tcp/127.0.0.1:{port}"], cell: {cell}}}
source: {{replay: {{subject: S02, rate_hz: 60}}}}
skeleton: {{frame_id: testcell}}
predictor: {{checkpoint: {SHIPPED_CHECKPOINT}, hypotheses: 6, rate_hz: 5, backend: torch, process: false}}
recording: {{enabled: false}}
log: {{status_line: false}}
ros2: {{bridge: {{marker_hypotheses: 3, marker_horizons_s: [0.5, 1.0]}}}}
""")
    run = Processes(config, domain)
    client = open_client(port)
    try:
        run.predictor_and_node()
        wait_connected(client, f"hrc/{cell}/alive/predictor", timeout=90)
        zenoh_preds = Collector(client, f"hrc/{cell}/prediction/*")
        got = run.script(SUBSCRIBER, f"hrc/{cell}", 40, 8, timeout=60)
    finally:
        done = run.stop()
        client.close()
    assert done["edge-ros2"][0] == 0 and "faults: none" in done["edge-ros2"][1], done["edge-ros2"][1][-3000:]
    preds = got["predictions"]
    assert len(preds) >= 8, got
    assert {(p["track"], p["k"], p["f"], p["joints"], p["values"], p["frame_id"]) for p in preds} == {
        ("person1", 6, 100, 17, 6 * 100 * 17 * 3, "testcell")}
    sent = {}
    for _, payload, _, _ in zenoh_preds.samples:
        m = messages.decode(payload, messages.PREDICTION)
        sent[(m.header.stamp.sec, m.header.stamp.nanosec)] = math.fsum(m.positions.tolist())
    assert all(sent.get(tuple(p["stamp"])) == p["sum"] for p in preds)  # each one as edge-predict published it
    assert got["status"] and got["status"][-1]["model"].startswith("transfusion-cmu.safetensors")
    arrays = [a for a in got["markers"] if all(m[3] == 0 for m in a)]  # ADD only (no track went away)
    assert len(arrays) >= 8
    for a in arrays:
        kinds = sorted({(ns.split("/", 1)[1], kind) for ns, _, kind, *_ in a})
        assert kinds == [("capsules", 2), ("capsules", 3), ("centre", 5), ("current", 5), ("envelope", 2),
                         ("hypotheses", 5)]
        assert {m[4] for m in a} == {"testcell"} and {ns.split("/")[0] for ns, *_ in a} == {"person1"}
        assert len(a) == 1 + 3 + 2 + 2 * 17 + 3 * 16  # every bone list has the 16 bones: 32 points
        assert all(m[5] == 32 for m in a if m[2] == 5) and all(m[6] > 0 for m in a)
    assert len({tuple(tuple(m[:2]) for m in a) for a in arrays}) == 1  # stable ns and ids: each replaces the last


PUBLISHER = r"""
import array, json, sys, time
import numpy as np
import rclpy
from std_msgs.msg import Header
from transfusion_msgs.msg import Prediction, SkeletonFrame
from visualization_msgs.msg import Marker, MarkerArray
frames_file, base, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
data = np.load(frames_file)
names, mm, metres, rate = [str(n) for n in data["names"]], data["skeleton_mm"], data["kinect_m"], float(data["rate"])
rclpy.init()
node = rclpy.create_node("test_driver")
frames = node.create_publisher(SkeletonFrame, f"/{base}/skeletons", 10)
kinect = node.create_publisher(MarkerArray, "/body_tracking_data", 1)  # the driver's QoS: reliable, depth 1
seen, shown, deleted = {}, {}, set()

def on_prediction(m):
    seen[m.track_id] = {"k": m.hypotheses, "mean0": np.asarray(m.mean[:17 * 3]).tolist()}  # the newest

def on_markers(a):
    for m in a.markers:
        if m.action == Marker.DELETE:
            deleted.add((m.ns, m.id))
        else:
            shown.setdefault(m.ns.split("/")[0], set()).add((m.ns, m.id))

def body(head, pose, extra):  # as the driver's getBodyMarker: id = body * 100 + joint, metres, depth frame
    out = []
    for n in [300 + j for j in range(32)] + extra:
        m = Marker(header=head, id=n, type=Marker.SPHERE, action=Marker.ADD)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = metres[pose, n % 100 % 32].tolist()
        m.pose.orientation.w = 1.0
        m.lifetime.nanosec = 250_000_000
        out.append(m)
    return MarkerArray(markers=out)

node.create_subscription(Prediction, f"/{base}/predictions", on_prediction, 10)
node.create_subscription(MarkerArray, f"/{base}/markers", on_markers, 10)
start, i, bad_left = time.time(), 0, 2
while time.time() < start + seconds and (len(seen) < 2 or len(shown) < 2 or bad_left):
    rclpy.spin_once(node, timeout_sec=max(start + i / rate - time.time(), 0.0))
    if time.time() < start + i / rate:
        continue
    stamp = node.get_clock().now().to_msg()
    pose = i % len(mm)
    bad = bool(seen) and bad_left > 0  # once the node is heard from; twice: a best-effort subscription may miss one
    bad_left -= bad
    for track in ["rosperson"] + (["evil\n"] if bad else []):  # refused by its track id
        frames.publish(SkeletonFrame(header=Header(stamp=stamp, frame_id="mocap"), track_id=track, joint_names=names,
                                     positions=array.array("f", mm[pose].astype(np.float32).tobytes()),
                                     valid=array.array("B", [1] * len(names))))
    kinect.publish(body(Header(stamp=stamp, frame_id="depth_camera_link"), pose, [340] if bad else []))
    i += 1
last = {t: sorted(ids) for t, ids in shown.items()}
shown.clear()
quiet = time.time() + 4.0  # the tracks go silent: their markers are deleted after filter.track_timeout_s
while time.time() < quiet and not all(set(map(tuple, ids)) <= deleted for ids in last.values()):
    rclpy.spin_once(node, timeout_sec=0.1)
print(json.dumps({"seen": seen, "last": last, "deleted": sorted(deleted), "sent": i}))
"""


def _kinect_frames(config: Path, out: Path, rate: float = 30.0) -> np.ndarray:
    """The sample clip as the Azure Kinect would see it from where the cell puts it: the 32 joints
    (examples/publish_azure_kinect.py), in the SDK's units and axes for SkeletonFrame and in metres for the driver's
    markers; returns the clip in the cell frame (z up: the model's 17 joints) at ``rate``."""
    spec = importlib.util.spec_from_file_location("publish_azure_kinect", ROOT / "examples" / "publish_azure_kinect.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    clips, _, clip_rate = load_npz_clips(SAMPLE, "S35")
    clip = clips[0]
    t = np.arange(0, (len(clip) - 1) / clip_rate, 1 / rate) * clip_rate
    a = np.minimum(t.astype(int), len(clip) - 2)
    y_up = clip[a] + (t - a)[:, None, None] * (clip[a + 1] - clip[a])
    y_up = np.concatenate([y_up, y_up[-2:0:-1]])  # forwards then backwards, played in a loop: no jump
    azure = np.stack([example.azure_pose(p) for p in y_up])  # placed by the clip's own y-up frame
    z_up = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # the cell's y up -> z up (x kept)
    sensor = SkeletonMap.from_config(load_config(config)).from_cell(azure @ z_up.T)
    np.savez(out, names=np.array(KINECT), skeleton_mm=sensor, kinect_m=sensor / 1000.0, rate=rate)
    return y_up @ z_up.T


@pytest.mark.e2e
@pytest.mark.timeout(180)
def test_ros2_skeleton_frames_and_azure_kinect_markers_become_predictions(tmp_path):
    """The example cell (examples/ros2_azure_kinect_cell.yaml), with a port, a cell and a short timeout of its own."""
    import yaml

    ros2_python()  # skips (or fails under CI) before anything starts where the ROS 2 environment is missing
    port, cell, domain = free_port(), f"node{random.randint(0, 9999)}", _domain()
    example = yaml.safe_load((ROOT / "examples" / "ros2_azure_kinect_cell.yaml").read_text())
    example |= {"zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "cell": cell}, "filter": {"track_timeout_s": 1.0},
                "predictor": {"checkpoint": str(SHIPPED_CHECKPOINT), "hypotheses": 4, "rate_hz": 5, "backend": "torch",
                              "process": False},
                "recording": {"enabled": False}, "log": {"status_line": False}}
    example["ros2"]["bridge"]["marker_rate_hz"] = 5
    config = tmp_path / "cell.yaml"
    config.write_text(yaml.safe_dump(example))
    clip = _kinect_frames(config, tmp_path / "frames.npz")
    run = Processes(config, domain)
    client = open_client(port)
    try:
        run.predictor_and_node()
        wait_connected(client, f"hrc/{cell}/alive/predictor", timeout=90)
        status = Collector(client, f"hrc/{cell}/predictor/status")
        got = run.script(PUBLISHER, tmp_path / "frames.npz", f"hrc/{cell}", 40, timeout=70)
        time.sleep(1.2)
    finally:
        done = run.stop()
        client.close()
    assert sorted(got["seen"]) == ["kinect3", "rosperson"], (got, run.logs())
    for track, first in got["seen"].items():
        assert first["k"] == 4
        centre = np.array(first["mean0"]).reshape(17, 3)  # the pose now, in the cell frame: one of the clip's
        nearest = np.linalg.norm(clip - centre, axis=-1).mean(axis=-1).min()
        assert nearest < 0.15, (track, nearest)
    deleted = {tuple(d) for d in got["deleted"]}
    assert got["last"] and all({tuple(i) for i in ids} <= deleted for ids in got["last"].values()), got
    node_log = done["edge-ros2"][1]
    assert done["edge-ros2"][0] == 0, node_log[-3000:]
    assert re.search(r"faults: kinect_marker_id [12], track_id [12]\n", node_log), node_log[-3000:]
    last = messages.decode(status.samples[-1][1], messages.PREDICTOR_STATUS)
    assert dict(zip(last.fault_kinds, last.fault_counts)).keys() <= {"outlier"}, last.fault_kinds
    assert last.frames_accepted >= 2 * 30 * 0.5  # both people, at least the half second that fills a window
