"""The examples in ``examples/`` against a real ``edge-predict`` listening for a mocap system (source kind zenoh):
the publisher's frames are all accepted and the subscriber logs the predictions made from them."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from edge import messages
from tests.conftest import ROOT, SHIPPED_CHECKPOINT
from tests.zenoh_util import Collector, open_client, wait_connected

LINE = re.compile(r"subscribe_predictions: (?P<track>[\w-]+): (?P<k>\d+) x (?P<f>\d+) x (?P<j>\d+) to \+2\.00 s, "
                  r"-?\d+ ms after capture \| mean radius \+1 s (?P<r1>[\d.]+) m, \+2 s (?P<r2>[\d.]+) m "
                  r"\(joint 0\.90\)")


def _example(name: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / "examples" / name), *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_every_example_is_run_here():
    here = Path(__file__).read_text()
    examples = sorted(p.name for p in (ROOT / "examples").glob("*.py"))
    assert examples and all(f'"{name}"' in here for name in examples), examples


@pytest.mark.e2e
@pytest.mark.timeout(240)
def test_the_published_frames_become_predictions_the_subscriber_logs(tmp_path, port):
    config = tmp_path / "cell.yaml"
    config.write_text(f"""
zenoh: {{listen: ["tcp/127.0.0.1:{port}"], cell: examples}}
source: {{kind: zenoh}}
predictor: {{checkpoint: {SHIPPED_CHECKPOINT}, hypotheses: 10, rate_hz: 5}}
recording: {{folder: {tmp_path / 'rec'}}}
log: {{status_line: false}}
""")
    predictor = subprocess.Popen([sys.executable, "-m", "edge.runtime.cli", "--config", str(config)], cwd=ROOT,
                                 env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    client = open_client(port)
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        wait_connected(client, "hrc/examples/alive/predictor", timeout=90)
        status = Collector(client, "hrc/examples/predictor/status")
        subscriber = _example("subscribe_predictions.py", "--connect", endpoint, "--key",
                              "hrc/examples/prediction/*", "--seconds", "150")
        publishers = [_example("publish_skeleton.py", "--connect", endpoint, "--cell", "examples", "--track", track,
                               "--motion", motion, "--seconds", "8")
                      for track, motion in (("clip", "clip"), ("walk", "synthetic"))]
        published = [p.communicate(timeout=60)[0] for p in publishers]
        assert [p.returncode for p in publishers] == [0, 0], published
        n = len(status.samples)
        assert status.wait(n + 2, timeout=10)  # a status made after the last frame arrived
        subscriber.send_signal(signal.SIGINT)
        logged, _ = subscriber.communicate(timeout=30)
    finally:
        predictor.send_signal(signal.SIGINT)
        out, _ = predictor.communicate(timeout=60)
        client.close()
    assert predictor.returncode == 0, out.decode()[-3000:]
    assert subscriber.returncode == 0, logged[-3000:]
    assert all("960 frames sent" in text and "no predictor seen" not in text for text in published), published
    lines = [m.groupdict() for m in LINE.finditer(logged)]
    assert {line["track"] for line in lines} == {"clip", "walk"}, logged[-3000:]
    assert len(lines) >= 2 * 5 * 4  # 5 predictions a second of each person for most of 8 s
    assert {(line["k"], line["f"], line["j"]) for line in lines} == {("10", "100", "17")}
    assert all(0 < float(line["r1"]) < float(line["r2"]) < 5 for line in lines)  # metres, growing with the horizon
    last = messages.decode(status.samples[-1][1], messages.PREDICTOR_STATUS)
    total = re.search(r"(\d+) predictions \(clip \d+, walk \d+\), (\d+) dropped", logged)
    assert total and int(total[1]) == len(lines), logged[-500:]
    # the drops it counts from the sequence numbers are predictions published and not received (the predictor's
    # publishers drop rather than wait for a slow subscriber)
    assert int(total[1]) + int(total[2]) <= last.predictions_published
    faults = dict(zip(last.fault_kinds, last.fault_counts))
    assert last.frames_received == 2 * 960 and last.frames_accepted == last.frames_received, faults
    assert set(faults) <= {"outlier"}, faults  # no frame refused: stamps, names, sizes as a mocap system's
