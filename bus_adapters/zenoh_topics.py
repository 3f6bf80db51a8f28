"""The rig's pose topics on Zenoh: key names under one prefix, session configuration, and the payloads
as CDR-encoded ROS 2 messages (through rosbags), so a ROS 2 system behind a Zenoh bridge reads them
as ordinary topics.

Keys (prefix `grapple` by default):
  <prefix>/rig/hand_eye/marker_pose    geometry_msgs/msg/PoseStamped   capture interface in the camera frame,
                                                                       for each frame in which the marker is seen
  <prefix>/rig/hand_eye/marker_twist   geometry_msgs/msg/TwistStamped  its velocity (camera coordinates), same stamp,
                                                                       published just before the pose
  <prefix>/rig/hand_eye/empty_frame    std_msgs/msg/Header         for each frame in which the marker is not seen
  <prefix>/rig/base/imu                sensor_msgs/msg/Imu         base attitude and rate (gyros)
  <prefix>/rig/global_camera/target_pose  geometry_msgs/msg/PoseStamped  interface in the base frame
  <prefix>/rig/emulator/truth          diagnostic_msgs/msg/DiagnosticStatus  ground truth for judging
  <prefix>/controller/status           diagnostic_msgs/msg/DiagnosticStatus  phase, fault, counters
Every camera frame is thus one message on marker_pose or on empty_frame, so it counts as one sample.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import struct
import tempfile
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore

from bus_adapters import ros2_graph
from bus_adapters.can_link import check_private_folder, read_private_file

DEFAULT_PREFIX = "grapple"
CAMERA_FRAME, BASE_FRAME = "hand_eye_camera", "base_link"


# each topic of the rig's interface: its path under the prefix and its ROS 2 type
TOPICS = {"empty_frame": ("rig/hand_eye/empty_frame", "std_msgs/msg/Header"),
          "marker_pose": ("rig/hand_eye/marker_pose", "geometry_msgs/msg/PoseStamped"),
          "marker_twist": ("rig/hand_eye/marker_twist", "geometry_msgs/msg/TwistStamped"),
          "imu": ("rig/base/imu", "sensor_msgs/msg/Imu"),
          "global_pose": ("rig/global_camera/target_pose", "geometry_msgs/msg/PoseStamped"),
          "truth": ("rig/emulator/truth", "diagnostic_msgs/msg/DiagnosticStatus"),
          "status": ("controller/status", "diagnostic_msgs/msg/DiagnosticStatus"),
          # run.mcap's step topics, as the bridge records them (grapple/records/mcap_record.py)
          "joint_states": ("joint_states", "sensor_msgs/msg/JointState"),
          "joint_commands": ("joint_commands", "sensor_msgs/msg/JointState"),
          "planner_status": ("planner/status", "grapple_msgs/msg/PlannerStatus"),
          # latched, for viewers that join late: the models and the camera's mount (the bridge's, once)
          "robot_description": ("robot_description", "std_msgs/msg/String"),
          "target_description": ("target_description", "std_msgs/msg/String"),
          "tf_static": ("tf_static", "tf2_msgs/msg/TFMessage")}
LATCHED_TOPICS = ("robot_description", "target_description", "tf_static")
LATCHED_SAMPLES = 1  # what a latched topic's publication cache keeps for late subscribers
RIG_TOPICS = ("empty_frame", "marker_pose", "marker_twist", "imu", "global_pose", "truth")  # the rig publishes them
GATEWAY_INPUTS = RIG_TOPICS[:-1]  # what hil.ros2_gateway_inputs may let a ROS 2 node publish: the sensors, never the truth
NOTHING_HEARD = "$^"  # an allow-list entry that no ROS 2 name matches
STEP_TOPICS = {"joints": "joint_states", "commands": "joint_commands", "status": "planner_status"}  # run.mcap channel -> topic


@dataclass(frozen=True)
class Keys:
    """The Zenoh key of each topic (TOPICS). With `ros_domain` (hil.ros2 = "rmw_zenoh"), the keys an
    rmw_zenoh node of that ROS 2 domain uses for the topic /<prefix>/<path> (bus_adapters/ros2_graph.py);
    else `<prefix>/<path>`, which zenoh-bridge-ros2dds maps to the same ROS 2 topic."""

    prefix: str = DEFAULT_PREFIX
    ros_domain: int | None = None

    def ros_topic(self, name: str) -> str:
        return f"/{self.prefix}/{TOPICS[name][0]}"

    def ros_type(self, name: str) -> str:
        return TOPICS[name][1]

    def key(self, name: str) -> str:
        if self.ros_domain is None:
            return f"{self.prefix}/{TOPICS[name][0]}"
        return ros2_graph.data_key(self.ros_domain, self.ros_topic(name), TOPICS[name][1])

    def subtree(self, part: str) -> str:
        """Every key under <prefix>/<part> (a rig's, or the controller's)."""
        return f"{self.prefix}/{part}/**" if self.ros_domain is None else f"{self.ros_domain}/{self.prefix}/{part}/**"

    empty_frame = property(lambda self: self.key("empty_frame"))
    marker_pose = property(lambda self: self.key("marker_pose"))
    marker_twist = property(lambda self: self.key("marker_twist"))
    imu = property(lambda self: self.key("imu"))
    global_pose = property(lambda self: self.key("global_pose"))
    truth = property(lambda self: self.key("truth"))
    status = property(lambda self: self.key("status"))


def keys_of(hil: dict) -> Keys:
    """The keys a scenario's [hil] table gives (hil.zenoh_prefix, hil.ros2, hil.ros2_domain)."""
    return Keys(hil["zenoh_prefix"], hil["ros2_domain"] if hil["ros2"] == "rmw_zenoh" else None)


