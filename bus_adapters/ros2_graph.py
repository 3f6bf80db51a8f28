"""The rig's topics in a ROS 2 graph on rmw_zenoh: Zenoh keys, sample attachments and liveliness tokens
made as rmw_zenoh_cpp makes them (the version ROS 2 Jazzy ships, 0.2), so a ROS 2 node with
RMW_IMPLEMENTATION=rmw_zenoh_cpp on the same Zenoh network lists, echoes and plots them, and our side
reads what such nodes publish.

What rmw_zenoh expects of a peer (its docs/design.md):
- data key `<domain>/<topic without its outer slashes>/<DDS type>/<type hash>`, for example
  `0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74...`; the DDS type is the ROS type's
  `pkg::msg::dds_::Name_` and the hash REP 2011's RIHS01 of its definition (rosbags computes it);
- the CDR payload with its 4-byte encapsulation header, as the rig's topics already are;
- on every sample an attachment of 33 bytes: the publisher's sequence number (int64, little-endian,
  from 1), the source time stamp (int64 ns since the epoch), then the publisher's 16-byte GID behind
  its length (0x10); rmw_zenoh's subscriptions drop samples without one;
- liveliness tokens for graph discovery, `@ros2_lv/<domain>/<session id>/<node id>/<entity id>/<kind>/
  <enclave>/<namespace>/<node>[/<topic>/<DDS type>/<hash>/<QoS>]`, kinds NN (node), MP (publisher),
  MS (subscription), with '/' inside names written '%' and an empty name as '%';
- the GID: the XXH3-128 hash of the endpoint's liveliness key, its low half first.
"""

from __future__ import annotations

import itertools
import struct
import time
from dataclasses import dataclass
from functools import cache

import xxhash
import zenoh
import zenoh.ext
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from bus_adapters.ros2_messages import MESSAGES

ADMIN_SPACE = "@ros2_lv"
GID_BYTES = 16
ATTACHMENT = struct.Struct(f"<qqB{GID_BYTES}s")  # sequence number, source stamp (ns), GID length, GID
PROFILES = ("off", "bridge", "rmw_zenoh")  # hil.ros2: see docs/ros2.md
DEFAULT_DEPTH = 42  # rmw_zenoh's depth for a QoS that asks for 0; written empty in a token
LATCHED_HEARTBEAT_S = 1.0  # a transient-local publisher's sporadic heartbeat (sample miss detection)


@cache
def _hash_store():
    """Jazzy's message definitions, and ours: the type hashes rmw_zenoh announces (Humble has none)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    for name, definition in MESSAGES.items():
        store.register(get_types_from_msg(definition, name))
    return store


def dds_type(ros_type: str) -> str:
    """The DDS name of a ROS 2 type, as rmw_zenoh keys it: geometry_msgs/msg/PoseStamped ->
    geometry_msgs::msg::dds_::PoseStamped_."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


@cache
def type_hash(ros_type: str) -> str:
    """REP 2011's RIHS01 hash of the type's definition."""
    return _hash_store().hash_rihs01(ros_type)


def data_key(domain: int, topic: str, ros_type: str) -> str:
    return f"{domain}/{topic.strip('/')}/{dds_type(ros_type)}/{type_hash(ros_type)}"


def mangle(name: str) -> str:
    """A name inside a liveliness key: '/' written '%' (the root namespace '/' is '%', a topic
    /a/b is %a%b), an empty one '%'."""
    return name.replace("/", "%") or "%"


@dataclass(frozen=True)
class Qos:
    """The QoS of an endpoint as ROS 2 states it (what rmw_zenoh puts in its tokens)."""

    best_effort: bool = False
    transient_local: bool = False
    depth: int = 10

    def keyexpr(self) -> str:
        """rmw_zenoh's rendering: `<reliability>:<durability>:<history>,<depth>:<deadline>:<lifespan>:
        <liveliness>,<lease>`, the rmw policy numbers, each value at rmw_zenoh's default left empty
        (reliable, volatile, keep-last, depth 42, infinite durations, automatic liveliness)."""
        depth = "" if self.depth in (0, DEFAULT_DEPTH) else str(self.depth)
        return f"{'2' if self.best_effort else ''}:{'1' if self.transient_local else ''}:,{depth}:,:,:,,"


def gid(liveliness_key: str) -> bytes:
    return xxhash.xxh3_128_intdigest(liveliness_key.encode()).to_bytes(16, "little")


def attachment(sequence: int, stamp_ns: int, publisher_gid: bytes) -> bytes:
    return ATTACHMENT.pack(sequence, stamp_ns, GID_BYTES, publisher_gid)


@dataclass(frozen=True)
class SampleInfo:
    sequence: int
    stamp_ns: int
    publisher_gid: bytes


