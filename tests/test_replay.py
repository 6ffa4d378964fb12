"""edge-replay: clips and recordings onto Zenoh, with the faults it can inject."""

import time

import numpy as np

from edge import messages
from edge.replay import Replayer, ReplayOptions, load_mcap_frames, load_npz_clips, replay_recording
from tests.conftest import ROOT
from tests.zenoh_util import Collector, open_client

DEMO = ROOT / "edge" / "assets" / "demo_clips.npz"


def _sessions(port):
    listener = open_client(port + 1, listen_port=port)  # a peer that listens, like the predictor
    return listener, open_client(port)


def test_replay_at_120hz_with_faults(port):
    rx, tx = _sessions(port)
    got = Collector(rx, "hrc/r/skeleton/*")
    time.sleep(0.5)
    clips, names, rate = load_npz_clips(DEMO, "S02", "02_01")
    opts = ReplayOptions(rate_hz=120, speed=4.0, drop_joints=0.2, drop_frames=0.1, noise_std=0.01, jitter_std=0.001,
                         clock_offset=-2.0, tracks=2, seed=1)
    r = Replayer(tx, "hrc/r", clips, names, rate, opts)
    r.run()
    assert got.wait(r.published, timeout=5)
    msgs = [messages.decode(p, messages.SKELETON_FRAME) for _, p, _, _ in got.samples]
    tracks = {m.track_id for m in msgs}
    assert tracks == {"person1", "person2"}
    n_src = len(clips[0]) / rate * 120  # frames at 120 Hz for one pass
    first = [m for m in msgs if m.track_id == "person1"]
    assert 0.8 * n_src < len(first) < 0.97 * n_src  # about 10% of the frames dropped
    valid = np.array([m.valid for m in msgs])
    assert 0.15 < 1 - valid.mean() < 0.25
    stamps = np.array([messages.seconds(m.header.stamp) for m in first])
    assert abs(np.median(stamps) - time.time()) < 3.5 and np.median(stamps) < time.time() - 1.0  # clock offset
    atts = [messages.Attachment.decode(a) for k, _, a, _ in got.samples if k.endswith("person1")]
    assert [a.sequence_number for a in atts] == list(range(len(atts)))
    got.close()
    rx.close()
    tx.close()


def test_replay_a_recording(tmp_path, port):
    from mcap.writer import Writer

    path = tmp_path / "r.mcap"
    payloads = [messages.encode(messages.skeleton_frame(100 + i / 50, "a", ["x"], np.full((1, 3), i)),
                                messages.SKELETON_FRAME) for i in range(20)]
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(messages.SKELETON_FRAME, "ros2msg", messages.schema_text(messages.SKELETON_FRAME).encode())
        cid = w.register_channel("/hrc/r/skeleton/a", "cdr", sid)
        for i, p in enumerate(payloads):
            w.add_message(cid, int((100 + i / 50) * 1e9), p, int((100 + i / 50) * 1e9))
        w.finish()
    frames = load_mcap_frames(path)
    assert [p for _, _, p in frames] == payloads
    rx, tx = _sessions(port)
    got = Collector(rx, "hrc/r/skeleton/*")
    time.sleep(0.5)
    t0 = time.time()
    assert replay_recording(tx, frames, speed=1.0, restamp=True) == 20
    assert got.wait(20, 5)
    msgs = [messages.decode(p, messages.SKELETON_FRAME) for _, p, _, _ in got.samples]
    stamps = np.array([messages.seconds(m.header.stamp) for m in msgs])
    assert np.allclose(np.diff(stamps), 0.02, atol=1e-6)  # recorded spacing kept
    assert abs(stamps[0] - t0) < 0.5  # restamped to now
    assert [m.positions[0] for m in msgs] == [float(i) for i in range(20)]
    got.close()
    rx.close()
    tx.close()
