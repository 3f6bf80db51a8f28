"""The bridge path of docs/ros2.md (hil.ros2 = "bridge"): the gateway config that `grapple rig-key
--ros-gateway-config` writes, run by eclipse-zenoh's ROS 2 / DDS plugin (zenoh-bridge-ros2dds, or
tests/ros2dds_gateway, the same plugin in a Zenoh runtime), between the rig's authenticated Zenoh
sessions and a Cyclone DDS participant that is a ROS 2 node (ROS 2 type names, its entities announced
on ros_discovery_info). Everything on loopback: DDS without multicast, unicast discovery on 127.0.0.1."""

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import make_idl_struct
from cyclonedds.idl.types import array, float64, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from bus_adapters import zenoh_topics as zt
from tests.system_tools import require_program

ROOT = Path(__file__).resolve().parents[1]
DOMAIN = 61  # a DDS domain of this test's own
CYCLONE_LOOPBACK = """<CycloneDDS><Domain id="any"><General><Interfaces><NetworkInterface address="127.0.0.1"/>
</Interfaces><AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>
<MaxAutoParticipantIndex>20</MaxAutoParticipantIndex><Peers><Peer address="127.0.0.1"/></Peers></Discovery></Domain>
</CycloneDDS>"""
INSTALL = ("cargo install --path tests/ros2dds_gateway (with LIBCLANG_PATH and BINDGEN_EXTRA_CLANG_ARGS as .ci/run sets "
           "them), or put eclipse-zenoh's zenoh-bridge-ros2dds on PATH")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ros(name: str, package: str, fields: dict):
    """A ROS 2 message as a Cyclone DDS type, named as ROS 2 names it on DDS."""
    return make_idl_struct(name, f"{package}::msg::dds_::{name}_", fields)


XYZ = {"x": float64, "y": float64, "z": float64}
Time = _ros("Time", "builtin_interfaces", {"sec": int32, "nanosec": uint32})
Header = _ros("Header", "std_msgs", {"stamp": Time, "frame_id": str})
Vector3, Point = _ros("Vector3", "geometry_msgs", XYZ), _ros("Point", "geometry_msgs", XYZ)
Quaternion = _ros("Quaternion", "geometry_msgs", XYZ | {"w": float64})
Pose = _ros("Pose", "geometry_msgs", {"position": Point, "orientation": Quaternion})
PoseStamped = _ros("PoseStamped", "geometry_msgs", {"header": Header, "pose": Pose})
COVARIANCE = array[float64, 9]
Imu = _ros("Imu", "sensor_msgs", {"header": Header, "orientation": Quaternion, "orientation_covariance": COVARIANCE,
                                  "angular_velocity": Vector3, "angular_velocity_covariance": COVARIANCE,
                                  "linear_acceleration": Vector3, "linear_acceleration_covariance": COVARIANCE})
# what rmw_cyclonedds announces on ros_discovery_info (rmw_dds_common, Iron and later: 16-byte GIDs)
Gid = _ros("Gid", "rmw_dds_common", {"data": array[uint8, 16]})
NodeEntitiesInfo = _ros("NodeEntitiesInfo", "rmw_dds_common", {"node_namespace": str, "node_name": str,
                                                              "reader_gid_seq": sequence[Gid], "writer_gid_seq": sequence[Gid]})
ParticipantEntitiesInfo = _ros("ParticipantEntitiesInfo", "rmw_dds_common",
                               {"gid": Gid, "node_entities_info_seq": sequence[NodeEntitiesInfo]})


class RosNode:
    """A ROS 2 node on DDS, as rmw_cyclonedds makes one: a reader and a writer per topic (rt/<topic>),
    announced with the participant's GID on ros_discovery_info (transient local), which is how
    zenoh-plugin-ros2dds tells ROS 2 nodes from other DDS entities."""

    def __init__(self, name: str, topics: dict[str, type]):
        self.participant = DomainParticipant(DOMAIN)
        self.readers, self.writers = {}, {}
        for topic, kind in topics.items():
            dds_topic = Topic(self.participant, "rt" + topic, kind)
            self.readers[topic], self.writers[topic] = DataReader(self.participant, dds_topic), DataWriter(self.participant, dds_topic)
        latched = Qos(Policy.Reliability.Reliable(0), Policy.Durability.TransientLocal, Policy.History.KeepLast(1))
        info = Topic(self.participant, "ros_discovery_info", ParticipantEntitiesInfo, qos=latched)
        self._info = DataWriter(self.participant, info, qos=latched)
        def gid(entity) -> Gid:  # a ROS 2 GID is the entity's DDS GUID
            return Gid(list(entity.guid.bytes))

        self._info.write(ParticipantEntitiesInfo(gid(self.participant), [NodeEntitiesInfo(
            "/", name, [gid(r) for r in self.readers.values()], [gid(w) for w in self.writers.values()])]))

    def take(self, topic: str) -> list:
        return list(self.readers[topic].take(N=100))


@pytest.fixture
def gateway_program() -> str:
    return require_program("zenoh-bridge-ros2dds", "grapple-ros2dds-gateway", install=INSTALL)


