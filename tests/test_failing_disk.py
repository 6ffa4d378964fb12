"""Start-up problems are one-line configuration errors (exit 2); a failing disk is loud and ends well.

``edge-predict`` runs as a user runs it (a subprocess with a cell YAML). The full disk is a real 6 MB
tmpfs mounted for the test (skipped where mounting is not permitted); the read-only one is the same
tmpfs remounted read-only.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from edge.config import RecordingSection
from edge.recording.recorder import Record, Recorder
from tests.conftest import ROOT, SHIPPED_CHECKPOINT, make_frames
from tests.zenoh_util import Streamer, open_client, wait_connected

JOINTS = ["Hip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "Spine", "Thorax", "Neck", "Head",
          "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist"]


def _config(tmp_path: Path, listen: str, folder: Path | str, hypotheses: int = 4) -> Path:
    path = tmp_path / "cell.yaml"
    path.write_text(f"""
zenoh: {{listen: ["{listen}"], cell: diskcell}}
source: {{kind: zenoh}}
predictor: {{checkpoint: {SHIPPED_CHECKPOINT}, hypotheses: {hypotheses}, rate_hz: 5}}
recording: {{folder: "{folder}", flush_s: 0.25, prediction_every: 1, full_predictions: true}}
log: {{status_line: false}}
""")
    return path


def _run(config: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "edge.runtime.cli", "--config", str(config), "--duration", "30"], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def _assert_config_error(proc: subprocess.CompletedProcess, config: Path, key: str) -> str:
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out[-3000:]
    assert "Traceback" not in out, out[-3000:]
    errors = [line for line in out.splitlines() if " ERROR " in line]
    assert len(errors) == 1 and str(config) in errors[0] and f"key '{key}'" in errors[0], out[-3000:]
    return errors[0]


@pytest.fixture
def tmpfs(tmp_path):
    """A 6 MB tmpfs, or a skip where this machine does not let the tests mount one."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if mount.returncode:
        said = (mount.stderr.strip().splitlines() or [f"mount exited {mount.returncode}"])[0]
        pytest.skip(f"needs to mount a 6 MB tmpfs (root, or CAP_SYS_ADMIN in a container), refused here ({said}): "
                    "the full and read-only disk tests need one")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


@pytest.mark.e2e
def test_a_listen_port_in_use_is_a_config_error(tmp_path, port):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", port))
        busy.listen()
        config = _config(tmp_path, f"tcp/127.0.0.1:{port}", tmp_path / "rec")
        _assert_config_error(_run(config), config, "zenoh.listen")
    assert not list((tmp_path / "rec").glob("*.mcap"))  # nothing half-started is left behind


@pytest.mark.e2e
def test_an_unresolvable_endpoint_is_a_config_error(tmp_path):
    config = _config(tmp_path, "tcp/no-such-host.invalid:7447", tmp_path / "rec")
    _assert_config_error(_run(config), config, "zenoh.listen")


@pytest.mark.e2e
def test_a_recording_folder_that_cannot_be_created_is_a_config_error(tmp_path, port):
    (tmp_path / "in-the-way").write_text("a file where the folder should be")
    config = _config(tmp_path, f"tcp/127.0.0.1:{port}", tmp_path / "in-the-way" / "rec")
    line = _assert_config_error(_run(config), config, "recording.folder")
    assert "in-the-way" in line


@pytest.mark.e2e
def test_a_read_only_recording_folder_is_a_config_error(tmp_path, tmpfs, port):
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    config = _config(tmp_path, f"tcp/127.0.0.1:{port}", tmpfs)
    line = _assert_config_error(_run(config), config, "recording.folder")
    assert "Read-only" in line


def test_a_new_segment_has_its_header_on_disk_at_once(tmp_path):
    rec = Recorder(tmp_path, RecordingSection(flush_s=1.0), "s").start()
    try:
        data = rec.files[0].read_bytes()  # before any flush: a kill now must not leave a 0-byte file
        assert data.startswith(b"\x89MCAP0\r\n") and len(data) > 8
    finally:
        rec.close()


def test_a_record_mcap_cannot_hold_is_counted_and_skipped(tmp_path):
    from edge import messages

    rec = Recorder(tmp_path, RecordingSection(flush_s=0.1), "s").start()
    payload = b"\x00\x01\x00\x00" + bytes(8)
    rec.write(Record("/a", messages.SKELETON_FRAME, payload, 10, -1))  # a negative time: MCAP cannot hold it
    rec.write(Record("/a", messages.SKELETON_FRAME, payload, 20, 20))
    time.sleep(0.3)
    rec.write(Record("/a", messages.SKELETON_FRAME, payload, 30, 30))
    rec.close()
    assert rec.status()["state"] == "ok" and rec.dropped == 1
    with open(rec.files[0], "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        assert [m.log_time for _, _, m in reader.iter_messages()] == [20, 30]


@pytest.mark.e2e
def test_a_full_disk_is_reported_and_shutdown_still_clean(tmp_path, tmpfs, port):
    config = _config(tmp_path, f"tcp/127.0.0.1:{port}", tmpfs, hypotheses=50)  # ~1 MB per recorded prediction
    proc = subprocess.Popen([sys.executable, "-m", "edge.runtime.cli", "--config", str(config)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client = open_client(port)
    try:
        wait_connected(client, "hrc/diskcell/alive/predictor", timeout=90)
        s = Streamer(client, "hrc/diskcell", JOINTS)
        s.stream({"p1": make_frames(200)}, seconds=6.0)

        def health():
            return json.loads([r.ok for r in client.get("hrc/diskcell/predictor/health", timeout=5) if r.ok][0]
                              .payload.to_string())

        first = health()
        s.stream({"p1": make_frames(200, seed=1)}, seconds=2.0)
        second = health()
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
        client.close()
    rec = first["recording"]
    assert rec["state"] == "failed" and "No space left" in rec["error"] and rec["failed_since"] > 0, rec
    assert rec["dropped"] > 0 and second["recording"]["dropped"] > rec["dropped"]  # counted, not queued
    assert second["predictions_published"] > first["predictions_published"]  # and predicting goes on
    assert proc.returncode == 0, out[-3000:]
    assert "Traceback" not in out and "write to closed file" not in out, out[-3000:]
    assert sum(1 for line in out.splitlines() if "recording to" in line and "failed" in line) == 1, out[-3000:]
    assert os.listdir(tmpfs)  # what was written before the disk filled is still there (edge-recover reads it)


def test_the_status_message_and_line_carry_the_recording_state():
    from edge import messages
    from edge.io.publisher import status_message
    from edge.runtime.status import Status

    rec = {"state": "failed", "error": "OSError: No space left on device", "failed_since": 1797000000.0,
           "dropped": 42, "channels": 7, "files": 1}
    snap = Status(10.0).snapshot(recording=rec, publishers=3)
    line = Status.line(snap)
    assert "REC FAILED (OSError: No space left on device) dropped 42" in line and "n/a" in line
    msg = messages.decode(messages.encode(status_message(snap, 1797000001.0, "cell"), messages.PREDICTOR_STATUS),
                          messages.PREDICTOR_STATUS)
    assert msg.recording_state == "failed" and msg.recording_error.startswith("OSError")
    assert msg.recording_failed_since == 1797000000.0 and msg.recording_dropped == 42
    assert msg.publishers == 3 and msg.recording_channels == 7
