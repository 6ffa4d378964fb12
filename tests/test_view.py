"""The live view: a real WebSocket client speaking the Foxglove protocol (foxglove.sdk.v1) to a real
``edge-predict`` receives scene updates and status series; the recording's scene channel carries the
SDK's official schema."""

from __future__ import annotations

import json
import struct
import threading
import time

import pytest
from foxglove.messages import SceneUpdate
from mcap.reader import make_reader
from websockets.sync.client import connect

from edge.runtime.app import EdgeApp
from edge.config import CellConfig, load_config
from edge.typedconfig import ConfigError, from_dict
from tests.conftest import SAMPLE, SHIPPED_CHECKPOINT, free_port
from tests.test_capsules import read_scene
from tests.zenoh_util import Streamer, open_client, wait_connected

pytestmark = pytest.mark.e2e

BASE = "hrc/viewcell"


class FoxgloveClient(threading.Thread):
    """Subscribes to every advertised channel it is asked for and keeps (topic, log time, payload)."""

    def __init__(self, url: str, topics: set[str]):
        super().__init__(daemon=True)
        self.url, self.topics = url, topics
        self.advertised: dict[str, dict] = {}
        self.received: list[tuple[str, int, bytes]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        with connect(self.url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
            by_sub: dict[int, str] = {}
            while not self.stop.is_set():
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        subs = []
                        for c in msg["channels"]:
                            self.advertised[c["topic"]] = c
                            if c["topic"] in self.topics:
                                by_sub[len(by_sub) + 1] = c["topic"]
                                subs.append({"id": len(by_sub), "channelId": c["id"]})
                        if subs:
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif frame[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                    _, sub, log_time = struct.unpack_from("<BIQ", frame)
                    self.received.append((by_sub[sub], log_time, bytes(frame[13:])))


@pytest.fixture(scope="module")
def view_run(tmp_path_factory):
    from trainer.data.dataset import load_dataset

    tmp = tmp_path_factory.mktemp("view")
    port, view_port = free_port(), free_port()
    cfg = from_dict(CellConfig, {
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "cell": "viewcell"},
        "source": {"kind": "zenoh"},
        "predictor": {"checkpoint": str(SHIPPED_CHECKPOINT), "hypotheses": 6, "rate_hz": 5, "seed": 0},
        "recording": {"folder": str(tmp / "rec"), "scene_rate_hz": 10},
        "log": {"status_line": False, "status_period_s": 0.5},
        "view": {"backend": "foxglove", "port": view_port, "rate_hz": 10, "hypotheses": 3},
    }, "test")
    app = EdgeApp(cfg).start()
    viewer = FoxgloveClient(f"ws://127.0.0.1:{view_port}", {f"/{BASE}/scene", f"/{BASE}/status_series"})
    viewer.start()
    client = open_client(port)
    wait_connected(client, f"{BASE}/alive/predictor")
    data = load_dataset(SAMPLE)
    s = Streamer(client, BASE, list(data.skeleton.joint_names))
    s.stream({"walker": data.clips["S35"]["35_02"]}, seconds=2.5)
    time.sleep(1.0)
    viewer.stop.set()
    viewer.join(5)
    app.stop()
    yield {"viewer": viewer, "files": app.recorder.files}
    s.close()
    client.close()


def test_a_foxglove_client_receives_scene_updates_and_status_series(view_run):
    viewer = view_run["viewer"]
    scene = viewer.advertised[f"/{BASE}/scene"]
    official = SceneUpdate.get_schema()
    assert (scene["schemaName"], scene["encoding"]) == ("foxglove.SceneUpdate", "protobuf")
    assert scene["schemaEncoding"] == official.encoding
    scenes = [p for topic, _, p in viewer.received if topic == f"/{BASE}/scene"]
    assert len(scenes) >= 5, len(scenes)  # 10/s asked, while predictions come at 5/s: one a prediction
    assert all(b"track/walker" in p for p in scenes)
    series = [json.loads(p) for topic, _, p in viewer.received if topic == f"/{BASE}/status_series"]
    assert series and all(isinstance(v, float) for v in series[-1].values())
    assert {"latency_p50_ms", "predictions_per_s", "active_tracks"} <= set(series[-1])
    times = [t for topic, t, _ in viewer.received if topic == f"/{BASE}/scene"]
    assert times == sorted(times) and abs(times[-1] / 1e9 - time.time()) < 60


def test_the_recordings_scene_channel_uses_the_sdks_schema(view_run):
    found = []
    for path in view_run["files"]:
        with open(path, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages(topics=[f"/{BASE}/scene"]):
                found.append((schema, channel, message))
    assert found
    schema, channel, message = found[-1]
    official = SceneUpdate.get_schema()
    assert (schema.name, schema.encoding, schema.data) == (official.name, official.encoding, official.data)
    assert channel.message_encoding == "protobuf" and b"track/walker" in message.data


def _capsules(payload: bytes, parents) -> list:
    """The capsules (cylinders) of a scene update's one entity, checked to be one per bone with a sphere at each
    end of the same diameter."""
    entity = read_scene(payload).entities[0]
    bones = sum(1 for p in parents if p >= 0)
    assert len(entity.cylinders) == bones, (len(entity.cylinders), bones)
    diameters = {round(s.size.x, 6) for s in entity.spheres}
    assert all(round(c.size.x, 6) in diameters and c.size.x > 0.09 for c in entity.cylinders)  # limb radius 5 cm+
    return entity.cylinders


def test_the_live_view_and_the_recordings_scene_draw_the_occupied_space(view_run):
    """Both scenes carry the occupied space at 0.5 s: a capsule (cylinder and two end spheres) per bone."""
    from edge.model.checkpoint import load_checkpoint

    parents = load_checkpoint(SHIPPED_CHECKPOINT).skeleton.parents
    live = [p for topic, _, p in view_run["viewer"].received if topic == f"/{BASE}/scene"]
    recorded = []
    for path in view_run["files"]:
        with open(path, "rb") as f:
            recorded += [m.data for _, _, m in make_reader(f).iter_messages(topics=[f"/{BASE}/scene"])]
    with_prediction = [p for p in live if read_scene(p).entities[0].cylinders]
    assert with_prediction and recorded, (len(with_prediction), len(recorded))
    _capsules(with_prediction[-1], parents)
    _capsules(recorded[-1], parents)


def test_view_config_errors_name_the_key(tmp_path):
    head = f"predictor:\n  checkpoint: {SHIPPED_CHECKPOINT}\nsource:\n  kind: zenoh\nrecording:\n  enabled: false\n"
    (tmp_path / "a.yaml").write_text(head + "view:\n  backend: unity\n")
    with pytest.raises(ConfigError, match="a.yaml: key 'view.backend'"):
        load_config(tmp_path / "a.yaml")
    busy = free_port()
    (tmp_path / "b.yaml").write_text(head + f"zenoh:\n  listen: [tcp/127.0.0.1:{free_port()}]\n"
                                     f"view:\n  backend: foxglove\n  port: {busy}\n")
    import socket

    with socket.socket() as holder:
        holder.bind(("127.0.0.1", busy))
        holder.listen()
        with pytest.raises(ConfigError, match="b.yaml: key 'view.port'"):
            EdgeApp(load_config(tmp_path / "b.yaml")).start()
    (tmp_path / "c.yaml").write_text(head + f"zenoh:\n  listen: [tcp/127.0.0.1:{free_port()}]\n"
                                     f"view:\n  backend: rerun\n  rerun_port: {busy}\n  web_port: {free_port()}\n")
    with socket.socket() as holder:
        holder.bind(("0.0.0.0", busy))
        holder.listen()
        with pytest.raises(ConfigError, match=f"c.yaml: key 'view.rerun_port'.*rerun_port {busy}"):
            EdgeApp(load_config(tmp_path / "c.yaml")).start()


def test_a_rerun_client_receives_the_scene(tmp_path):
    """The Rerun backend: the rerun CLI (the real viewer's receiving side) connects to the predictor's
    gRPC server and saves what it receives; every track's entities and the status series are there."""
    import os
    import subprocess
    import sys
    import warnings

    from rerun.chunk import RrdReader
    from trainer.data.dataset import load_dataset

    port = free_port()
    cfg = from_dict(CellConfig, {
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "cell": "viewcell"},
        "source": {"kind": "zenoh"},
        "predictor": {"checkpoint": str(SHIPPED_CHECKPOINT), "hypotheses": 6, "rate_hz": 5, "seed": 0},
        "recording": {"enabled": False},
        "log": {"status_line": False, "status_period_s": 0.5},
        "view": {"backend": "rerun", "rerun_port": 0, "web_port": free_port(), "rate_hz": 10, "hypotheses": 3},
    }, "test")
    app = EdgeApp(cfg).start()
    out = tmp_path / "received.rrd"
    cli = subprocess.Popen([os.path.join(os.path.dirname(sys.executable), "rerun"), app.view.sink.grpc_url,
                            "--port", "auto", "--save", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    client = open_client(port)
    try:
        wait_connected(client, f"{BASE}/alive/predictor")
        data = load_dataset(SAMPLE)
        s = Streamer(client, BASE, list(data.skeleton.joint_names))
        s.stream({"walker": data.clips["S35"]["35_02"]}, seconds=2.5)
        time.sleep(1.5)
        app.stop()
        time.sleep(1.0)
    finally:
        cli.terminate()
        cli.wait(10)
        client.close()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the CLI was stopped, so the file has no footer
        paths = {str(c.entity_path) for c in RrdReader(str(out)).stream()}
    assert {"/cell/walker/filtered", "/cell/walker/raw", "/cell/walker/hypotheses", "/cell/walker/envelope"} <= paths
    assert "/status/latency_p50_ms" in paths and "/status/predictions_per_s" in paths
