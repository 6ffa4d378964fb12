"""ROS 2 native mode: the predictor's topics as rmw_zenoh (the ROS 2 Zenoh middleware, Jazzy and later)
names and announces them, so ``ros2 topic list`` / ``ros2 topic echo`` see them with their types, and a
ROS 2 mocap driver's ``transfusion_msgs/msg/SkeletonFrame`` topic is ingested.

What rmw_zenoh expects (its ``docs/design.md`` and ``liveliness_utils.cpp``):

- a topic's data key is ``<domain>/<topic without its leading '/'>/<pkg>::msg::dds_::<Type>_/<type hash>``;
- the graph is liveliness tokens under ``@ros2_lv/<domain>/<zenoh id>/<node id>/<entity id>/<kind>/``
  ``<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`` with every '/' in a name written '%'
  (kinds: ``NN`` node, ``MP`` publisher, ``MS`` subscription);
- the QoS field is ``reliability:durability:history,depth:deadline:lifespan:liveliness`` (rmw enum values),
  written as rmw_zenoh's ``qos_to_keyexpr`` writes it: a field equal to rmw_zenoh's default is left empty, so
  reliable, volatile, keep last 10 is ``::,10:,:,:,,`` (an rmw_zenoh build whose default durability is
  transient local reads that empty field as transient local);
- every sample carries the 33-byte attachment (sequence number from 1, source time, publisher gid) and
  the gid is the XXH3-128 of the publisher's token. A peer parses a token and writes it again before it
  hashes it (``Entity::make``): our tokens are written as it writes them, so its graph holds the gid that
  our attachments carry;
- type hashes are REP 2011's RIHS01 (SHA-256 of the type description), computed here from our ``.msg``
  files, the same files ``colcon build`` turns into the ROS package (``edge/messages/package.xml``).

Every prediction goes to one ``predictions`` topic (each message names its track); the per-track keys
``<base>/prediction/<track>`` stay beside it unless ``ros2.per_track_keys`` is false.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import xxhash
import zenoh

from edge import messages
from edge.config import ROS_NAME

log = logging.getLogger(__name__)

ADMIN_SPACE = "@ros2_lv"
# rmw enums: reliability RELIABLE=1, durability VOLATILE=2, history KEEP_LAST=1; durations left at infinite
RELIABLE, VOLATILE, KEEP_LAST = 1, 2, 1
# rmw_zenoh's defaults (its qos.cpp): reliable, volatile, keep last 42; deadline, lifespan and lease infinite and
# liveliness automatic, as ours are, so their fields stay empty
DEFAULT_RELIABILITY, DEFAULT_DURABILITY, DEFAULT_HISTORY, DEFAULT_DEPTH = RELIABLE, VOLATILE, KEEP_LAST, 42


def type_hash(typename: str) -> str:
    """The RIHS01 hash of a registered type (``transfusion_msgs/msg/Prediction``, ``std_msgs/msg/Header``)."""
    return messages.typestore().hash_rihs01(typename)


def dds_type_name(typename: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_``, the type name in rmw_zenoh's keys and tokens."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    return name.replace("/", "%")


def topic_key(domain_id: int, topic: str, typename: str) -> str:
    """The Zenoh key of a ROS 2 topic's data, as rmw_zenoh forms it."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(typename)}/{type_hash(typename)}"


def qos_field(depth: int = 10, reliability: int = RELIABLE, durability: int = VOLATILE,
              history: int = KEEP_LAST) -> str:
    """A token's QoS field as rmw_zenoh's ``qos_to_keyexpr`` writes it: each value equal to its default empty."""
    def value(v: int, default: int) -> str:
        return "" if v == default else str(v)

    return (f"{value(reliability, DEFAULT_RELIABILITY)}:{value(durability, DEFAULT_DURABILITY)}:"
            f"{value(history, DEFAULT_HISTORY)},{value(depth, DEFAULT_DEPTH)}:,:,:,,")


def gid_of(token: str) -> bytes:
    """An entity's 16-byte gid: XXH3-128 of its liveliness token, low 64 bits first (rmw_zenoh's ``hash``)."""
    return xxhash.xxh3_128(token.encode()).intdigest().to_bytes(16, "little")


@dataclass
class Ros2Topic:
    name: str  # /hrc/cell1/predictions
    typename: str  # transfusion_msgs/msg/Prediction
    key: str  # the data key
    token: str  # the liveliness token's key
    gid: bytes


