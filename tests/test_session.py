"""The sessions this project opens leave nothing behind in /dev/shm (Zenoh 1.x's shared memory is off)."""

import os
import time
from pathlib import Path

import pytest
import zenoh

from edge.config import load_config
from edge.io.zenoh_session import layered_config, open_session
from tests.conftest import ROOT
from tests.zenoh_util import Collector, free_port

pytestmark = pytest.mark.e2e

SHM = Path("/dev/shm")


def zenoh_segments() -> set[str]:
    return {p.name for p in SHM.glob("*.zenoh")}


def exchange(tmp_path, shared_memory: bool) -> set[str]:
    """A predictor (from a cell YAML) sends ten 1 MB messages to a peer of the same setting; both close.
    Returns the shared-memory segments that appeared meanwhile."""
    port = free_port()
    cell = tmp_path / f"cell-{shared_memory}.yaml"
    cell.write_text(f'zenoh:\n  listen: ["tcp/127.0.0.1:{port}"]\n  shared_memory: {str(shared_memory).lower()}\n'
                    f"predictor:\n  checkpoint: {ROOT}/edge/assets/transfusion-cmu.safetensors\n"
                    "source:\n  kind: zenoh\n")
    before = zenoh_segments()
    predictor = open_session(load_config(cell))
    robot = zenoh.open(layered_config(mode="peer", connect=[f"tcp/127.0.0.1:{port}"], listen=[],
                                      multicast_scouting=False, shared_memory=shared_memory))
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
    return during | (zenoh_segments() - before)


@pytest.mark.skipif(not SHM.is_dir(), reason="no /dev/shm on this system")
def test_a_predictor_and_a_subscriber_exchanging_megabytes_leave_no_shared_memory(tmp_path):
    """With shared memory on (Zenoh's default, here set in the cell YAML: the control that this check can
    see them) the exchange leaves segments (Zenoh 1.10: four, two of 16 MB) that outlive both sessions, closed
    cleanly; a cell that restarts its predictor would fill /dev/shm. The project's default writes none."""
    left = exchange(tmp_path, shared_memory=True)
    for name in left:  # the control's own leftovers
        (SHM / name).unlink(missing_ok=True)
    if not left:
        pytest.skip("this Zenoh writes no shared-memory segments even when on: nothing to tell apart")
    assert not exchange(tmp_path, shared_memory=False)
    default = load_config(ROOT / "configs" / "cell.yaml")
    assert default.zenoh.cell_keys()["shared_memory"] is False
