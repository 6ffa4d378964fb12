"""The embedded default, as a user runs it: ``edge-predict --config configs/cell.yaml``."""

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
from tests.conftest import ROOT
from tests.zenoh_util import Collector, open_client, wait_connected

pytestmark = pytest.mark.e2e


@pytest.mark.timeout(180)
def test_demo_config_publishes_predictions_of_the_documented_shape(tmp_path, port):
    proc = subprocess.Popen([sys.executable, "-m", "edge.runtime.cli", "--config", "configs/cell.yaml",
                             "--listen", f"tcp/127.0.0.1:{port}", "--recordings", str(tmp_path)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=dict(os.environ))
    client = open_client(port)
    try:
        wait_connected(client, "hrc/cell1/alive/predictor", timeout=90)
        preds = Collector(client, "hrc/cell1/prediction/*")
        frames = Collector(client, "hrc/cell1/skeleton/*")
        status = Collector(client, "hrc/cell1/predictor/status")
        assert preds.wait(1, timeout=30), "no prediction within 30 s"
        t0 = time.time()
        time.sleep(8.0)
        window = [t for *_, t in preds.samples if t0 + 2 <= t <= t0 + 8]
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
        client.close()
    assert proc.returncode == 0, out.decode()[-3000:]
    # while the person is in view: the replay pauses 1 s between clips (the track resets and refills its
    # 0.5 s window), which is no prediction to make
    gaps = np.diff(window)
    rate = (len(window) - 1) / (window[-1] - window[0] - gaps[gaps > 0.5].sum())
    msg = messages.decode(preds.samples[-1][1], messages.PREDICTION)
    assert msg.hypotheses == 50 and msg.horizon == 100 and len(msg.joint_names) == 17
    assert messages.seconds(msg.step) == pytest.approx(0.02)  # 100 frames x 20 ms = 2 s ahead
    hyps = msg.positions.reshape(50, 100, 17, 3)
    assert np.isfinite(hyps).all() and hyps.std(axis=0).mean() > 0.01  # 50 different futures, not one copied
    share, moved, centre = msg.centre_share, msg.hypotheses_share, msg.mean.reshape(100, 17, 3)  # the safety net's
    for w in (share, moved):
        assert w.shape == (100,) and ((0 <= w) & (w <= 1)).all()
    same = share == moved  # where the two shares agree, the centre is the published hypotheses' mean
    np.testing.assert_allclose(hyps.mean(0)[same], centre[same], atol=1e-4)
    radius = msg.radius90.reshape(100, 17)
    inside = (np.linalg.norm(hyps - msg.mean.reshape(100, 17, 3), axis=-1) <= radius + 1e-5).mean()
    assert inside >= 0.85  # the calibrated radius holds the truth with 90%: wider than the hypotheses' own spread
    assert msg.envelope.startswith("joint 0.90 (conformal, adapted online")  # and the message says what it promises
    assert rate >= 5.0, f"{rate:.1f} predictions/s"
    # 120 Hz input, and no valid frame lost: all that the independent subscriber saw is in the recording
    stamps = [messages.seconds(messages.decode(p, messages.SKELETON_FRAME).header.stamp) for _, p, _, _ in
              frames.samples]
    steps = np.diff(stamps)
    assert np.median(steps) == pytest.approx(1 / 120, rel=0.05)
    recorded = []
    for f in sorted(tmp_path.glob("*.mcap")):
        with open(f, "rb") as fh:
            recorded += [m.data for _, c, m in make_reader(fh).iter_messages() if "/skeleton/" in c.topic]
    seen = {p for _, p, _, _ in frames.samples}
    assert seen <= set(recorded)
    last = messages.decode(status.samples[-1][1], messages.PREDICTOR_STATUS)
    faults = dict(zip(last.fault_kinds, last.fault_counts))
    assert last.frames_accepted == last.frames_received, faults  # every frame the replay sent was accepted
    assert list(last.fault_kinds) in ([], ["outlier"])
