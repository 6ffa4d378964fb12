"""What edge-ros2 adds: the latency from a prediction's arrival on Zenoh to its arrival at a ROS 2 subscriber, and
the share of the predictions produced that reach it.

Starts the real ``edge-predict`` on the embedded replay (the shipped clips at 120 Hz, ``--tracks`` people,
``--hypotheses`` per prediction at ``--rate-hz`` per person), ``edge-ros2`` beside it, and a plain rclpy subscriber
(Fast DDS, discovery kept to this machine) in the ROS 2 environment (``python3 -m edge.ros2.setup``); this process
subscribes to the same predictions on Zenoh. Over ``--seconds`` after ``--warmup`` it reports p50/p99 of (ROS 2
arrival - Zenoh arrival) per prediction, both on this machine's clock, messages per second produced (Zenoh) and
delivered (ROS 2) and their ratio, marker arrays per second, and the node's CPU (% of one core).

    .venv/bin/python -m bench.ros2_node --seconds 60 --json runs/ros2-node.json
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.cells import ROOT, edge_predict, free_port, open_client, save, wait_alive
from bench.procs import process_cpu

SUBSCRIBER = r"""
import json, sys, time
import rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from transfusion_msgs.msg import Prediction
from visualization_msgs.msg import MarkerArray
topic, markers_topic, seconds, out = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
rclpy.init()
node = rclpy.create_node("bench_subscriber")
got, arrays = [], []
qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
node.create_subscription(Prediction, topic, lambda m: got.append(
    (time.time(), m.track_id, m.header.stamp.sec, m.header.stamp.nanosec)), qos)
node.create_subscription(MarkerArray, markers_topic, lambda a: arrays.append(time.time()), qos)
end = time.time() + seconds
while time.time() < end:
    rclpy.spin_once(node, timeout_sec=0.1)
open(out, "w").write(json.dumps({"predictions": got, "markers": arrays}))
"""


def cell_yaml(port: int, cell: str, tracks: int, hypotheses: int, rate_hz: float) -> str:
    return f"""
zenoh: {{listen: ["tcp/127.0.0.1:{port}"], cell: {cell}}}
source: {{replay: {{subject: S02, rate_hz: 120, tracks: {tracks}}}}}
predictor: {{hypotheses: {hypotheses}, rate_hz: {rate_hz}}}
recording: {{enabled: false}}
log: {{status_line: false}}
"""


def ros_env(domain: int, base: dict) -> dict:
    return base | {"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp", "ROS_DOMAIN_ID": str(domain),
                   "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "PYTHONUNBUFFERED": "1"}


class ZenohArrivals:
    """(arrival, track, sec, nanosec) of every prediction this process hears on Zenoh."""

    def __init__(self, session, key: str):
        from edge import messages

        self.got, self._lock, self._messages = [], threading.Lock(), messages
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        t = time.time()
        m = self._messages.decode(sample.payload.to_bytes(), self._messages.PREDICTION)
        with self._lock:
            self.got.append((t, m.track_id, m.header.stamp.sec, m.header.stamp.nanosec))

    def close(self) -> None:
        self._sub.undeclare()


def summary(zenoh: list, ros: list, markers: list, start: float, seconds: float) -> dict:
    """Latency and delivery over the window ``[start, start + seconds)`` of Zenoh arrivals."""
    window = [z for z in zenoh if start <= z[0] < start + seconds]
    arrived = {tuple(r[1:]): r[0] for r in ros}
    lat = np.array([arrived[tuple(z[1:])] - z[0] for z in window if tuple(z[1:]) in arrived]) * 1e3
    delivered = len(lat)
    out = {"produced": len(window), "delivered": delivered, "produced_per_s": len(window) / seconds,
           "delivered_per_s": delivered / seconds, "delivered_ratio": delivered / len(window) if window else None,
           "markers_per_s": sum(start <= t < start + seconds for t in markers) / seconds}
    if delivered:
        out["latency_ms"] = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                             "max": float(lat.max())}
    return out


def main(argv: list[str] | None = None) -> int:
    from edge.ros2 import setup

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=30.0, help="the measured window")
    p.add_argument("--warmup", type=float, default=10.0, help="seconds after the first prediction before it")
    p.add_argument("--tracks", type=int, default=2)
    p.add_argument("--hypotheses", type=int, default=50)
    p.add_argument("--rate-hz", type=float, default=10.0, help="predictions per second per person")
    p.add_argument("--ros2-venv", type=Path, default=ROOT / setup.DEFAULT_VENV)
    p.add_argument("--json")
    args = p.parse_args(argv)
    port, cell, domain = free_port(), f"bench{random.randint(0, 9999)}", random.randint(1, 100)
    tmp = Path(tempfile.mkdtemp(prefix="bench-ros2-node-"))
    config = tmp / "cell.yaml"
    config.write_text(cell_yaml(port, cell, args.tracks, args.hypotheses, args.rate_hz))
    python = setup.venv_python(args.ros2_venv)
    procs = [edge_predict(config, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    client = open_client(port)
    try:
        if not wait_alive(client, f"hrc/{cell}/alive/predictor"):
            raise SystemExit("edge-predict did not come up within 120 s")
        arrivals = ZenohArrivals(client, f"hrc/{cell}/prediction/*")
        node_env = ros_env(domain, {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "AMENT_PREFIX_PATH")})
        procs.append(subprocess.Popen([str(python), "-m", "edge.ros2.node", "--config", str(config)], cwd=ROOT,
                                      env=node_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        listen = args.warmup + args.seconds + 5.0
        sub = subprocess.Popen([str(python), "-c", SUBSCRIBER, f"/hrc/{cell}/predictions", f"/hrc/{cell}/markers",
                                str(listen), str(tmp / "ros.json")], cwd=ROOT,
                               env=ros_env(domain, setup.messages_env(args.ros2_venv)))
        procs.append(sub)
        deadline = time.time() + 60
        while not arrivals.got and time.time() < deadline:
            time.sleep(0.1)
        start = time.time() + args.warmup
        time.sleep(max(start - time.time(), 0))
        cpu0 = process_cpu(procs[1].pid)
        time.sleep(args.seconds)
        node_cpu = 100 * (process_cpu(procs[1].pid) - cpu0) / args.seconds
        sub.wait(timeout=listen + 60)
        arrivals.close()
        ros = json.loads((tmp / "ros.json").read_text())
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait(timeout=60)
        client.close()
    result = {"seconds": args.seconds, "tracks": args.tracks, "hypotheses": args.hypotheses, "rate_hz": args.rate_hz,
              "rmw": "rmw_fastrtps_cpp", "node_cpu_percent": node_cpu} | summary(
        arrivals.got, ros["predictions"], ros["markers"], start, args.seconds)
    lat = result.get("latency_ms", {})
    print(f"{result['delivered']}/{result['produced']} predictions delivered ({result['delivered_per_s']:.1f} of "
          f"{result['produced_per_s']:.1f} per s); ROS 2 - Zenoh arrival p50 {lat.get('p50', float('nan')):.2f} ms, "
          f"p99 {lat.get('p99', float('nan')):.2f} ms; {result['markers_per_s']:.1f} marker arrays per s; node CPU "
          f"{node_cpu:.0f}% of a core")
    save(args.json, result, "bench.ros2_node", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
