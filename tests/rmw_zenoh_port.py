"""rmw_zenoh's liveliness-token rules, transcribed into Python from its C++ for the tests, independently of
``edge.io.ros2_keys``: what an rmw_zenoh peer makes of a token our predictor announces.

Transcribed from ``qos_to_keyexpr``, ``keyexpr_to_qos``, ``Entity::Entity``, ``Entity::make(keyexpr)``,
``mangle_name`` and ``demangle_name`` in
https://github.com/ros2/rmw_zenoh/blob/3411fdec149fe0c932f24d4d79ef908eb81d7482/rmw_zenoh_cpp/src/detail/liveliness_utils.cpp
and the defaults of ``QoS::QoS`` in
https://github.com/ros2/rmw_zenoh/blob/1322545421bb9f937c9e91bb0d1edceb2d52186f/rmw_zenoh_cpp/src/detail/qos.cpp
(reliable, volatile, keep last 42). The rmw enum values are rmw's ``types.h``; an entity's gid is
``simplified_XXH3_128bits`` of its rebuilt token, ``low64`` then ``high64`` copied in host (little-endian) order.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

import xxhash

# rmw/types.h
HISTORY_SYSTEM_DEFAULT, HISTORY_KEEP_LAST, HISTORY_KEEP_ALL, HISTORY_UNKNOWN = 0, 1, 2, 3
RELIABILITY_SYSTEM_DEFAULT, RELIABILITY_RELIABLE, RELIABILITY_BEST_EFFORT, RELIABILITY_UNKNOWN = 0, 1, 2, 3
DURABILITY_SYSTEM_DEFAULT, DURABILITY_TRANSIENT_LOCAL, DURABILITY_VOLATILE, DURABILITY_UNKNOWN = 0, 1, 2, 3
LIVELINESS_SYSTEM_DEFAULT, LIVELINESS_AUTOMATIC, LIVELINESS_MANUAL_BY_TOPIC = 0, 1, 3
LIVELINESS_UNKNOWN, LIVELINESS_BEST_AVAILABLE = 4, 5
DURATION_INFINITE = (9223372036, 854775807)  # rmw/time.h RMW_DURATION_INFINITE: (sec, nsec)
ULONG_MAX = 2**64 - 1

# the str_to_qos_* maps: the values a token may spell (reliability and durability have no BEST_AVAILABLE)
HISTORY_VALUES = {HISTORY_SYSTEM_DEFAULT, HISTORY_KEEP_LAST, HISTORY_KEEP_ALL, HISTORY_UNKNOWN}
RELIABILITY_VALUES = {RELIABILITY_SYSTEM_DEFAULT, RELIABILITY_RELIABLE, RELIABILITY_BEST_EFFORT, RELIABILITY_UNKNOWN}
DURABILITY_VALUES = {DURABILITY_SYSTEM_DEFAULT, DURABILITY_TRANSIENT_LOCAL, DURABILITY_VOLATILE, DURABILITY_UNKNOWN}
LIVELINESS_VALUES = {LIVELINESS_SYSTEM_DEFAULT, LIVELINESS_AUTOMATIC, LIVELINESS_MANUAL_BY_TOPIC, LIVELINESS_UNKNOWN,
                     LIVELINESS_BEST_AVAILABLE}

ADMIN_SPACE = "@ros2_lv"
ENTITY_KINDS = {"NN", "MP", "MS", "SS", "SC"}
# KeyexprIndex: AdminSpace .. NodeName (8) for every token, .. TopicQoS (12) for every entity but a node
NODE_NAME_INDEX, TOPIC_QOS_INDEX = 8, 12


@dataclass(frozen=True)
class Qos:
    """rmw_qos_profile_t's fields that a token carries (durations as (sec, nsec))."""

    history: int
    depth: int
    reliability: int
    durability: int
    deadline: tuple[int, int]
    lifespan: tuple[int, int]
    liveliness: int
    liveliness_lease_duration: tuple[int, int]


DEFAULT_QOS = Qos(history=HISTORY_KEEP_LAST, depth=42, reliability=RELIABILITY_RELIABLE,
                  durability=DURABILITY_VOLATILE, deadline=DURATION_INFINITE, lifespan=DURATION_INFINITE,
                  liveliness=LIVELINESS_AUTOMATIC, liveliness_lease_duration=DURATION_INFINITE)


def qos_to_keyexpr(qos: Qos) -> str:
    d = DEFAULT_QOS

    def field(value, default) -> str:
        return "" if value == default else str(value)

    return (field(qos.reliability, d.reliability) + ":"
            + field(qos.durability, d.durability) + ":"
            + field(qos.history, d.history) + "," + field(qos.depth, d.depth) + ":"
            + field(qos.deadline[0], d.deadline[0]) + "," + field(qos.deadline[1], d.deadline[1]) + ":"
            + field(qos.lifespan[0], d.lifespan[0]) + "," + field(qos.lifespan[1], d.lifespan[1]) + ":"
            + field(qos.liveliness, d.liveliness) + ","
            + field(qos.liveliness_lease_duration[0], d.liveliness_lease_duration[0]) + ","
            + field(qos.liveliness_lease_duration[1], d.liveliness_lease_duration[1]))


