"""The Zenoh network under a running cell fails and returns: edge-predict recovers by itself and says so.

A cell in client mode to a Zenoh router (a process of its own): the router is SIGKILLed while a person streams
through it, and started again on the same port 5 s later. Zenoh's client reconnects (every ``zenoh.reconnect_s``)
and declares the cell's subscriber, publishers, queryables and liveliness token to the new router; the
predictions reach a subscriber (a client of the router too) soon after, the recording keeps every frame accepted,
and while the router is gone the status line says ``zenoh: disconnected since <time>``, the log once that it was
lost and once that it returned, with the outage's length, and the health reply counts it.

A cell in peer mode whose mocap publisher (``edge-replay``, a process of its own) is SIGKILLed and started again
5 s later, connecting to the cell or listening for the cell to connect: the person's predictions resume and
the log says which peer left and joined.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from bench.soak import ROUTER  # a Zenoh router process: prints 'router up' once it listens
from edge import messages
from edge.io.zenoh_session import layered_config
from tests.conftest import ROOT, SAMPLE, SHIPPED_CHECKPOINT
from tests.test_faults_box import EdgePredict, _read_to_the_end
from tests.zenoh_util import Collector, Streamer, free_port, wait_connected

pytestmark = pytest.mark.e2e

OUTAGE_S = 5.0  # the router (or the mocap publisher) is gone this long
RETURN_S = 2.0  # predictions reach the subscriber within this of the router's return
RECONNECT_S = 0.5  # every session's retry period (the cell's default)


class Router:
    """A Zenoh router in a process of its own, on ``endpoint``: ``started`` when the process was started, ``up``
    when it said it listens (it does somewhere between the two)."""

    def __init__(self, endpoint: str):
        self.started = time.time()
        self.proc = subprocess.Popen([sys.executable, "-c", ROUTER, endpoint], cwd=ROOT, stdout=subprocess.PIPE,
                                     text=True)
        assert self.proc.stdout.readline().strip() == "router up", self.proc.poll()
        self.up = time.time()

    def kill(self) -> float:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()
        return time.time()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _client(endpoint: str) -> zenoh.Session:
    """A client of the router at ``endpoint`` that tries it again as often as the cell does."""
    return zenoh.open(layered_config(mode="client", connect=[endpoint], listen=[], multicast_scouting=False,
                                     shared_memory=False, reconnect_s=RECONNECT_S))


def _until(condition, timeout: float, what: str):
    end = time.time() + timeout
    while time.time() < end:
        if found := condition():
            return found
        time.sleep(0.02)
    raise AssertionError(what)


def _stamp(payload: bytes) -> float:
    """The capture time of the newest frame a prediction was made from."""
    header = messages.decode(payload, messages.PREDICTION).header
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _health(session: zenoh.Session, base: str) -> dict | None:
    replies = [r.ok for r in session.get(f"{base}/predictor/health", timeout=3) if r.ok]
    return json.loads(replies[0].payload.to_string()) if replies else None


def _cell(tmp: Path, zenoh_yaml: str, cell: str) -> Path:
    path = tmp / "cell.yaml"
    path.write_text(f"""
