"""The locked-down Zenoh example in configs/zenoh-secure/ really locks the cell down.

Real Zenoh sessions on 127.0.0.1 (multicast scouting off, free ports picked at test time) load
the shipped JSON5 files with ``zenoh.Config.from_file`` exactly as edge-predict does; the test
only rewrites the endpoints and the file paths (certificates generated into a temporary folder by
the shipped make-certs.sh, the shipped example user dictionary). A "predictor" session plays the
app: it subscribes to ``hrc/cell1/skeleton/*``, declares ``hrc/cell1/predictor/health`` and the
liveliness token ``hrc/cell1/alive/predictor``, and publishes predictions and status.

Every negative check is paired with a positive control on the same sessions (the authorised path
must deliver), so a broken setup where nothing at all gets through fails the test.

Without openssl the TLS-specific test is skipped and the rest runs over plain TCP with the same
authentication and access-control sections.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
import time
import uuid
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")

pytestmark = [pytest.mark.e2e,
              pytest.mark.timeout(60)]  # the whole module takes ~4 s; a hang must not stall the suite

ROOT = Path(__file__).resolve().parents[1]
SECURE = ROOT / "configs" / "zenoh-secure"
CELL = "cell1"
DELIVERY_TIMEOUT_S = 5.0  # generous bound for an authorised message to arrive on loopback
GRACE_S = 0.5  # after the positive control arrived, how long a forbidden message may still lag


# -- helpers ------------------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def unique(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


class Inbox:
    """Thread-safe record of (key, payload) seen by a Zenoh callback."""

    def __init__(self) -> None:
        self._items: list[tuple[str, str]] = []
        self._cond = threading.Condition()

    def __call__(self, sample) -> None:
        with self._cond:
            self._items.append((str(sample.key_expr), sample.payload.to_string()))
            self._cond.notify_all()

    def items(self) -> list[tuple[str, str]]:
        with self._cond:
            return list(self._items)

    def keys(self) -> set[str]:
        return {k for k, _ in self.items()}

    def wait_for(self, key: str, timeout: float = DELIVERY_TIMEOUT_S) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not any(k == key for k, _ in self._items):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True


def keep_putting_until(put, inbox: Inbox, key: str, timeout: float = DELIVERY_TIMEOUT_S) -> bool:
    """Repeat ``put()`` until ``key`` shows up in ``inbox``: declarations propagate asynchronously,
    so the first put after declaring a subscriber may legitimately precede the route."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        put()
        if inbox.wait_for(key, timeout=0.2):
            return True
    return False


class Net:
    """Endpoints and file locations for this test run (TLS when openssl is available)."""

    def __init__(self, port: int, certs: Path | None):
        self.port, self.certs = port, certs
        self.proto = "tls" if certs else "tcp"
        self.endpoint = f"{self.proto}/127.0.0.1:{port}"

    def _link(self, cfg) -> None:
        cfg.insert_json5("transport/link/protocols", json.dumps([self.proto]))
        if not self.certs:
            cfg.insert_json5("transport/link/tls", "{}")

    def _relocate(self, cfg, key: str) -> None:
        """Point a file path of the shipped config at this run's files, keeping unset ones unset:
        certificates at the generated folder, anything else at the repository root (the shipped
        paths are relative to the working directory, which the test does not rely on)."""
        value = json.loads(cfg.get_json(key))
        if value is None:
            return
        path = self.certs / Path(value).name if key.startswith("transport/link/tls/") else ROOT / value
        cfg.insert_json5(key, json.dumps(str(path)))

    def predictor_config(self):
        cfg = zenoh.Config.from_file(str(SECURE / "predictor.json5"))
        cfg.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        self._relocate(cfg, "transport/auth/usrpwd/dictionary_file")
        self._link(cfg)
        if self.certs:
            self._relocate(cfg, "transport/link/tls/listen_certificate")
            self._relocate(cfg, "transport/link/tls/listen_private_key")
        return cfg

    def client_config(self, name: str, *, usrpwd: dict | None = None, mode: str | None = None, trust_ca: bool = True):
        cfg = zenoh.Config.from_file(str(SECURE / f"{name}.json5"))
        cfg.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        self._link(cfg)
        if self.certs:
            self._relocate(cfg, "transport/link/tls/root_ca_certificate")
            if not trust_ca:
                cfg.insert_json5("transport/link/tls/root_ca_certificate", "null")
        if usrpwd is not None:
            cfg.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
        if mode is not None:
            cfg.insert_json5("mode", json.dumps(mode))
        return cfg


