"""The ROS 2 environment the ROS 2 tests run their ``rclpy`` side in (``python3 -m edge.ros2.setup`` makes it;
``bash tests/run.sh`` does so before the tests). Where it is missing the tests skip, except under CI, where
they fail: the suite must not pass there without them."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from edge.ros2 import setup

REPO = Path(__file__).resolve().parents[1]
VENV = Path(os.environ.get("TRANSFUSION_ROS2_VENV", REPO / ".venv-ros2"))


def ros2_python() -> Path:
    """The ROS 2 environment's Python, once its ``transfusion_msgs`` build matches the ``.msg`` files."""
    python = setup.venv_python(VENV)
    if not python.exists() or setup.built_digest(VENV) is None:
        why = f"{VENV} has no ROS 2 environment with transfusion_msgs built: python3 -m edge.ros2.setup"
    elif setup.built_digest(VENV) != setup.sources_digest():
        why = f"{VENV}'s transfusion_msgs was built from other .msg files: python3 -m edge.ros2.setup --skip-install"
    else:
        return python
    if os.environ.get("CI"):
        pytest.fail(why)
    pytest.skip(why)


def ros2_env(domain_id: int, **extra: str) -> dict:
    """The environment of an ``rclpy`` process on Fast DDS, discovery kept to this machine, in ``domain_id``."""
    env = setup.messages_env(VENV)
    env.update(RMW_IMPLEMENTATION="rmw_fastrtps_cpp", ROS_DOMAIN_ID=str(domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1", **extra)
    return env


def run_ros2(code: str, domain_id: int, timeout: float = 60, args: tuple = ()) -> subprocess.CompletedProcess:
    """Run ``code`` in the ROS 2 environment's Python; fails the test with its output when it exits non-zero."""
    done = subprocess.run([str(ros2_python()), "-c", code, *map(str, args)], env=ros2_env(domain_id), cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"exit {done.returncode}\n--- stdout\n{done.stdout}\n--- stderr\n{done.stderr}"
    return done
