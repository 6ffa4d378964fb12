"""The ``transfusion_msgs`` package as ``colcon build`` makes it from ``edge/messages`` (in the ROS 2 environment of
``python3 -m edge.ros2.setup``): its C/C++ type support and Python classes exist, and ``rclpy`` serialises every
type to the same bytes as this project's CDR encoder, both ways."""

from __future__ import annotations

import json
import random

import pytest

from edge import messages
from edge.ros2 import setup
from tests.ros2env import VENV, ros2_python, run_ros2

pytestmark = pytest.mark.e2e

# In the ROS 2 environment: fill each type with random values through rclpy, serialise with rclpy, and encode
# the same values with edge.messages (and the SkeletonFrame fast path); report what differs beyond padding.
ROUNDTRIP = r'''
import json, random, sys
import numpy as np
from rclpy.serialization import deserialize_message, serialize_message
import transfusion_msgs.msg as ros
from edge import messages
from edge.messages import skeleton_cdr

rng = random.Random(int(sys.argv[1]))
SCALARS = {"float": lambda: float(np.float32(rng.uniform(-1e3, 1e3))), "double": lambda: rng.uniform(-1e9, 1e9),
           "boolean": lambda: rng.random() < 0.5, "uint8": lambda: rng.randrange(256),
           "int32": lambda: rng.randrange(-2**31, 2**31), "uint32": lambda: rng.randrange(2**32),
           "uint64": lambda: rng.randrange(2**64), "string": lambda: rng.choice(["", "a", "hip", "ü-track/2", "x" * 37])}
SEQ = {"float": np.float32, "double": np.float64, "uint8": np.uint8, "int32": np.int32, "uint64": np.uint64}

def fill(msg):
    for name, typ in msg.get_fields_and_field_types().items():
        if typ.startswith("sequence<"):
            inner, n = typ[9:-1], rng.randrange(0, 9)
            if inner == "string":
                value = [SCALARS["string"]() for _ in range(n)]
            else:
                value = [SCALARS[inner]() for _ in range(n)]
                value = np.array(value, SEQ[inner]) if inner != "uint8" else bytes(value)
            setattr(msg, name, value)
        elif typ in SCALARS:
            setattr(msg, name, SCALARS[typ]())
        else:  # a nested message: Header, Time, Duration
            fill(getattr(msg, name))
            if typ == "builtin_interfaces/Time" or typ == "builtin_interfaces/Duration":
                getattr(msg, name).sec, getattr(msg, name).nanosec = rng.randrange(2**31), rng.randrange(10**9)
    return msg

def to_ours(msg):
    """The rclpy message as this project's (rosbags) message of the same type, field by field."""
    kwargs = {}
    for name, typ in msg.get_fields_and_field_types().items():
        value = getattr(msg, name)
        if typ.startswith("sequence<") and typ != "sequence<string>":
            value = np.array(value if typ != "sequence<uint8>" else bytearray(value), SEQ[typ[9:-1]])
        elif typ.startswith("sequence<"):
            value = list(value)
        elif typ not in SCALARS:
            value = to_ours(value)
        kwargs[name] = value
    return messages.msg_class(f"{type(msg).__module__.split('.')[0]}/msg/{type(msg).__name__}")(**kwargs)


def differs(theirs, ours, cls, msg):
    """None when ``ours`` is ``theirs`` byte for byte but for padding: bytes rclpy's own reader ignores (CDR's
    alignment, which Fast CDR leaves as its buffer held it) and which this project writes as zeros. rclpy's
    buffer may run on past the message: its length is Fast CDR's size estimate, which reserves 8-byte alignment
    for an empty sequence of 8-byte items that the encoding itself does not take (4 bytes each at most)."""
    extra = len(theirs) - len(ours)
    if extra < 0 or extra > 4 * EIGHT_BYTE_SEQUENCES[type(msg).__name__]:
        return f"{len(ours)} bytes, rclpy {len(theirs)}"
    theirs = theirs[:len(ours)]
    if deserialize_message(ours, cls) != msg:
        return "rclpy reads this project's bytes as another message"
    for i in (i for i in range(len(ours)) if ours[i] != theirs[i]):
        probe = bytearray(theirs)
        probe[i] ^= 0xFF
        if ours[i] != 0 or deserialize_message(bytes(probe), cls) != msg:
            return f"byte {i} differs and is not padding"
    return None

EIGHT_BYTE_SEQUENCES = {name: sum(t in ("sequence<double>", "sequence<uint64>", "sequence<int64>")
                                   for t in getattr(ros, name).get_fields_and_field_types().values())
                         for name in messages.NAMES}
report = {}
for name in messages.NAMES:
    typename, cls = f"transfusion_msgs/msg/{name}", getattr(ros, name)
    report[name] = []
    for trial in range(20):
        msg = fill(cls())
        theirs = bytes(serialize_message(msg))
        ours = messages.encode(to_ours(msg), typename)
        why = differs(theirs, ours, cls, msg)
        if why is None and len(ours) == len(theirs):  # this project's reader takes rclpy's bytes as they are
            why = None if messages.encode(messages.decode(theirs, typename), typename) == ours else "decoded differently"
        if name == "SkeletonFrame" and why is None:  # the ingest thread's reader and the filtered frames' writer
            f = skeleton_cdr.SkeletonReader(msg.joint_names).read(theirs)
            ours = skeleton_cdr.write(f.sec, f.nanosec, f.frame_id, f.track_id,
                                      skeleton_cdr.names_block(msg.joint_names), f.positions, f.valid, f.variance)
            why = differs(theirs, ours, cls, msg)
        if why:
            report[name].append({"trial": trial, "why": why, "rclpy": theirs.hex(), "ours": ours.hex()})
print(json.dumps(report))
'''