class Publishers:
    """A side's publishers of its topics, each put as its profile has it: a plain Zenoh put, or with
    hil.ros2 = "rmw_zenoh" an rmw_zenoh publisher's (its attachment, its liveliness token beside the
    node's); `close` undeclares them."""

    def __init__(self, session: zenoh.Session, keys: Keys, node: str, names, reads=()):
        """`node`: the ROS 2 node's name (rmw_zenoh); `reads`: the topics this side subscribes to,
        announced as its subscriptions there. A latched topic (LATCHED_TOPICS) keeps its last sample
        in a publication cache that late subscribers query (Zenoh's advanced publisher, which both
        rmw_zenoh's and zenoh-bridge-ros2dds's transient-local readers ask)."""
        self.node = None if keys.ros_domain is None else ros2_graph.Ros2Node(session, keys.ros_domain, node,
                                                                             f"/{keys.prefix}")
        # run.mcap's step topics are put from the record thread, off the control loop, a block at a time:
        # they wait for a slow link rather than drop (the record queue bounds the wait); a rig sample
        # that cannot go now is stale by the next, so those drop
        congestion = {name: zenoh.CongestionControl.BLOCK if name in STEP_TOPICS.values() else zenoh.CongestionControl.DROP
                      for name in names}
        if self.node is None:  # express: each sample goes out at once, not batched (they are small, latency counts)
            self.pubs = {name: ros2_graph.declare_latched(session, keys.key(name), LATCHED_SAMPLES) if name in LATCHED_TOPICS
                         else session.declare_publisher(keys.key(name), express=True, congestion_control=congestion[name])
                         for name in names}
        else:
            self.pubs = {name: self.node.publisher(keys.ros_topic(name), keys.ros_type(name), ros2_graph.Qos(
                transient_local=True, depth=LATCHED_SAMPLES) if name in LATCHED_TOPICS else ros2_graph.Qos(),
                congestion[name]) for name in names}
            for name in reads:
                self.node.subscription_token(keys.ros_topic(name), keys.ros_type(name))

    def close(self) -> None:
        if self.node is not None:
            self.node.undeclare()  # its publishers with it
            return
        for publisher in self.pubs.values():
            publisher.undeclare()


RIG_USER, BRIDGE_USER = "grapple-rig", "grapple-bridge"
ROS_USER = "grapple-ros"  # a gateway to a ROS 2 graph (zenoh-bridge-ros2dds): it reads, it publishes nothing of ours
RIG_USERS = (RIG_USER, BRIDGE_USER, ROS_USER)