class Predictor:
    """Stands in for edge-predict: the same declarations the app makes, on the shipped config."""

    def __init__(self, net: Net):
        self.session = zenoh.open(net.predictor_config())
        self.skeletons = Inbox()
        self.outputs = Inbox()  # local view of prediction/status keys: shows what remote nodes injected
        self._decl = [
            self.session.declare_subscriber(f"hrc/{CELL}/skeleton/*", self.skeletons),
            self.session.declare_subscriber(f"hrc/{CELL}/prediction/*", self.outputs),
            self.session.declare_queryable(f"hrc/{CELL}/predictor/health", self._health),
            self.session.liveliness().declare_token(f"hrc/{CELL}/alive/predictor"),
        ]

    @staticmethod
    def _health(query) -> None:
        query.reply(f"hrc/{CELL}/predictor/health", json.dumps({"state": "ok"}))

    def close(self) -> None:
        for d in self._decl:
            d.undeclare()
        self.session.close()


# -- fixtures -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path | None:
    if shutil.which("openssl") is None:
        return None
    out = tmp_path_factory.mktemp("zenoh-certs")
    subprocess.run(["sh", str(SECURE / "make-certs.sh"), str(out), "127.0.0.1", "localhost"],
                   check=True, capture_output=True, timeout=30)
    return out


@pytest.fixture(scope="module")
def net(certs) -> Net:
    return Net(free_port(), certs)


@pytest.fixture(scope="module")
def predictor(net):
    p = Predictor(net)
    yield p
    p.close()


@pytest.fixture
def open_client(net, predictor):
    """Opens client sessions from the shipped configs; closes them all after the test."""
    sessions = []

    def _open(name: str, **kw):
        s = zenoh.open(net.client_config(name, **kw))
        sessions.append(s)
        return s

    yield _open
    for s in reversed(sessions):
        s.close()


# -- (a) no valid credentials, no session -------------------------------------------------------------
@pytest.mark.parametrize("usrpwd", [
    pytest.param({}, id="no-credentials"),
    pytest.param({"user": "mocap", "password": "wrong"}, id="wrong-password"),
    pytest.param({"user": "intruder", "password": "EXAMPLE-mocap-password-CHANGE-ME"}, id="unknown-user"),
])
def test_client_without_valid_credentials_cannot_open(net, predictor, open_client, usrpwd):
    with pytest.raises(zenoh.ZError):
        open_client("mocap", usrpwd=usrpwd)
    # positive control: the genuine mocap configuration connects to the same predictor
    mocap = open_client("mocap")
    assert mocap.info.routers_zid() == [predictor.session.info.zid()]


def test_peer_without_credentials_never_delivers(net, predictor, open_client):
    """A peer-mode session is allowed to open while its connection is being refused (it keeps
    retrying in the background); whatever it puts must never reach the predictor."""
    intruder_key = f"hrc/{CELL}/skeleton/{unique('intruder')}"
    try:
        intruder = open_client("mocap", usrpwd={}, mode="peer")
    except zenoh.ZError:
        intruder = None  # refusing to open at all is just as good
    if intruder is not None:
        assert intruder.info.peers_zid() == [] and intruder.info.routers_zid() == []
        for _ in range(3):
            intruder.put(intruder_key, b"forged frame")

    mocap = open_client("mocap")
    mocap_key = f"hrc/{CELL}/skeleton/{unique('mocap')}"
    assert keep_putting_until(lambda: mocap.put(mocap_key, b"frame"), predictor.skeletons, mocap_key)
    time.sleep(GRACE_S)
    assert intruder_key not in predictor.skeletons.keys()