def test_colcon_built_the_package_from_these_message_files():
    ros2_python()
    install = VENV / setup.WORKSPACE / "install" / "transfusion_msgs"
    libs = {p.name for p in (install / "lib").glob("*.so")}
    for support in ("rosidl_generator_c", "rosidl_typesupport_c", "rosidl_typesupport_cpp",
                    "rosidl_typesupport_fastrtps_c", "rosidl_typesupport_fastrtps_cpp",
                    "rosidl_typesupport_introspection_c", "rosidl_generator_py"):
        assert f"libtransfusion_msgs__{support}.so" in libs
    headers = install / "include" / "transfusion_msgs" / "transfusion_msgs" / "msg"
    assert {f"{n.lower()}.hpp" for n in ("prediction", "skeleton_frame")} <= {p.name for p in headers.glob("*.hpp")}
    assert setup.built_digest(VENV) == setup.sources_digest()
    for name in messages.NAMES:  # the generator's own type descriptions, one per .msg file
        described = json.loads((install / "share" / "transfusion_msgs" / "msg" / f"{name}.json").read_text())
        assert described["type_hashes"][0]["type_name"] == f"transfusion_msgs/msg/{name}"


def test_rclpy_and_this_project_encode_every_message_to_the_same_bytes():
    seed = random.randrange(2**31)
    done = run_ros2(ROUNDTRIP, domain_id=0, args=(seed,))
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert sorted(report) == sorted(messages.NAMES)
    differ = {name: cases[0] for name, cases in report.items() if cases}
    assert not differ, f"seed {seed}: {differ}"


def test_the_byte_comparison_sees_a_difference():
    """The comparison above can fail: this project's bytes with the stamp's first byte changed are another message."""
    line = "        ours = messages.encode(to_ours(msg), typename)\n"
    assert line in ROUNDTRIP
    code = ROUNDTRIP.replace(line, line + "        ours = ours[:4] + bytes([ours[4] ^ 1]) + ours[5:]\n")
    report = json.loads(run_ros2(code, domain_id=0, args=(1,)).stdout.strip().splitlines()[-1])
    assert all(len(report[name]) == 20 for name in messages.NAMES), report
