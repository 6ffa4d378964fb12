"""The sessions this project opens leave nothing behind in /dev/shm (Zenoh 1.x's shared memory is off)."""

import os
import time
from pathlib import Path

import pytest

from edge.config import load_config
from edge.session import open_peer, open_session
from tests.conftest import ROOT
from tests.zenoh_util import Collector, free_port

SHM = Path("/dev/shm")


def zenoh_segments() -> set[str]:
    return {p.name for p in SHM.glob("*.zenoh")}


@pytest.mark.skipif(not SHM.is_dir(), reason="no /dev/shm on this system")
def test_a_predictor_and_a_subscriber_exchanging_megabytes_leave_no_shared_memory(tmp_path):
    """With Zenoh's default (shared memory on) the same exchange left four segments (two of 16 MB) that
    outlived both sessions, closed cleanly; a cell that restarts its predictor would fill /dev/shm."""
    port = free_port()
    cell = tmp_path / "cell.yaml"
    cell.write_text(f'zenoh:\n  listen: ["tcp/127.0.0.1:{port}"]\n'
                    f"predictor:\n  checkpoint: {ROOT}/edge/assets/transfusion-cmu.safetensors\nsource:\n  kind: zenoh\n")
    before = zenoh_segments()
    predictor = open_session(load_config(cell))
    robot = open_peer([f"tcp/127.0.0.1:{port}"])
    try:
        got = Collector(robot, "hrc/cell1/prediction/*")
        time.sleep(0.5)
        pub = predictor.declare_publisher("hrc/cell1/prediction/p1")
        payload = os.urandom(1 << 20)
        for _ in range(10):
            pub.put(payload)
        assert got.wait(10, timeout=10), f"only {len(got.samples)} of 10 megabyte messages arrived"
        assert all(s[1] == payload for s in got.samples)
        during = zenoh_segments() - before
        got.close()
    finally:
        robot.close()
        predictor.close()
    assert not during and not zenoh_segments() - before, f"shared-memory segments written: {sorted(during)}"