def test_client_must_trust_the_predictor_certificate(net, predictor, open_client):
    if net.certs is None:
        pytest.skip("openssl not available: TLS not exercised")
    # valid credentials, but the client does not trust the cell CA: TLS handshake fails
    with pytest.raises(zenoh.ZError):
        open_client("mocap", trust_ca=False)
    assert open_client("mocap").info.routers_zid() == [predictor.session.info.zid()]


# -- (b) only the mocap identity may put skeleton frames ----------------------------------------------
def test_only_mocap_identity_can_put_skeletons(predictor, open_client):
    robot = open_client("robot")  # valid credentials, not the mocap identity
    mocap = open_client("mocap")
    robot_key = f"hrc/{CELL}/skeleton/{unique('robot')}"
    robot_pub_key = f"hrc/{CELL}/skeleton/{unique('robot-pub')}"
    mocap_key = f"hrc/{CELL}/skeleton/{unique('mocap')}"

    robot_pub = robot.declare_publisher(robot_pub_key)
    mocap_pub = mocap.declare_publisher(mocap_key)  # how a mocap bridge publishes: a declared publisher
    for _ in range(3):
        robot.put(robot_key, b"forged frame")
        robot_pub.put(b"forged frame")

    assert keep_putting_until(lambda: mocap_pub.put(b"frame"), predictor.skeletons, mocap_key)
    time.sleep(GRACE_S)
    got = predictor.skeletons.keys()
    assert robot_key not in got and robot_pub_key not in got
    # the predictor's subscription is hidden from the robot, visible to the mocap publisher
    assert mocap_pub.matching_status.matching
    assert not robot_pub.matching_status.matching
    robot_pub.undeclare()
    mocap_pub.undeclare()


# -- (c) a consumer can read the predictor's outputs --------------------------------------------------
def test_consumer_can_subscribe_to_predictions_status_health_and_liveliness(predictor, open_client):
    robot = open_client("robot")
    mocap = open_client("mocap")
    robot_inbox, mocap_inbox = Inbox(), Inbox()
    subs = [robot.declare_subscriber(f"hrc/{CELL}/prediction/*", robot_inbox),
            robot.declare_subscriber(f"hrc/{CELL}/predictor/status", robot_inbox),
            mocap.declare_subscriber(f"hrc/{CELL}/prediction/*", mocap_inbox)]  # mocap is no consumer

    pred_key = f"hrc/{CELL}/prediction/{unique('track')}"
    status_key = f"hrc/{CELL}/predictor/status"
    assert keep_putting_until(lambda: predictor.session.put(pred_key, b"prediction"), robot_inbox, pred_key)
    assert keep_putting_until(lambda: predictor.session.put(status_key, b"status"), robot_inbox, status_key)

    replies = list(robot.get(f"hrc/{CELL}/predictor/health", timeout=DELIVERY_TIMEOUT_S))
    assert [json.loads(r.ok.payload.to_string()) for r in replies if r.ok] == [{"state": "ok"}]
    alive = [str(r.ok.key_expr) for r in robot.liveliness().get(f"hrc/{CELL}/alive/**", timeout=DELIVERY_TIMEOUT_S)
             if r.ok]
    assert alive == [f"hrc/{CELL}/alive/predictor"]

    # least privilege: the mocap identity reads nothing
    time.sleep(GRACE_S)
    assert mocap_inbox.items() == []
    assert [r for r in mocap.get(f"hrc/{CELL}/predictor/health", timeout=1.0) if r.ok] == []
    for s in subs:
        s.undeclare()