zenoh: {{{zenoh_yaml}, cell: {cell}}}
source: {{kind: zenoh}}
predictor: {{checkpoint: "{SHIPPED_CHECKPOINT}", hypotheses: 16, backend: torch, rate_hz: 5, seed: 0}}
recording: {{folder: "{tmp / 'rec'}", flush_s: 0.25}}
log: {{status_line: true, status_period_s: 0.5}}
""")
    return path


def test_a_lost_connection_is_tried_again_every_reconnect_s(tmp_path):
    """The cell's Zenoh session retries a lost router every ``zenoh.reconnect_s`` (0.5 s unless set), not
    Zenoh's own backoff to 4 s; with a Zenoh file the file's retry holds unless the YAML sets the key."""
    from edge.config import load_config
    from edge.io.zenoh_session import zenoh_config
    from edge.typedconfig import ConfigError

    def retry(zenoh_yaml: str) -> dict:
        path = tmp_path / "cell.yaml"
        path.write_text(f"zenoh: {{{zenoh_yaml}}}\nsource: {{kind: zenoh}}\n"
                        f"predictor: {{checkpoint: \"{SHIPPED_CHECKPOINT}\"}}\n")
        return json.loads(zenoh_config(load_config(path)).get_json("connect/retry"))

    assert retry("mode: client") == {"period_init_ms": 500, "period_max_ms": 500, "period_increase_factor": 1.0}
    assert retry("reconnect_s: 2")["period_max_ms"] == 2000
    (tmp_path / "z.json5").write_text("{connect: {retry: {period_init_ms: 250, period_max_ms: 8000}}}")
    from_file = retry("config_file: z.json5")
    assert (from_file["period_init_ms"], from_file["period_max_ms"]) == (250, 8000)
    assert retry("config_file: z.json5, reconnect_s: 1")["period_max_ms"] == 1000
    with pytest.raises(ConfigError, match=r"cell.yaml: key 'zenoh.reconnect_s': must be in"):
        retry("reconnect_s: 0")


# -- the router restarts --------------------------------------------------------------------------------------------

BASE = "hrc/routercell"


@pytest.fixture(scope="module")
def router_restart(tmp_path_factory):
    """One person at 120 Hz through the router; the router SIGKILLed once the predictions flow, started again
    ``OUTAGE_S`` later; the streaming goes on until 4 s after its return."""
    from trainer.data.dataset import load_dataset

    tmp = tmp_path_factory.mktemp("router")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Router(endpoint)
    edge = EdgePredict(_cell(tmp, f'mode: client, connect: ["{endpoint}"], listen: []', "routercell"))
    robot, mocap, done, events = _client(endpoint), _client(endpoint), threading.Event(), {}
    streaming = None
    try:
        edge.wait_for("running: SIGHUP loads")
        wait_connected(robot, f"{BASE}/alive/predictor", timeout=30)
        preds = Collector(robot, f"{BASE}/prediction/*")
        alive = []
        tokens = robot.liveliness().declare_subscriber(f"{BASE}/alive/predictor",
                                                       lambda s: alive.append((time.time(), s.kind)))
        data = load_dataset(SAMPLE)
        streamer = Streamer(mocap, BASE, list(data.skeleton.joint_names))
        streaming = threading.Thread(target=streamer.stream, args=({"p1": data.clips["S35"]["35_02"]}, 60.0),
                                     kwargs={"until": done.is_set})
        streaming.start()
        assert preds.wait(5, 30), edge.text[-3000:]
        events["killed"] = router.kill()
        edge.wait_for(r"zenoh: disconnected since", timeout=10)
        events["disconnected_line"] = time.time()
        time.sleep(max(events["killed"] + OUTAGE_S - time.time(), 0.0))
        router = Router(endpoint)
        events["back"], events["started"] = router.up, router.started
        _until(lambda: any(t > router.up for *_, t in preds.samples), 10.0, "no prediction after the return")
        wait_connected(robot, f"{BASE}/alive/predictor", timeout=10)
        events["health"] = _until(lambda: _health(robot, BASE), 10.0, "no health reply after the return")
        time.sleep(max(router.up + 4.0 - time.time(), 0.0))
        done.set()
        streaming.join()
        time.sleep(1.0)  # the last frames through the ingest
        events["end"] = _health(robot, BASE)
        tokens.undeclare()
        edge.stop(signal.SIGINT)
    finally:
        done.set()
        if streaming is not None:
            streaming.join()
        edge.close()
        router.close()
    yield {"preds": preds.samples, "sent": streamer.sent, "alive": alive, "text": edge.text, "events": events,
           "files": sorted((tmp / "rec").glob("*.mcap"))}
    preds.close()
    streamer.close()
    robot.close()
    mocap.close()


def test_predictions_reach_the_subscriber_soon_after_the_router_returns(router_restart):
    """The first prediction after the router's return, and the first made of a frame sent after it (the track
    starts again: its window fills in half a second), within ``RETURN_S`` of the return."""
    back = router_restart["events"]["back"]
    after = [(t, _stamp(payload)) for key, payload, _, t in router_restart["preds"] if t > back]
    assert after and after[0][0] - back <= RETURN_S, (round(after[0][0] - back, 2) if after else None)
    fresh = [t for t, stamp in after if stamp > back]
    assert fresh and fresh[0] - back <= RETURN_S + 0.5, [round(t - back, 2) for t in fresh[:3]]
    started = router_restart["events"]["started"]
    print(f"router up -> first prediction {after[0][0] - back:.2f} s, of a fresh frame {fresh[0] - back:.2f} s "
          f"(from the router's start {after[0][0] - started:.2f} s, {fresh[0] - started:.2f} s)")
    killed = router_restart["events"]["killed"]
    assert all(not killed + 0.5 < t < back for *_, t in router_restart["preds"])  # none through a dead router


def test_the_health_queryable_and_the_liveliness_token_return(router_restart):
    """The health reply says connected again after one outage of about ``OUTAGE_S``; the subscriber (which lost
    the router too) sees the predictor's liveliness token again: declared anew to the new router."""
    events = router_restart["events"]
    link = events["health"]["zenoh"]
    assert link["state"] == "connected" and link["mode"] == "client" and link["routers"] == 1, link
    assert link["outages"] == 1 and OUTAGE_S - 0.5 < link["last_outage_s"] < OUTAGE_S + 5.0, link
    assert events["back"] - 0.5 <= link["since"] <= events["back"] + RETURN_S, (link["since"], events["back"])
    again = [t for t, kind in router_restart["alive"] if t > events["killed"] and kind == zenoh.SampleKind.PUT]
    assert again and again[0] - events["back"] <= RETURN_S, [round(t - events["back"], 2) for t in again]