@dataclass(frozen=True)
class SessionAuth:
    """Zenoh user/password authentication: who this session is, and the users it lets in."""

    user: str
    password: str
    dictionary_file: Path  # "user:password" lines of every process allowed on the rig's sessions


def rig_auth(key: bytes, role: str, folder: Path, ros_gateway: bool = True) -> SessionAuth:
    """Credentials derived from the rig key for `role` ("grapple-rig", "grapple-bridge" or the ROS 2
    gateway's "grapple-ros"), and the dictionary of all three, written (mode 600) into `folder` (which
    must be private: the key's): only holders of the rig key can open a session with the emulator or
    the bridge. Without `ros_gateway` (hil.ros2 = "off") the gateway's user is left out: no ROS 2
    gateway or rmw_zenoh node can log in."""
    if role not in RIG_USERS:
        raise ValueError(f"role must be one of {RIG_USERS}, got {role!r}")

    def password(user: str) -> str:
        return hmac.new(key, b"grapple zenoh " + user.encode(), hashlib.sha256).hexdigest()[:32]

    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    check_private_folder(folder, "the Zenoh user dictionary")
    dictionary = folder / "zenoh-users"
    fd, temporary = tempfile.mkstemp(dir=folder, prefix=".zenoh-users-")
    with os.fdopen(fd, "w") as f:
        f.write("".join(f"{user}:{password(user)}\n" for user in RIG_USERS if ros_gateway or user != ROS_USER))
    os.replace(temporary, dictionary)
    return SessionAuth(role, password(role), dictionary)


def role_access(prefix: str = DEFAULT_PREFIX, gateway_inputs: tuple[str, ...] = ()) -> dict:
    """Zenoh access control by authenticated user: a peer that logged in as the bridge may not publish
    the rig's keys (`<prefix>/rig/**`), one that logged in as the rig may not publish the controller's
    (`<prefix>/controller/**`), and the ROS 2 gateway neither: it reads the rig's outputs and the
    controller's status, and a ROS 2 domain behind it can inject no pose, truth or status. With
    `gateway_inputs` (hil.ros2_gateway_inputs: rig sensor topics that a ROS 2 node may publish, such as
    a vision node's marker pose), the gateway is denied every other rig topic instead of the whole
    subtree (Zenoh's deny outranks any allow, so the rule lists what stays denied; a key under the rig's
    prefix that is no rig topic is read by nobody). A session
    learns the user only of peers that connect to it (Zenoh's user/password is checked by the side
    that accepts), so the rules deny by role rather than allow by it; a peer without the dictionary's
    credentials cannot connect at all. Each rule holds for the rig's own keys and for the rmw_zenoh
    keys of any ROS 2 domain (`*/<prefix>/...`, Keys), and the controller's keys include the bridge's
    joint and planner topics."""

    def both_forms(*paths: str) -> list[str]:
        return [form for path in paths for form in (f"{prefix}/{path}", f"*/{prefix}/{path}")]

    controller = [TOPICS[name][0] for name in STEP_TOPICS.values()]
    unknown = set(gateway_inputs) - set(GATEWAY_INPUTS)
    if unknown:
        raise ValueError(f"gateway inputs must be rig sensor topics ({', '.join(GATEWAY_INPUTS)}), got {sorted(unknown)}")
    gateway_denied = both_forms(*(f"{TOPICS[name][0]}/**" for name in RIG_TOPICS if name not in gateway_inputs)) \
        if gateway_inputs else both_forms("rig/**")
    return {"enabled": True, "default_permission": "allow",
            "rules": [{"id": "rig-keys", "messages": ["put", "delete"], "flows": ["ingress"], "permission": "deny",
                       "key_exprs": both_forms("rig/**")},
                      {"id": "rig-keys-but-gateway-inputs", "messages": ["put", "delete"], "flows": ["ingress"],
                       "permission": "deny", "key_exprs": gateway_denied},
                      {"id": "controller-keys", "messages": ["put", "delete"], "flows": ["ingress"], "permission": "deny",
                       "key_exprs": both_forms("controller/**", *(f"{path}/**" for path in controller))}],
            "subjects": [{"id": "rig", "usernames": [RIG_USER]}, {"id": "bridge", "usernames": [BRIDGE_USER]},
                         {"id": "ros", "usernames": [ROS_USER]}],
            "policies": [{"rules": ["controller-keys"], "subjects": ["rig"]},
                         {"rules": ["rig-keys"], "subjects": ["bridge"]},
                         {"rules": ["rig-keys-but-gateway-inputs", "controller-keys"], "subjects": ["ros"]}]}