# -- consumers cannot impersonate the predictor ------------------------------------------------------
def test_consumer_cannot_impersonate_the_predictor(predictor, open_client):
    rogue = open_client("robot")  # a compromised consumer
    robot = open_client("robot")  # an honest consumer of the same cell
    inbox = Inbox()
    subs = [robot.declare_subscriber(f"hrc/{CELL}/prediction/*", inbox),
            robot.declare_subscriber(f"hrc/{CELL}/predictor/status", inbox)]

    spoof_key = f"hrc/{CELL}/prediction/{unique('spoof')}"
    decl = [rogue.declare_queryable("hrc/cell2/predictor/health", lambda q: q.reply(q.key_expr, b"fake ok")),
            rogue.liveliness().declare_token("hrc/cell2/alive/predictor")]
    for _ in range(3):
        rogue.put(spoof_key, b"fake prediction")
        rogue.put(f"hrc/{CELL}/predictor/status", b"fake status")

    real_key = f"hrc/{CELL}/prediction/{unique('track')}"
    assert keep_putting_until(lambda: predictor.session.put(real_key, b"prediction"), inbox, real_key)
    time.sleep(GRACE_S)
    assert spoof_key not in inbox.keys() and spoof_key not in predictor.outputs.keys()
    assert all(payload != "fake status" for _, payload in inbox.items())

    # the rogue queryable and token never reach anyone; the real ones still do (positive control)
    assert [r for r in robot.get("hrc/cell2/predictor/health", timeout=1.0) if r.ok] == []
    assert [r for r in robot.liveliness().get("hrc/cell2/alive/**", timeout=1.0) if r.ok] == []
    assert [str(r.ok.key_expr) for r in robot.liveliness().get(f"hrc/{CELL}/alive/**", timeout=2.0) if r.ok] \
        == [f"hrc/{CELL}/alive/predictor"]
    assert [str(r.ok.key_expr) for r in predictor.session.liveliness().get("hrc/*/alive/**", timeout=1.0) if r.ok] \
        == [f"hrc/{CELL}/alive/predictor"]
    for d in decl + subs:
        d.undeclare()


# -- the real edge-predict behind the locked-down configuration ---------------------------------------
def test_edge_predict_serves_the_robot_and_ignores_forged_frames(certs):
    """EdgeApp on a session opened from predictor.json5: mocap's frames become predictions that the robot
    receives; frames the robot forges never reach the pipeline."""
    from edge.runtime.app import EdgeApp
    from edge.config import CellConfig
    from edge.typedconfig import from_dict
    from tests.conftest import SHIPPED_CHECKPOINT, make_frames
    from tests.zenoh_util import Collector, Streamer

    app_net = Net(free_port(), certs)
    session = zenoh.open(app_net.predictor_config())
    cfg = from_dict(CellConfig, {"zenoh": {"cell": CELL}, "source": {"kind": "zenoh"},
                                 "predictor": {"checkpoint": str(SHIPPED_CHECKPOINT), "hypotheses": 4, "rate_hz": 5},
                                 "recording": {"enabled": False}, "log": {"status_line": False}}, "test")
    app = EdgeApp(cfg, session=session).start()
    mocap = zenoh.open(app_net.client_config("mocap"))
    robot = zenoh.open(app_net.client_config("robot"))
    try:
        preds = Collector(robot, f"hrc/{CELL}/prediction/*")
        joints = list(app.model_joints)
        forger = Streamer(robot, f"hrc/{CELL}", joints)
        s = Streamer(mocap, f"hrc/{CELL}", joints)
        s.stream({"person1": make_frames(100)}, seconds=2.0,
                 between=lambda i: forger.put("forged", forger.frame("forged", time.time(), make_frames(1)[0])))
        assert preds.wait(1, timeout=DELIVERY_TIMEOUT_S)
        assert {k for k, *_ in preds.samples} == {f"hrc/{CELL}/prediction/person1"}
        assert "forged" not in app.tracks.tracks
        deadline = time.monotonic() + DELIVERY_TIMEOUT_S
        while app.status.snapshot()["frames_received"] < len(s.sent) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(GRACE_S)
        assert app.status.snapshot()["frames_received"] == len(s.sent)  # only mocap's frames arrived
        preds.close()
        # a hot swap is the operator's to ask for: the robot's query never reaches the queryable
        assert [r for r in robot.get(f"hrc/{CELL}/predictor/model", timeout=2.0) if r.ok] == []
        with zenoh.open(app_net.client_config("operator")) as operator:
            replies = [json.loads(r.ok.payload.to_string())
                       for r in operator.get(f"hrc/{CELL}/predictor/model", timeout=30.0) if r.ok]
        assert [r["result"] for r in replies] == ["refused"] and "already serving" in replies[0]["why"]
        assert app.models.swaps == 0 and len(app.models.history) == 1  # the robot's query was never seen
    finally:
        app.stop()
        mocap.close()
        robot.close()
        session.close()