def test_the_status_line_says_disconnected_while_the_router_is_gone(router_restart):
    text, killed = router_restart["text"], router_restart["events"]["killed"]
    lines = re.findall(r"zenoh: disconnected since (\d\d:\d\d:\d\d) \((\d+) s\)", text)
    assert lines, text[-3000:]
    first = time.strftime("%H:%M:%S", time.localtime(killed))
    assert lines[0][0] in {first, time.strftime("%H:%M:%S", time.localtime(killed + 1))}, (lines[0], first)
    assert max(int(s) for _, s in lines) >= OUTAGE_S - 2, lines
    status = [line for line in text.splitlines() if " | faults " in line]
    back = [line for line in status if "zenoh: disconnected" not in line]
    assert back and status[-1] is back[-1], status[-3:]  # the last lines: connected again


def test_the_loss_and_the_return_are_logged_once_each(router_restart):
    text = router_restart["text"]
    lost = re.findall(r"zenoh: disconnected: router [0-9a-f]+ at tcp/127\.0\.0\.1:\d+ left \(no router left", text)
    again = re.findall(r"zenoh: connected again to router [0-9a-f]+ at tcp/127\.0\.0\.1:\d+ after ([\d.]+) s "
                       r"disconnected", text)
    assert len(lost) == 1 and len(again) == 1, text[-3000:]
    assert OUTAGE_S - 0.5 < float(again[0]) < OUTAGE_S + 5.0, again


def test_the_recording_keeps_every_frame_accepted(router_restart):
    """Every frame the cell accepted (those sent while the router was gone reached no one) is recorded, from
    before the outage and after it."""
    end, events = router_restart["events"]["end"], router_restart["events"]
    times = [m.log_time * 1e-9 for path in router_restart["files"] for _, channel, m in _read_to_the_end(path)
             if channel.topic == f"/{BASE}/skeleton/p1"]
    assert len(times) == end["frames_accepted"] == end["frames_received"], (len(times), end["frames_accepted"])
    assert any(t < events["killed"] for t in times) and any(t > events["back"] for t in times)
    assert len(times) < len(router_restart["sent"])  # the outage's frames were not delivered
    assert "internal" not in end["faults"], end["faults"]