TX_QUEUE_BATCHES = 16  # Zenoh's data-priority transmit queue (see loopback_config)


def loopback_config(listen_port: int, connect_ports: tuple[int, ...] = (), mode: str = "peer",
                    auth: SessionAuth | None = None, prefix: str = DEFAULT_PREFIX,
                    gateway_inputs: tuple[str, ...] = ()) -> zenoh.Config:
    """Peer mode, multicast and gossip scouting off, explicit loopback listen and connect endpoints;
    with `auth`, user/password authentication of every link and, between peers, access control by
    role (`role_access`, with the topics a ROS 2 gateway may publish)."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{listen_port}"]))
    config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{p}" for p in connect_ports]))
    # room for a tick's samples (up to 6 express puts, a batch each) while the transmit thread waits for
    # a CPU: with Zenoh's default of 2 batches the third put waits for it, and a rig topic (congestion
    # control DROP) drops after wait_before_drop (1 ms) on a loaded machine; batches are allocated lazily
    config.insert_json5("transport/link/tx/queue/size/data", str(TX_QUEUE_BATCHES))
    if auth is not None:
        config.insert_json5("transport/auth/usrpwd", json.dumps(
            {"user": auth.user, "password": auth.password, "dictionary_file": str(auth.dictionary_file)}))
        if mode == "peer":
            config.insert_json5("access_control", json.dumps(role_access(prefix, gateway_inputs)))
    return config


def router_config(router: str, listen_port: int, auth: SessionAuth | None = None) -> zenoh.Config:
    """Client of a Zenoh router at `router` (an endpoint such as tcp/127.0.0.1:7447), no scouting; the
    router must know the rig's users (its own usrpwd dictionary) when `auth` is given, and applies the
    access control by role itself (`role_access` is the block for its config)."""
    config = loopback_config(listen_port, mode="client", auth=auth)
    config.insert_json5("connect/endpoints", json.dumps([router]))
    config.insert_json5("listen/endpoints", "[]")
    return config


def gateway_config(key: bytes, folder: Path, rig_ports: tuple[int, ...], prefix: str = DEFAULT_PREFIX,
                   inputs: tuple[str, ...] = (), dds_domain: int = 0) -> dict:
    """A Zenoh configuration (as JSON) for a ROS 2 gateway such as zenoh-bridge-ros2dds: a loopback peer
    without scouting that connects to the rig's sessions (`rig_ports`) as user grapple-ros, whose
    access control (`role_access`) lets it read everything under `prefix` and publish only `inputs`
    of it. Its `plugins.ros2dds` section (zenoh-plugin-ros2dds, on DDS domain `dds_domain`) routes the
    same way on its own: only ROS 2 subscribers of the rig's and the controller's topics are served,
    and only ROS 2 publishers of `inputs` are heard."""
    auth = rig_auth(key, ROS_USER, folder)
    keys = Keys(prefix)
    outputs = [re.escape(keys.ros_topic(name)) for name in TOPICS]
    heard = [re.escape(keys.ros_topic(name)) for name in inputs]
    return {"mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "listen": {"endpoints": []}, "connect": {"endpoints": [f"tcp/127.0.0.1:{p}" for p in rig_ports]},
            "transport": {"auth": {"usrpwd": {"user": auth.user, "password": auth.password}}},
            "plugins": {"ros2dds": {"domain": dds_domain, "namespace": "/", "nodename": "grapple_gateway",
                                    "allow": {"subscribers": outputs, "publishers": heard or [NOTHING_HEARD],
                                              "service_servers": [NOTHING_HEARD], "service_clients": [NOTHING_HEARD],
                                              "action_servers": [NOTHING_HEARD], "action_clients": [NOTHING_HEARD]}}}}


def check_credentials(config: zenoh.Config, path: Path) -> bool:
    """Whether a Zenoh config file authenticates its sessions; its password and user dictionary,
    when it names them, must be private (can_link.read_private_file), else KeyFileError."""
    usrpwd = json.loads(config.get_json("transport/auth/usrpwd")) or {}
    if usrpwd.get("password"):
        read_private_file(Path(path), "the Zenoh config (it holds a password)")
    if usrpwd.get("dictionary_file"):
        read_private_file(Path(usrpwd["dictionary_file"]), "the Zenoh user dictionary")
    return bool(usrpwd.get("user"))


def load_config(path: str | Path | None, default: zenoh.Config) -> zenoh.Config:
    """A Zenoh config file (JSON5) when given, else the default; ValueError naming the file and the
    problem when it is missing or Zenoh cannot read it."""
    if path is None:
        return default
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no Zenoh config file {path}")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        where_in_zenoh = re.compile(r"\s+at \S+\.rs:\d+\.?\s*$")  # the Rust source line: of no use to the reader
        raise ValueError(f"Zenoh config {path} is not valid:\n{where_in_zenoh.sub('', str(exc))}") from exc


def open_session(config: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise ConnectionError(f"cannot open a Zenoh session: {exc}") from exc


# --- CDR payloads ------------------------------------------------------------------------------
@cache
def typestore():
    return get_typestore(Stores.ROS2_HUMBLE)


def _types():
    return typestore().types


def make_serializers() -> None:
    """rosbags makes a message type's serializer on its first use (2-6 ms each on these machines, the
    store's first 60 ms): each type a loop puts is made here, before the loop, so no tick pays for it.
    Made in the loop, they cost the rig emulator 12 ms in its first tick (the first truth record) and
    13 ms in the tick of its first camera frame: six periods at 500 Hz."""
    zeros, unit = np.zeros(3), (0.0, 0.0, 0.0, 1.0)
    encode_pose(0.0, CAMERA_FRAME, zeros, unit)  # the payloads are thrown away: the serializers were wanted
    encode_twist(0.0, CAMERA_FRAME, zeros, zeros)
    encode_imu(0.0, unit, zeros)
    encode_header(0.0, CAMERA_FRAME)
    encode_status("grapple", 0, "", {"t": 0.0})


def _header(stamp: float, frame_id: str):
    t = _types()
    sec = int(np.floor(stamp))
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((stamp - sec) * 1e9)) % 1_000_000_000),
                                     frame_id=frame_id)


def _stamp(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _vec(values):
    return _types()["geometry_msgs/msg/Vector3"](x=float(values[0]), y=float(values[1]), z=float(values[2]))


def _quat(values):
    return _types()["geometry_msgs/msg/Quaternion"](x=float(values[0]), y=float(values[1]), z=float(values[2]),
                                                    w=float(values[3]))


def encode_header(stamp: float, frame_id: str) -> bytes:
    return bytes(typestore().serialize_cdr(_header(stamp, frame_id), "std_msgs/msg/Header"))


# The bridge reads a camera frame and a gyro sample every cycle: their fixed layouts are read straight
# from the bytes when the payload is little-endian CDR and exactly that layout (rosbags writes them so);
# anything else goes to rosbags. tests/test_bus_adapters.py holds the two to the same answers.
_CDR_LE = b"\x00\x01\x00\x00"
_HEADER = struct.Struct("<iII")  # stamp (sec, nanosec), frame id's length with its NUL
_DOUBLES = {n: struct.Struct(f"<{n}d") for n in (6, 7, 37)}


def _fixed_layout(data: bytes, doubles: int) -> tuple[float, str, tuple] | None:
    """(stamp, frame id, the doubles after the header) of a little-endian CDR message that is a header
    and `doubles` doubles, exactly; None for any other payload."""
    if len(data) < 16 or data[:4] != _CDR_LE:
        return None
    sec, nanosec, length = _HEADER.unpack_from(data, 4)
    end = 16 + length
    body = 4 + ((end - 4 + 7) & ~7)  # CDR aligns a double to 8 bytes after the encapsulation header
    if length < 1 or len(data) != (end if doubles == 0 else body + 8 * doubles) or data[end - 1] != 0:
        return None
    try:
        frame_id = data[16:end - 1].decode()
    except UnicodeDecodeError:
        return None
    return sec + nanosec * 1e-9, frame_id, _DOUBLES[doubles].unpack_from(data, body) if doubles else ()


def decode_header(data: bytes) -> tuple[float, str]:
    if (fixed := _fixed_layout(data, 0)) is not None:
        return fixed[0], fixed[1]
    msg = typestore().deserialize_cdr(data, "std_msgs/msg/Header")
    return _stamp(msg), msg.frame_id


def encode_pose(stamp: float, frame_id: str, position, quat_xyzw) -> bytes:
    t = _types()
    pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=float(position[0]), y=float(position[1]),
                                                                             z=float(position[2])),
                                       orientation=_quat(quat_xyzw))
    return bytes(typestore().serialize_cdr(t["geometry_msgs/msg/PoseStamped"](header=_header(stamp, frame_id), pose=pose),
                                     "geometry_msgs/msg/PoseStamped"))


def decode_pose(data: bytes) -> tuple[float, str, np.ndarray, np.ndarray]:
    if (fixed := _fixed_layout(data, 7)) is not None:  # position, orientation
        stamp, frame_id, v = fixed
        return stamp, frame_id, np.array(v[:3]), np.array(v[3:])
    msg = typestore().deserialize_cdr(data, "geometry_msgs/msg/PoseStamped")
    p, q = msg.pose.position, msg.pose.orientation
    return _stamp(msg.header), msg.header.frame_id, np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w])


def encode_twist(stamp: float, frame_id: str, linear, angular) -> bytes:
    t = _types()
    twist = t["geometry_msgs/msg/Twist"](linear=_vec(linear), angular=_vec(angular))
    return bytes(typestore().serialize_cdr(t["geometry_msgs/msg/TwistStamped"](header=_header(stamp, frame_id), twist=twist),
                                     "geometry_msgs/msg/TwistStamped"))


def decode_twist(data: bytes) -> tuple[float, str, np.ndarray, np.ndarray]:
    if (fixed := _fixed_layout(data, 6)) is not None:  # linear, angular
        stamp, frame_id, v = fixed
        return stamp, frame_id, np.array(v[:3]), np.array(v[3:])
    msg = typestore().deserialize_cdr(data, "geometry_msgs/msg/TwistStamped")
    v, w = msg.twist.linear, msg.twist.angular
    return _stamp(msg.header), msg.header.frame_id, np.array([v.x, v.y, v.z]), np.array([w.x, w.y, w.z])


def encode_imu(stamp: float, quat_xyzw, omega) -> bytes:
    t = _types()
    unknown = np.zeros(9)
    unknown[0] = -1.0  # ROS convention: covariance[0] = -1 marks a field as not provided (acceleration)
    msg = t["sensor_msgs/msg/Imu"](header=_header(stamp, BASE_FRAME), orientation=_quat(quat_xyzw),
                                   orientation_covariance=np.zeros(9), angular_velocity=_vec(omega),
                                   angular_velocity_covariance=np.zeros(9), linear_acceleration=_vec((0, 0, 0)),
                                   linear_acceleration_covariance=unknown)
    return bytes(typestore().serialize_cdr(msg, "sensor_msgs/msg/Imu"))


def decode_imu(data: bytes) -> tuple[float, np.ndarray, np.ndarray]:
    if (fixed := _fixed_layout(data, 37)) is not None:  # orientation, its covariance, angular velocity, ...
        stamp, _, v = fixed
        return stamp, np.array(v[:4]), np.array(v[13:16])
    msg = typestore().deserialize_cdr(data, "sensor_msgs/msg/Imu")
    q, w = msg.orientation, msg.angular_velocity
    return _stamp(msg.header), np.array([q.x, q.y, q.z, q.w]), np.array([w.x, w.y, w.z])


def encode_string(text: str) -> bytes:
    return bytes(typestore().serialize_cdr(_types()["std_msgs/msg/String"](data=text), "std_msgs/msg/String"))


def encode_static_transform(parent: str, child: str, translation, quat_xyzw) -> bytes:
    """A tf2 static transform (child in parent), stamped 0 as static transforms are."""
    t = _types()
    transform = t["geometry_msgs/msg/TransformStamped"](
        header=_header(0.0, parent), child_frame_id=child,
        transform=t["geometry_msgs/msg/Transform"](translation=_vec(translation), rotation=_quat(quat_xyzw)))
    return bytes(typestore().serialize_cdr(t["tf2_msgs/msg/TFMessage"](transforms=[transform]), "tf2_msgs/msg/TFMessage"))


def encode_status(name: str, level: int, message: str, values: dict[str, object]) -> bytes:
    t = _types()
    kv = [t["diagnostic_msgs/msg/KeyValue"](key=k, value=json.dumps(v)) for k, v in values.items()]
    msg = t["diagnostic_msgs/msg/DiagnosticStatus"](level=level, name=name, message=message,
                                                    hardware_id="grapple", values=kv)
    return bytes(typestore().serialize_cdr(msg, "diagnostic_msgs/msg/DiagnosticStatus"))


def decode_status(data: bytes) -> tuple[str, int, str, dict]:
    msg = typestore().deserialize_cdr(data, "diagnostic_msgs/msg/DiagnosticStatus")
    return msg.name, int(msg.level), msg.message, {kv.key: json.loads(kv.value) for kv in msg.values}


class RigPublishers:
    """The rig's cameras, gyro and ground truth as Zenoh publishers, and the bridge's status subscribed
    (the rig's side of the pose source, bus_adapters/zenoh_poses.py); `stack` undeclares them.

    Each sensor sample is encoded when it is given and put at the next `send_prepared`: the rig's tick
    sends what its instant measured at once, the encoding done before it."""

    def __init__(self, session: zenoh.Session, keys: Keys, stack):
        self.keys = keys
        publishers = Publishers(session, keys, "rig_emulator", RIG_TOPICS, reads=("status",))
        stack.callback(publishers.close)
        self.pubs = publishers.pubs
        make_serializers()
        self.bridge_finished = False
        self._prepared: list[tuple[zenoh.Publisher, bytes]] = []
        status = session.declare_subscriber(keys.status, self._on_status)
        stack.callback(status.undeclare)

    def _on_status(self, sample) -> None:
        try:
            self.bridge_finished = bool(decode_status(sample.payload.to_bytes())[3].get("finished"))
        except Exception:  # a status payload we cannot read does not end the run
            pass

    def describe(self) -> str:
        return f"Zenoh prefix {self.keys.prefix}"

    def send_prepared(self) -> None:
        """Put every sample given since the last call, in the order given."""
        prepared, self._prepared = self._prepared, []
        for publisher, payload in prepared:
            publisher.put(payload)
        # Zenoh's transmit thread runs at the loop's own priority (SCHED_FIFO does not time-slice equal
        # priorities): without this, the samples leave only when the loop next blocks, after its physics
        os.sched_yield()

    def marker_pose(self, stamp: float, position: np.ndarray, quat: np.ndarray) -> None:
        self._prepared.append((self.pubs["marker_pose"], encode_pose(stamp, CAMERA_FRAME, position, quat)))

    def marker_twist(self, stamp: float, velocity: np.ndarray, omega: np.ndarray) -> None:
        self._prepared.append((self.pubs["marker_twist"], encode_twist(stamp, CAMERA_FRAME, velocity, omega)))

    def empty_frame(self, stamp: float) -> None:
        self._prepared.append((self.pubs["empty_frame"], encode_header(stamp, CAMERA_FRAME)))

    def imu(self, stamp: float, quat: np.ndarray, omega: np.ndarray) -> None:
        self._prepared.append((self.pubs["imu"], encode_imu(stamp, quat, omega)))

    def global_pose(self, stamp: float, position: np.ndarray, quat: np.ndarray) -> None:
        self._prepared.append((self.pubs["global_pose"], encode_pose(stamp, BASE_FRAME, position, quat)))

    def truth(self, message: str, record: dict) -> None:
        """Put at once: the truth is no measurement of a tick's instant, and decoding it would load the
        bridge in the window where it takes the tick's samples and states."""
        self.pubs["truth"].put(encode_status("rig_emulator", 0, message, record))