class Ros2Graph:
    """One ROS 2 node on a Zenoh session: its node token, and a token per publisher and subscription.

    :meth:`put` numbers each topic's messages from 1 with that publisher's gid in the attachment."""

    def __init__(self, session: zenoh.Session, domain_id: int, node: str, namespace: str = "/",
                 enclave: str = "/"):
        self.session, self.domain_id, self.node, self.namespace = session, domain_id, node, namespace
        self.zid = str(session.info.zid())
        self._prefix_fields = f"{mangle(enclave)}/{mangle(namespace)}/{node}"
        self._next_id = 1
        self._tokens = [session.liveliness().declare_token(self._token(0, "NN"))]
        self._declared: list = []
        self._publishers: dict[str, tuple[Ros2Topic, zenoh.Publisher]] = {}
        self._sequence: dict[str, int] = {}
        self._lock = threading.Lock()
        log.info("ROS 2 node %s%s on domain %d (zenoh id %s)", namespace.rstrip("/") + "/", node, domain_id, self.zid)

    def _token(self, entity_id: int, kind: str, topic: Ros2Topic | None = None, depth: int = 10) -> str:
        head = f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/0/{entity_id}/{kind}/{self._prefix_fields}"
        if topic is None:
            return head
        return (f"{head}/{mangle(topic.name)}/{dds_type_name(topic.typename)}/{type_hash(topic.typename)}/"
                f"{qos_field(depth)}")

    def _entity(self, name: str, typename: str, kind: str) -> Ros2Topic:
        if not ROS_NAME.fullmatch(name):
            raise ValueError(f"{name!r} is not a fully qualified ROS 2 topic name (/a/b_c)")
        topic = Ros2Topic(name, typename, topic_key(self.domain_id, name, typename), "", b"")
        topic.token = self._token(self._next_id, kind, topic)
        topic.gid = gid_of(topic.token)
        self._next_id += 1
        self._tokens.append(self.session.liveliness().declare_token(topic.token))
        return topic

    def advertise(self, name: str, typename: str) -> Ros2Topic:
        topic = self._entity(name, typename, "MP")
        pub = self.session.declare_publisher(topic.key, encoding=zenoh.Encoding.APPLICATION_CDR,
                                             congestion_control=zenoh.CongestionControl.DROP,
                                             reliability=zenoh.Reliability.RELIABLE)
        self._publishers[name] = (topic, pub)
        return topic

    def subscribe(self, name: str, typename: str, callback) -> Ros2Topic:
        """A subscription to ``name``: its token, and a Zenoh subscriber on the topic's key with any type
        hash (so that a publisher of another definition is seen and refused, not silently missed)."""
        topic = self._entity(name, typename, "MS")
        any_hash = topic.key.rsplit("/", 1)[0] + "/*"
        self._declared.append(self.session.declare_subscriber(any_hash, callback))
        return topic

    def put(self, name: str, payload: bytes) -> messages.Attachment:
        topic, pub = self._publishers[name]
        with self._lock:
            seq = self._sequence.get(name, 0) + 1
            self._sequence[name] = seq
        att = messages.Attachment(seq, time.time_ns(), topic.gid)
        pub.put(payload, attachment=att.encode())
        return att

    def close(self) -> None:
        for d in self._declared + [p for _, p in self._publishers.values()] + self._tokens:
            try:
                d.undeclare()
            except zenoh.ZError as exc:  # the session may be closing
                log.debug("ROS 2 undeclare: %s", exc)
        self._declared, self._publishers, self._tokens = [], {}, []


class Ros2Bridge:
    """The predictor as a ROS 2 node: ``predictions`` and ``status`` published, ``skeletons`` ingested."""

    def __init__(self, graph: Ros2Graph, section, on_skeleton):
        self.graph, self.section = graph, section
        self.predictions = graph.advertise(section.predictions_topic, messages.PREDICTION)
        self.status = graph.advertise(section.status_topic, messages.PREDICTOR_STATUS)
        self.skeletons = graph.subscribe(section.skeletons_topic, messages.SKELETON_FRAME, on_skeleton)

    @classmethod
    def open(cls, cfg, session: zenoh.Session, on_skeleton) -> Ros2Bridge | None:
        r = cfg.ros2
        if not r.enabled:
            return None
        return cls(Ros2Graph(session, r.domain_id, r.node, r.namespace), r, on_skeleton)

    def put_prediction(self, payload: bytes) -> messages.Attachment:
        return self.graph.put(self.section.predictions_topic, payload)

    def put_status(self, payload: bytes) -> messages.Attachment:
        return self.graph.put(self.section.status_topic, payload)

    def __str__(self) -> str:
        return (f"; ROS 2 domain {self.graph.domain_id}: {self.predictions.name}, {self.status.name} out, "
                f"{self.skeletons.name} in")

    def close(self) -> None:
        self.graph.close()