def _strtoul(text: str, default: int) -> int | None:
    """``str_to_size_t``: empty is the default; otherwise the whole string must be what ``strtoul`` reads."""
    if text == "":
        return default
    m = re.fullmatch(r"[ \t\n\v\f\r]*([+-]?)(\d+)", text)
    if m is None:
        return None  # no number, or junk after it
    value = int(m.group(2))
    if value > ULONG_MAX:
        return None  # ERANGE
    return (-value) % 2**64 if m.group(1) == "-" else value


def _enum(text: str, default: int, values: set[int]) -> int | None:
    if text == "":
        return default
    return int(text) if text in {str(v) for v in values} else None  # str_to_qos_*.at() throws otherwise


def keyexpr_to_qos(keyexpr: str) -> Qos | None:
    d = DEFAULT_QOS
    parts = keyexpr.split(":")
    if len(parts) < 6:
        return None
    history, deadline, lifespan = parts[2].split(","), parts[3].split(","), parts[4].split(",")
    liveliness = parts[5].split(",")
    if len(history) < 2 or len(deadline) < 2 or len(lifespan) < 2 or len(liveliness) < 3:
        return None
    enums = (_enum(history[0], d.history, HISTORY_VALUES), _enum(parts[0], d.reliability, RELIABILITY_VALUES),
             _enum(parts[1], d.durability, DURABILITY_VALUES), _enum(liveliness[0], d.liveliness, LIVELINESS_VALUES))
    numbers = (_strtoul(history[1], d.depth), _strtoul(deadline[0], d.deadline[0]),
               _strtoul(deadline[1], d.deadline[1]), _strtoul(lifespan[0], d.lifespan[0]),
               _strtoul(lifespan[1], d.lifespan[1]), _strtoul(liveliness[1], d.liveliness_lease_duration[0]),
               _strtoul(liveliness[2], d.liveliness_lease_duration[1]))
    if None in enums or None in numbers:
        return None
    depth, dl_s, dl_ns, ls_s, ls_ns, lv_s, lv_ns = numbers
    return Qos(history=enums[0], depth=depth, reliability=enums[1], durability=enums[2], deadline=(dl_s, dl_ns),
               lifespan=(ls_s, ls_ns), liveliness=enums[3], liveliness_lease_duration=(lv_s, lv_ns))


def mangle_name(name: str) -> str:
    return name.replace("/", "%")


def demangle_name(name: str) -> str:
    return name.replace("%", "/")


@dataclass(frozen=True)
class TopicInfo:
    name: str
    type: str
    type_hash: str
    qos: Qos


@dataclass(frozen=True)
class Entity:
    """What ``Entity::Entity`` keeps of a token: its parts, the token it writes from them, and the gid."""

    zid: str
    nid: str
    id: str
    kind: str
    domain_id: int
    enclave: str
    namespace: str
    node_name: str
    topic_info: TopicInfo | None

    @property
    def liveliness_keyexpr(self) -> str:
        parts = [ADMIN_SPACE, str(self.domain_id), self.zid, self.nid, self.id, self.kind,
                 mangle_name(self.enclave), mangle_name(self.namespace), mangle_name(self.node_name)]
        if self.topic_info is not None:
            t = self.topic_info
            parts += [mangle_name(t.name), mangle_name(t.type), mangle_name(t.type_hash), qos_to_keyexpr(t.qos)]
        out = []  # the parts up to the first empty one, joined by '/'
        for part in parts:
            if part == "":
                break
            out.append(part)
        return "/".join(out)

    @property
    def gid(self) -> bytes:
        digest = xxhash.xxh3_128_intdigest(self.liveliness_keyexpr.encode())
        low64, high64 = digest & (2**64 - 1), digest >> 64
        return struct.pack("<QQ", low64, high64)


def entity_from_keyexpr(keyexpr: str) -> Entity | None:
    """``Entity::make(keyexpr)``: the entity a peer's graph cache makes of a token, or None where it refuses it."""
    parts = keyexpr.split("/")
    if len(parts) < NODE_NAME_INDEX + 1 or "" in parts or parts[0] != ADMIN_SPACE or parts[5] not in ENTITY_KINDS:
        return None
    topic_info = None
    if parts[5] != "NN":
        if len(parts) < TOPIC_QOS_INDEX + 1:
            return None
        qos = keyexpr_to_qos(parts[12])
        if qos is None:
            return None
        topic_info = TopicInfo(demangle_name(parts[9]), demangle_name(parts[10]), demangle_name(parts[11]), qos)
    return Entity(zid=parts[2], nid=parts[3], id=parts[4], kind=parts[5], domain_id=int(parts[1]),
                  enclave=demangle_name(parts[6]), namespace=demangle_name(parts[7]),
                  node_name=demangle_name(parts[8]), topic_info=topic_info)
