"""``edge-ros2 --config CELL.yaml``: an rclpy node beside edge-predict, on whatever RMW the ROS 2 system runs.

- every prediction, as edge-predict published it, on ``ros2.predictions_topic`` (``transfusion_msgs/msg/Prediction``;
  reliable, keep last 10) and its status on ``ros2.status_topic`` (``PredictorStatus``; reliable, keep last 1,
  transient local: a late subscriber gets the newest at once);
- the predictions drawn for RViz on ``ros2.bridge.markers_topic`` (``visualization_msgs/msg/MarkerArray``,
  :mod:`edge.ros2.markers`), in the cell's ``skeleton.frame_id``;
- ``transfusion_msgs/msg/SkeletonFrame`` from ``ros2.skeletons_topic`` and, with ``ros2.bridge.azure_kinect_topic``,
  the Azure Kinect ROS driver's body markers, into edge-predict's input (:mod:`edge.ros2.inputs`).

It runs in the ROS 2 environment (``python3 -m edge.ros2.setup``); where ``transfusion_msgs`` does not import, it
starts itself again once in :func:`edge.ros2.setup.messages_env`, and refuses a missing or stale build.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

from edge.config import load_config
from edge.ros2 import setup
from edge.ros2.bridge import BridgePlan, PredictionFeed, node_zenoh_config, open_zenoh
from edge.ros2.inputs import MAX_KINECT_MARKERS, FaultLog, FrameRouter, InputPublisher, KinectConverter
from edge.ros2.markers import CYLINDER, SPHERE, MarkerBook, Predicted, Shape, shapes
from edge.runtime.threads import start_thread
from edge.typedconfig import ConfigError

log = logging.getLogger("edge-ros2")

RESTARTED = "EDGE_ROS2_MESSAGES_ENV"  # set in the environment the node starts itself again in


def messages_ready(argv: list[str], env_dir: Path | None = None) -> str | None:
    """None once ``transfusion_msgs`` imports with its type support; otherwise this process is replaced by one in
    :func:`edge.ros2.setup.messages_env` of ``env_dir`` (this Python's environment) once, or the refusal is
    returned."""
    env_dir = Path(sys.prefix) if env_dir is None else env_dir
    built = setup.built_digest(env_dir)
    if built is not None and built != setup.sources_digest():
        return (f"{env_dir}'s transfusion_msgs was built from other .msg files than this package's: "
                f"python3 -m edge.ros2.setup --venv {env_dir} --skip-install")
    try:
        from transfusion_msgs.msg import Prediction, PredictorStatus, SkeletonFrame

        for t in (Prediction, PredictorStatus, SkeletonFrame):
            type(t).__import_type_support__()
        if all(type(t)._TYPE_SUPPORT is not None for t in (Prediction, PredictorStatus, SkeletonFrame)):
            return None
    except ImportError:
        pass
    if importlib.util.find_spec("rclpy") is None:
        return (f"rclpy is not installed in {sys.prefix}: edge-ros2 runs in the ROS 2 environment that python3 -m "
                f"edge.ros2.setup makes ({setup.DEFAULT_VENV}/bin/edge-ros2)")
    if built is None:
        return f"{env_dir} holds no transfusion_msgs build: python3 -m edge.ros2.setup --venv {env_dir}"
    if os.environ.get(RESTARTED):
        return f"transfusion_msgs does not import even in the environment of its build in {env_dir}"
    env = setup.messages_env(env_dir)
    env[RESTARTED] = "1"
    os.execve(sys.executable, [sys.executable, "-m", "edge.ros2.node", *argv], env)  # does not return


class Painter:
    """The marker thread: the newest prediction of each track drawn at most every ``plan.marker_period_s``, and
    the markers of a track silent for ``plan.silent_s`` deleted. Zenoh's callback only leaves predictions here."""

    def __init__(self, plan: BridgePlan, publisher, faults: FaultLog):
        self.plan, self.publisher, self.faults = plan, publisher, faults
        self.book = MarkerBook(max_tracks=4 * plan.max_tracks)
        self._pending: dict[str, Predicted] = {}
        self._due: dict[str, float] = {}
        self._wake, self._stop = threading.Condition(), threading.Event()
        self.arrays = 0
        self.thread = start_thread("markers", self._loop)

    def submit(self, p: Predicted) -> None:
        with self._wake:
            self._pending[p.track] = p
            self._wake.notify()

    def _loop(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            with self._wake:
                ready = [t for t in self._pending if self._due.get(t, 0.0) <= now]
                batch = [self._pending.pop(t) for t in ready]
                if not batch:
                    waits = [self._due[t] - now for t in self._pending] + [0.25]
                    self._wake.wait(max(min(waits), 0.005))
            for p in batch:
                self._due[p.track] = now + self.plan.marker_period_s
                self.faults.guarded("markers", self._draw)(p)
            gone = self.book.silent(now, self.plan.silent_s)
            if gone:
                self._due = {t: d for t, d in self._due.items() if t in self.book.shown}
                self.publisher.publish(marker_array([], gone, self.plan.frame_id, (0, 0), 0.0))

    def _draw(self, p: Predicted) -> None:
        drawn = shapes(p, self.plan.drawing)
        gone = self.book.draw(p.track, drawn, time.monotonic())
        self.publisher.publish(marker_array(drawn, gone, self.plan.frame_id, p.stamp, 2 * self.plan.silent_s))
        self.arrays += 1

    def close(self) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify()
        self.thread.join(5)


def marker_array(drawn: list[Shape], gone: list[tuple[str, int]], frame_id: str, stamp: tuple[int, int],
                 lifetime_s: float):
    """The MarkerArray of ``drawn`` (ADD, lasting ``lifetime_s``) and of ``gone`` (DELETE)."""
    from builtin_interfaces.msg import Duration, Time
    from geometry_msgs.msg import Point, Vector3
    from std_msgs.msg import ColorRGBA, Header
    from visualization_msgs.msg import Marker, MarkerArray

    header = Header(stamp=Time(sec=stamp[0], nanosec=stamp[1]), frame_id=frame_id)
    life = Duration(sec=int(lifetime_s), nanosec=int(lifetime_s % 1 * 1e9))
    out = MarkerArray()
    for s in drawn:
        m = Marker(header=header, ns=s.ns, id=s.id, type=s.kind, action=Marker.ADD, lifetime=life,
                   scale=Vector3(x=s.scale[0], y=s.scale[1], z=s.scale[2]),
                   color=ColorRGBA(r=s.color[0], g=s.color[1], b=s.color[2], a=s.color[3]))
        m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = s.orientation
        if s.kind in (SPHERE, CYLINDER):
            x, y, z = s.points[0].tolist()
            m.pose.position = Point(x=x, y=y, z=z)
        else:
            m.points = [Point(x=x, y=y, z=z) for x, y, z in s.points.tolist()]
        out.markers.append(m)
    out.markers += [Marker(header=header, ns=ns, id=i, action=Marker.DELETE) for ns, i in gone]
    return out


class BridgeNode:
    """The rclpy node and its Zenoh side, wired (the module's docstring says what goes where)."""

    def __init__(self, plan: BridgePlan, session, faults: FaultLog):
        import rclpy
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from transfusion_msgs.msg import Prediction, PredictorStatus, SkeletonFrame
        from visualization_msgs.msg import MarkerArray

        def qos(depth, durability=DurabilityPolicy.VOLATILE, reliability=ReliabilityPolicy.RELIABLE):
            return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                              durability=durability)

        self.plan, self.faults = plan, faults
        self.node = rclpy.create_node(plan.node, namespace=plan.namespace)
        self.predictions = self.node.create_publisher(Prediction, plan.predictions_topic, qos(10))
        self.status = self.node.create_publisher(PredictorStatus, plan.status_topic,
                                                 qos(1, DurabilityPolicy.TRANSIENT_LOCAL))
        self.painter = Painter(plan, self.node.create_publisher(MarkerArray, plan.markers_topic, qos(10)), faults)
        self.inputs = InputPublisher(session, plan.base)
        sensor = qos(10, reliability=ReliabilityPolicy.BEST_EFFORT)  # takes reliable and best-effort publishers
        router = FrameRouter(self.inputs, plan.input_joints, plan.frame_bytes, faults)
        self.node.create_subscription(SkeletonFrame, plan.skeletons_topic, faults.guarded("SkeletonFrame", router.frame),
                                      sensor, raw=True)
        if plan.kinect is not None:
            k = plan.kinect
            self.kinect = KinectConverter(self.inputs, k.joint_names, k.unit_m, k.track_prefix, k.max_bodies, faults)
            self.node.create_subscription(MarkerArray, k.topic, faults.guarded("Azure Kinect", self._kinect), sensor)
        self.feed = PredictionFeed(session, plan, self._prediction, self.status.publish, faults)
        if plan.native_mode and os.environ.get("RMW_IMPLEMENTATION") == "rmw_zenoh_cpp":
            log.warning("ros2.enabled: edge-predict itself publishes %s and %s on rmw_zenoh; on rmw_zenoh_cpp this "
                        "node publishes them a second time", plan.predictions_topic, plan.status_topic)
        log.info("node %s%s on %s: %s and %s -> %s, %s, %s; %s%s -> %s/skeleton/<track>",
                 plan.namespace.rstrip("/") + "/", plan.node, os.environ.get("RMW_IMPLEMENTATION", "the default RMW"),
                 plan.prediction_key, plan.status_key, plan.predictions_topic, plan.status_topic, plan.markers_topic,
                 plan.skeletons_topic, f", {plan.kinect.topic} (Azure Kinect)" if plan.kinect else "", plan.base)

    def _prediction(self, payload: bytes, drawn: Predicted) -> None:
        self.predictions.publish(payload)  # the CDR as edge-predict wrote it
        self.painter.submit(drawn)

    def _kinect(self, msg) -> None:
        markers = msg.markers
        if len(markers) > MAX_KINECT_MARKERS:
            self.faults("kinect_oversized", f"a MarkerArray of {len(markers)} markers, over {MAX_KINECT_MARKERS}; "
                        "not read")
        elif markers:
            head = markers[0].header
            self.kinect.markers((head.stamp.sec, head.stamp.nanosec), head.frame_id,
                                [(m.id, m.action, m.pose.position.x, m.pose.position.y, m.pose.position.z)
                                 for m in markers])

    def counts(self) -> str:
        return (f"{self.feed.predictions} predictions, {self.feed.statuses} status messages, {self.painter.arrays} "
                f"marker arrays out; {self.inputs.sent} frames in; faults: {self.faults.summary()}")

    def close(self) -> None:
        self.feed.close()
        self.painter.close()
        self.inputs.close()
        self.node.destroy_node()


def run(plan: BridgePlan, make_config, duration: float | None) -> int:
    """Until SIGINT or SIGTERM (or ``duration`` seconds): the session opened (waiting for edge-predict), the node
    spun, everything closed."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_zenoh(make_config, stop)
    if session is None:
        return 0
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    faults = FaultLog()
    try:
        bridge = BridgeNode(plan, session, faults)
        executor = SingleThreadedExecutor()
        executor.add_node(bridge.node)
        end = None if duration is None else time.monotonic() + duration
        try:
            while not stop.is_set() and (end is None or time.monotonic() < end):
                executor.spin_once(timeout_sec=0.1)
        finally:
            log.info("stopped: %s", bridge.counts())
            bridge.close()
    finally:
        rclpy.try_shutdown()
        session.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="edge-ros2", description="An rclpy node beside edge-predict: its predictions, "
                                "status and RViz markers on ROS 2, ROS 2 skeleton topics into its input.")
    p.add_argument("--config", required=True, help="the cell's YAML, as edge-predict is given it")
    p.add_argument("--connect", action="append", help="edge-predict's (or the router's) Zenoh endpoint, repeatable "
                   "(default: from the cell's zenoh section)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    refusal = messages_ready(argv)
    if refusal:
        log.error("%s", refusal)
        return 2
    try:
        cfg = load_config(args.config)
        plan = BridgePlan.from_config(cfg)
        node_zenoh_config(cfg, args.connect)  # a configuration problem now, not on the first try
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    return run(plan, lambda: node_zenoh_config(cfg, args.connect), args.duration)


if __name__ == "__main__":
    sys.exit(main())
