#!/usr/bin/env bash
# Set up a virtual environment with the project and its test dependencies, then run the tests.
# Usage: bash tests/run.sh [pytest args]    (the unit tests alone, under a minute: -m "not e2e"; on a machine
# busy with other work, TEST_TORCH_THREADS=1 spares the tests waiting on torch's second thread)
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install --quiet -e ".[test]"
# the ROS 2 Jazzy wheels in an environment of their own, and transfusion_msgs built there by colcon
# (tests/test_ros2_*.py run their rclpy side in it); about two minutes
.venv/bin/python -m edge.ros2.setup --venv .venv-ros2
exec .venv/bin/python -m pytest -q "$@"