def test_the_gateway_config_routes_the_rigs_outputs_to_ros_2_and_lets_only_the_marker_pose_in(
        tmp_path, gateway_program, monkeypatch):
    """`grapple rig-key --ros-gateway-config` for a scenario with hil.ros2_gateway_inputs =
    ["marker_pose"], run by the real plugin: a ROS 2 node on DDS gets the rig's marker pose and gyro
    as published on Zenoh, and its own marker pose reaches the bridge's inbox; its gyro does not (the
    config's allow-lists hear no other publisher, and the rig's access control denies the gateway's
    user every other rig topic)."""
    from bus_adapters.can_link import load_or_create_key
    from grapple.cli.main import main

    cyclone = tmp_path / "cyclone.xml"
    cyclone.write_text(CYCLONE_LOOPBACK)
    monkeypatch.setenv("CYCLONEDDS_URI", f"file://{cyclone}")
    keys_folder = tmp_path / "keys"
    key = load_or_create_key(keys_folder / "rig.key", create=True)
    rig_port, bridge_port = _free_port(), _free_port()
    scenario = tmp_path / "scenario.toml"
    scenario.write_text((ROOT / "hil_scenarios" / "paper_exp4_moving_target.toml").read_text() + (
        f'\n[hil]\nzenoh_emulator_port = {rig_port}\nzenoh_bridge_port = {bridge_port}\nros2_domain = {DOMAIN}\n'
        'ros2_gateway_inputs = ["marker_pose"]\n'))
    config_file = tmp_path / "gateway.json5"
    assert main(["rig-key", "--key", str(keys_folder / "rig.key"), "--ros-gateway-config", str(config_file),
                 "--scenario", str(scenario)]) == 0
    allow = json.loads(config_file.read_text())["plugins"]["ros2dds"]["allow"]
    assert allow["publishers"] == ["/grapple/rig/hand_eye/marker_pose"]

    keys, inputs = zt.Keys(), ("marker_pose",)
    rig = zt.open_session(zt.loopback_config(rig_port, auth=zt.rig_auth(key, zt.RIG_USER, keys_folder), gateway_inputs=inputs))
    bridge = zt.open_session(zt.loopback_config(bridge_port, (rig_port,), auth=zt.rig_auth(key, zt.BRIDGE_USER, keys_folder),
                                                gateway_inputs=inputs))
    heard = {"marker_pose": [], "imu": []}  # by the bridge's session, from anyone
    subs = [bridge.declare_subscriber(keys.key(name), lambda s, name=name: heard[name].append(s.payload.to_bytes()))
            for name in heard]
    gateway = subprocess.Popen([gateway_program, "-c", str(config_file)], env=dict(os.environ, ROS_DISTRO="jazzy"),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    topics = {keys.ros_topic("marker_pose"): PoseStamped, keys.ros_topic("imu"): Imu}
    node = None
    try:
        node = RosNode("vision", topics)
        pose_pub, imu_pub = rig.declare_publisher(keys.marker_pose), rig.declare_publisher(keys.imu)
        out: dict[str, list] = {topic: [] for topic in topics}
        deadline = time.monotonic() + 30
        while not all(out.values()) and time.monotonic() < deadline:  # until the routes are up
            pose_pub.put(zt.encode_pose(100.25, zt.CAMERA_FRAME, [0.1, 0.2, 0.3], [0, 0, 0.6, 0.8]))
            imu_pub.put(zt.encode_imu(100.5, [0, 0, 0, 1], [0.0, 0.0, 0.125]))
            time.sleep(0.1)
            for topic in topics:
                out[topic] += node.take(topic)
        pose, imu = out[keys.ros_topic("marker_pose")], out[keys.ros_topic("imu")]
        assert pose and imu, (len(pose), len(imu), gateway.poll())
        assert (pose[0].header.stamp.sec, pose[0].header.stamp.nanosec, pose[0].header.frame_id) == (100, 250_000_000,
                                                                                                     zt.CAMERA_FRAME)
        assert (pose[0].pose.position.y, pose[0].pose.orientation.w) == (0.2, 0.8)
        assert imu[0].angular_velocity.z == 0.125

        ros_pose = PoseStamped(Header(Time(7, 0), zt.CAMERA_FRAME), Pose(Point(0.0, 0.05, 0.75), Quaternion(0.0, 0.0, 0.0, 1.0)))
        ros_imu = Imu(Header(Time(7, 0), zt.BASE_FRAME), Quaternion(0.0, 0.0, 0.0, 1.0), [0.0] * 9, Vector3(0.0, 0.0, 9.75),
                      [0.0] * 9, Vector3(0.0, 0.0, 0.0), [0.0] * 9)
        def from_ros(name: str) -> list:  # what the bridge heard that the ROS 2 node wrote (its stamp, 7 s)
            decode = zt.decode_pose if name == "marker_pose" else zt.decode_imu
            return [decoded for decoded in map(decode, heard[name]) if decoded[0] == 7.0]

        deadline = time.monotonic() + 20
        while not from_ros("marker_pose") and time.monotonic() < deadline:
            node.writers[keys.ros_topic("marker_pose")].write(ros_pose)
            node.writers[keys.ros_topic("imu")].write(ros_imu)
            time.sleep(0.1)
        for _ in range(10):  # the gyro, given every chance
            node.writers[keys.ros_topic("imu")].write(ros_imu)
            time.sleep(0.05)
        time.sleep(0.5)
        poses = from_ros("marker_pose")
        assert poses, gateway.poll()
        assert poses[0][1] == zt.CAMERA_FRAME and list(poses[0][2]) == [0.0, 0.05, 0.75]
        assert from_ros("imu") == [] and heard["imu"]  # the rig's gyro is heard, none from ROS 2
    finally:
        if gateway.poll() is None:
            os.kill(gateway.pid, signal.SIGTERM)
            try:
                gateway.wait(10)
            except subprocess.TimeoutExpired:
                os.kill(gateway.pid, signal.SIGKILL)
                gateway.wait()
        for sub in subs:
            sub.undeclare()
        for session in (bridge, rig):
            session.close()
        del node
