"""A predictor killed with SIGKILL leaves a recording that edge-recover makes valid, losing at most ~1 s."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from edge import messages
from edge.recording.recover import main as recover_main
from tests.conftest import ROOT, SHIPPED_CHECKPOINT, make_frames
from tests.zenoh_util import Streamer, open_client, wait_connected

JOINTS = ["Hip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "Spine", "Thorax", "Neck", "Head",
          "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist"]


def _config(tmp_path, port: int) -> str:
    path = tmp_path / "cell.yaml"
    path.write_text(f"""
zenoh: {{listen: ["tcp/127.0.0.1:{port}"], cell: killcell}}
source: {{kind: zenoh}}
predictor: {{checkpoint: {SHIPPED_CHECKPOINT}, hypotheses: 4, rate_hz: 2}}
recording: {{folder: {tmp_path / 'rec'}, flush_s: 1.0}}
log: {{status_line: false}}
""")
    return str(path)


def _start(tmp_path, port):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "edge.runtime.cli", "--config", _config(tmp_path, port)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    client = open_client(port)
    try:
        wait_connected(client, "hrc/killcell/alive/predictor", timeout=60)
    except TimeoutError:
        proc.kill()
        raise AssertionError(proc.stdout.read().decode()[-3000:])
    return proc, client


def _raw_messages(path):
    with open(path, "rb") as f:
        return [m.data for s, c, m in make_reader(f).iter_messages() if "/skeleton/" in c.topic]


@pytest.mark.e2e
def test_sigkill_then_recover(tmp_path, port):
    proc, client = _start(tmp_path, port)
    s = Streamer(client, "hrc/killcell", JOINTS)
    s.stream({"p1": make_frames(100)}, seconds=4.0)
    time.sleep(0.05)
    killed = time.time()
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    files = sorted((tmp_path / "rec").glob("*.mcap"))
    assert len(files) == 1
    out = tmp_path / "recovered.mcap"
    assert recover_main([str(files[0]), "-o", str(out)]) == 0
    recovered = _raw_messages(out)  # a valid file: the reader finds its summary and index
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None
    sent = [p for _, p, t in s.sent]
    kept_until = [t for _, p, t in s.sent][len(recovered) - 1] if recovered else 0.0
    assert recovered == sent[: len(recovered)]  # a prefix, byte for byte, in order
    assert killed - kept_until <= 1.1, f"lost {killed - kept_until:.2f} s"
    s.close()
    client.close()


@pytest.mark.e2e
def test_sigterm_finalises_the_recording(tmp_path, port):
    proc, client = _start(tmp_path, port)
    s = Streamer(client, "hrc/killcell", JOINTS)
    s.stream({"p1": make_frames(100)}, seconds=1.5)
    time.sleep(0.3)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(20) == 0
    files = sorted((tmp_path / "rec").glob("*.mcap"))
    with open(files[0], "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
    assert _raw_messages(files[0]) == [p for _, p, _ in s.sent]
    s.close()
    client.close()


def test_recover_keeps_complete_chunks_of_a_cut_file(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "cut.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(messages.SKELETON_FRAME, "ros2msg", messages.schema_text(messages.SKELETON_FRAME).encode())
        cid = w.register_channel("/a", "cdr", sid)
        for i in range(30):
            w.add_message(cid, i, messages.encode(messages.skeleton_frame(i, "a", ["x"], np.zeros((1, 3))),
                                                  messages.SKELETON_FRAME), i)
            if i % 10 == 9:
                w.flush()  # three complete chunks
        w.finish()
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) == 3
    third = chunks[2]
    cut = tmp_path / "cut2.mcap"
    cut.write_bytes(path.read_bytes()[: third.chunk_start_offset + third.chunk_length // 2])
    out = tmp_path / "fixed.mcap"
    assert recover_main([str(cut), "-o", str(out)]) == 0
    with open(out, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages()]
    assert times == list(range(20))  # the two complete chunks, nothing of the cut one