def parse_attachment(data: bytes) -> SampleInfo | None:
    """What an rmw_zenoh attachment says, or None when it is not one."""
    if len(data) != ATTACHMENT.size:
        return None
    sequence, stamp_ns, length, publisher_gid = ATTACHMENT.unpack(data)
    if length != GID_BYTES or sequence < 1:
        return None
    return SampleInfo(sequence, stamp_ns, publisher_gid)


def declare_latched(session: zenoh.Session, key: str, depth: int,
                    reliability: zenoh.Reliability = zenoh.Reliability.RELIABLE):
    """A transient-local publisher as rmw_zenoh makes one: Zenoh's advanced publisher, its last
    `depth` samples in a cache that late subscribers query, announced to them (publisher detection),
    its samples numbered with sporadic heartbeats so a reliable subscriber can ask for what it missed."""
    return zenoh.ext.declare_advanced_publisher(
        session, key, cache=zenoh.ext.CacheConfig(max_samples=depth), publisher_detection=True, reliability=reliability,
        sample_miss_detection=zenoh.ext.MissDetectionConfig(sporadic_heartbeat=LATCHED_HEARTBEAT_S))


class Ros2Publisher:
    """One topic's publisher: each put carries the attachment rmw_zenoh requires, numbered from 1."""

    def __init__(self, publisher, token, token_key: str):
        self._publisher, self._token, self.token_key = publisher, token, token_key
        self.gid = gid(token_key)
        self._sequence = itertools.count(1)

    def put(self, payload: bytes) -> None:
        self._publisher.put(payload, attachment=attachment(next(self._sequence), time.time_ns(), self.gid))

    def undeclare(self) -> None:
        self._token.undeclare()
        self._publisher.undeclare()


_ENTITY_IDS: dict[str, itertools.count] = {}  # per session id


class Ros2Node:
    """A ROS 2 node on a Zenoh session, as rmw_zenoh declares one: its token, and its publishers' and
    subscriptions' tokens beside their Zenoh declarations (numbered in the session from 0, the node
    first). `undeclare` withdraws all of them; a closing session withdraws them too."""

    def __init__(self, session: zenoh.Session, domain: int, name: str, namespace: str = "/"):
        self.session, self.domain, self.name, self.namespace = session, domain, name, namespace
        self.zid = str(session.zid())
        # rmw_zenoh numbers a context's (a session's) nodes and entities together
        self._ids = _ENTITY_IDS.setdefault(self.zid, itertools.count())
        self.node_id = next(self._ids)
        self._declared: list = []
        self._declared.append(session.liveliness().declare_token(self._key(self.node_id, "NN")))

    def _key(self, entity_id: int, kind: str, topic: str | None = None, ros_type: str | None = None,
             qos: Qos | None = None) -> str:
        key = (f"{ADMIN_SPACE}/{self.domain}/{self.zid}/{self.node_id}/{entity_id}/{kind}/%/"
               f"{mangle(self.namespace)}/{mangle(self.name)}")
        if topic is not None:
            key += f"/{mangle(topic)}/{dds_type(ros_type)}/{type_hash(ros_type)}/{qos.keyexpr()}"
        return key

    def publisher(self, topic: str, ros_type: str, qos: Qos = Qos(),
                  congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.DROP) -> Ros2Publisher:
        """A publisher of `topic` (a fully qualified name); a transient-local one keeps its last `depth`
        samples for late subscribers that ask (Zenoh's advanced publisher cache, as rmw_zenoh's)."""
        key = data_key(self.domain, topic, ros_type)
        reliability = zenoh.Reliability.BEST_EFFORT if qos.best_effort else zenoh.Reliability.RELIABLE
        if qos.transient_local:
            publisher = declare_latched(self.session, key, qos.depth or DEFAULT_DEPTH, reliability)
        else:
            publisher = self.session.declare_publisher(key, express=True, reliability=reliability,
                                                       congestion_control=congestion_control)
        token_key = self._key(next(self._ids), "MP", topic, ros_type, qos)
        declared = Ros2Publisher(publisher, self.session.liveliness().declare_token(token_key), token_key)
        self._declared.append(declared)
        return declared

    def subscription_token(self, topic: str, ros_type: str, qos: Qos = Qos()) -> str:
        """Announce a subscription of ours (the Zenoh subscriber is the caller's: ours take a subtree
        at once); returns the token's key."""
        token_key = self._key(next(self._ids), "MS", topic, ros_type, qos)
        self._declared.append(self.session.liveliness().declare_token(token_key))
        return token_key

    def undeclare(self) -> None:
        for declared in reversed(self._declared):
            declared.undeclare()
        self._declared.clear()