# -- the mocap publisher restarts -----------------------------------------------------------------------------------

PEER_BASE = "hrc/peercell"


class Mocap:
    """``edge-replay`` of the demo clip in a process of its own, connecting to ``connect`` or, with
    ``zenoh_config``, as that file says."""

    def __init__(self, connect: str | None = None, zenoh_config: Path | None = None):
        args = ["--connect", connect] if connect else ["--zenoh-config", str(zenoh_config)]
        self.proc = subprocess.Popen([sys.executable, "-m", "edge.recording.replay", "shipped:demo-clips", "--loop",
                                      "--cell", "peercell", *args], cwd=ROOT, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)

    def kill(self) -> float:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()
        return time.time()

    def close(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self.proc.kill()
        self.proc.wait()


@pytest.mark.parametrize("topology", ["mocap connects", "cell connects"])
def test_a_mocap_publisher_restarted_gets_its_predictions_back(tmp_path, topology):
    """The person's predictions resume after the publisher's restart; edge-predict runs on (no internal fault)
    and its log says which peer left and which joined, and that the track went and came back."""
    port, mocap_port = free_port(), free_port()
    if topology == "mocap connects":
        cell_yaml, mocap_args = f'listen: ["tcp/127.0.0.1:{port}"]', {"connect": f"tcp/127.0.0.1:{port}"}
    else:  # the mocap listens, the cell connects to it (and listens for the robot)
        (tmp_path / "mocap.json5").write_text(
            f'{{mode: "peer", listen: {{endpoints: ["tcp/127.0.0.1:{mocap_port}"]}}, connect: {{endpoints: []}}, '
            'scouting: {multicast: {enabled: false}}, transport: {shared_memory: {enabled: false}}}')
        cell_yaml = f'listen: ["tcp/127.0.0.1:{port}"], connect: ["tcp/127.0.0.1:{mocap_port}"]'
        mocap_args = {"zenoh_config": tmp_path / "mocap.json5"}
    mocap = Mocap(**mocap_args)
    edge = EdgePredict(_cell(tmp_path, cell_yaml, "peercell"))
    robot = zenoh.open(layered_config(mode="peer", connect=[f"tcp/127.0.0.1:{port}"], listen=[],
                                      multicast_scouting=False, shared_memory=False))
    try:
        edge.wait_for("running: SIGHUP loads")
        wait_connected(robot, f"{PEER_BASE}/alive/predictor", timeout=30)
        preds = Collector(robot, f"{PEER_BASE}/prediction/person1")
        assert preds.wait(5, 30), edge.text[-3000:]
        killed = mocap.kill()
        time.sleep(OUTAGE_S)
        mocap = Mocap(**mocap_args)
        restarted = time.time()
        _until(lambda: any(t > restarted for *_, t in preds.samples), 20.0, "no prediction after the restart")
        health = _health(robot, PEER_BASE)
        edge.stop(signal.SIGINT)
    finally:
        mocap.close()
        edge.close()
    preds.close()
    robot.close()
    assert not any(killed + 1.0 < t < restarted for *_, t in preds.samples)
    assert health["zenoh"]["state"] == "connected" and health["zenoh"]["mode"] == "peer", health["zenoh"]
    assert "internal" not in health["faults"], health["faults"]
    text = edge.text
    left = re.search(r"zenoh: peer ([0-9a-f]+) at tcp/127\.0\.0\.1:\d+ left \(1 connected", text)
    assert left, text[-3000:]
    assert re.search(rf"zenoh: peer (?!{left.group(1)})[0-9a-f]+ at tcp/127\.0\.0\.1:\d+ joined",
                     text[left.end():]), text[-3000:]
    assert re.search(r"track person1 (expired|reset after a [\d.]+ s gap)", text), text[-3000:]