# -- ROS 2 native mode behind the locked-down configuration -------------------------------------------
def test_ros2_native_mode_serves_the_robot_and_keeps_the_graph_the_predictor_s(certs):
    """EdgeApp in ROS 2 mode on a session opened from predictor.json5: mocap's SkeletonFrame topic becomes
    predictions on the ROS 2 topic that the robot receives, with the predictor's node in its graph; the robot's
    forged frames, forged predictions and forged graph tokens reach no one, and mocap reads nothing."""
    import random

    from edge import messages
    from edge.config import CellConfig
    from edge.io.ros2_keys import topic_key
    from edge.runtime.app import EdgeApp
    from edge.typedconfig import from_dict
    from tests.conftest import SHIPPED_CHECKPOINT, make_frames
    from tests.zenoh_util import Collector, Streamer

    domain = random.randint(1, 100)
    app_net = Net(free_port(), certs)
    session = zenoh.open(app_net.predictor_config())
    cfg = from_dict(CellConfig, {"zenoh": {"cell": CELL}, "source": {"kind": "zenoh"},
                                 "predictor": {"checkpoint": str(SHIPPED_CHECKPOINT), "hypotheses": 4, "rate_hz": 5,
                                               "backend": "torch", "process": False},
                                 "recording": {"enabled": False}, "log": {"status_line": False},
                                 "ros2": {"enabled": True, "domain_id": domain, "per_track_keys": False}}, "test")
    cfg.ros2.fill(cfg.zenoh)
    skeletons = topic_key(domain, cfg.ros2.skeletons_topic, messages.SKELETON_FRAME)
    predictions = topic_key(domain, cfg.ros2.predictions_topic, messages.PREDICTION)
    status = topic_key(domain, cfg.ros2.status_topic, messages.PREDICTOR_STATUS)
    app = EdgeApp(cfg, session=session).start()
    clients = [zenoh.open(app_net.client_config(name)) for name in ("mocap", "robot", "robot", "mocap")]
    mocap, robot, rogue, mocap_reader = clients
    graph = f"@ros2_lv/{domain}/**"
    try:
        preds, status_in = Collector(robot, predictions), Collector(robot, status)
        mocap_preds = Collector(mocap_reader, predictions)  # mocap is no consumer
        rogue_token = rogue.liveliness().declare_token(
            f"@ros2_lv/{domain}/{rogue.info.zid()}/0/1/MP/%/%/transfusion_edge/%hrc%{CELL}%predictions/"
            f"transfusion_msgs::msg::dds_::Prediction_/{predictions.rsplit('/', 1)[1]}/::,10:,:,:,,")
        joints = list(app.model_joints)
        forger = Streamer(rogue, "unused", joints, key=skeletons)
        s = Streamer(mocap, "unused", joints, key=skeletons)

        def forge(i):
            forger.put("forged", forger.frame("forged", time.time(), make_frames(1)[0]))
            rogue.put(predictions, b"fake prediction")

        s.stream({"person1": make_frames(100)}, seconds=4.0, between=forge,
                 until=lambda: len(preds.samples) >= 2 and status_in.samples)
        assert preds.samples and status_in.samples, "no ROS 2 prediction or status reached the robot"
        time.sleep(GRACE_S)
        assert b"fake prediction" not in {p for _, p, _, _ in preds.samples}
        assert {messages.decode(p, messages.PREDICTION).track_id for _, p, _, _ in preds.samples} == {"person1"}
        assert "forged" not in app.tracks.tracks and mocap_preds.samples == []
        assert app.status.snapshot()["frames_received"] == len(s.sent)  # only mocap's frames arrived
        tokens = [str(r.ok.key_expr) for r in robot.liveliness().get(graph, timeout=2.0) if r.ok]
        zid = str(session.info.zid())
        assert len(tokens) == 4 and all(t.split("/")[2] == zid for t in tokens)  # the node, its 3 endpoints
        assert [r for r in mocap.liveliness().get(graph, timeout=1.0) if r.ok] == []
        rogue_token.undeclare()
        for c in (preds, status_in, mocap_preds):
            c.close()
        forger.close()
        s.close()
    finally:
        app.stop()
        for c in clients:
            c.close()
        session.close()
