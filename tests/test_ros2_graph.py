"""The rig's topics as rmw_zenoh has them (bus_adapters/ros2_graph.py, hil.ros2 = "rmw_zenoh"): keys,
type hashes, attachments and liveliness tokens against rmw_zenoh's design and known values, a
subscriber and a publisher written here from that design (not from our module) on real Zenoh
sessions, and what our side does with samples that lack or garble the attachment."""

from __future__ import annotations

import socket
import struct
import time

import pytest
import xxhash

from bus_adapters import ros2_graph
from bus_adapters import zenoh_topics as zt
from tests.busy_machine import busy_cpus

DOMAIN = 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_keys_and_type_hashes_are_the_ones_ros_2_nodes_use():
    """Known values: std_msgs/String's RIHS01 hash as ROS 2 Jazzy prints it, and those of the rig's
    pose and joint types; a data key as rmw_zenoh's design gives it for /chatter."""
    assert ros2_graph.data_key(0, "/chatter", "std_msgs/msg/String") == (
        "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
    assert ros2_graph.type_hash("geometry_msgs/msg/PoseStamped") == (
        "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8")
    assert ros2_graph.type_hash("sensor_msgs/msg/JointState") == (
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e")
    keys = zt.Keys("grapple", DOMAIN)
    assert keys.marker_pose == (f"{DOMAIN}/grapple/rig/hand_eye/marker_pose/geometry_msgs::msg::dds_::PoseStamped_/"
                                "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8")
    assert zt.Keys("grapple").marker_pose == "grapple/rig/hand_eye/marker_pose"  # hil.ros2 = "bridge": as before
    # rmw_zenoh's QoS rendering: its defaults left empty (reliable, volatile, keep-last, depth 42)
    assert ros2_graph.Qos().keyexpr() == "::,10:,:,:,,"
    assert ros2_graph.Qos(depth=42).keyexpr() == "::,:,:,:,,"
    assert ros2_graph.Qos(best_effort=True, transient_local=True, depth=1).keyexpr() == "2:1:,1:,:,:,,"


def test_the_attachment_is_rmw_zenohs_33_bytes():
    gid = bytes(range(16))
    data = ros2_graph.attachment(7, 1_700_000_000_123_456_789, gid)
    assert data == (7).to_bytes(8, "little") + (1_700_000_000_123_456_789).to_bytes(8, "little") + b"\x10" + gid
    assert ros2_graph.parse_attachment(data) == ros2_graph.SampleInfo(7, 1_700_000_000_123_456_789, gid)
    for bad in (data[:-1], data + b"\x00", data[:16] + b"\x0f" + gid, (0).to_bytes(8, "little") + data[8:], b""):
        assert ros2_graph.parse_attachment(bad) is None
    key = "@ros2_lv/0/abc/0/1/MP/%/%/node/%chatter/std_msgs::msg::dds_::String_/RIHS01_x/::,10:,:,:,,"
    assert ros2_graph.gid(key) == xxhash.xxh3_128(key.encode()).digest()[::-1]  # XXH3-128, its low half first


def _pair():
    """Two loopback peers, connected, without authentication (the design's own checks are under test)."""
    port = _free_port()
    a = zt.open_session(zt.loopback_config(port))
    b = zt.open_session(zt.loopback_config(_free_port(), (port,)))
    return a, b


def _tokens(session, domain: int, expected: int, timeout_s: float = 5.0) -> list[str]:
    """The domain's liveliness tokens, asked until `expected` of them are there (or the time is up):
    the peers' declarations reach the other session one by one."""
    deadline = time.monotonic() + timeout_s
    while True:
        found = [str(reply.ok.key_expr) for reply in session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=1.0)
                 if reply.ok is not None]
        if len(found) >= expected or time.monotonic() > deadline:
            return found
        time.sleep(0.1)


def _publish_ticks(sensors, ticks: int) -> None:
    """`ticks` of the rig's samples 10 ms apart, each tick's put at once as the emulator puts them."""
    for k in range(ticks):
        now = time.time()
        sensors.marker_pose(now, [0.1, 0.0, 0.5], [0, 0, 0, 1])
        sensors.marker_twist(now, [0.0, 0.0, 0.0], [0, 0, 0])
        sensors.empty_frame(now)
        sensors.imu(now, [0, 0, 0, 1], [0, 0, 0.1])
        sensors.global_pose(now, [1.5, 0, 0], [0, 0, 0, 1])
        sensors.send_prepared()
        sensors.truth("truth", {"k": k})
        time.sleep(0.01)


def test_a_subscriber_written_from_the_design_finds_and_reads_every_rig_topic():
    """The rig's side (RigPublishers, rmw_zenoh keys): the design subscriber discovers the node and its
    publishers from the liveliness tokens alone, builds each data key from a token's fields, and gets
    every sample with an attachment: numbered in publication order, stamped now, under the GID the
    design derives from the token."""
    import contextlib

    rig, ros = _pair()
    stack = contextlib.ExitStack()
    try:
        sensors = zt.RigPublishers(rig, zt.Keys("grapple", DOMAIN), stack)
        tokens = _tokens(ros, DOMAIN, expected=1 + len(zt.RIG_TOPICS) + 1)  # the node, its publishers, its subscription
        fields = [t.split("/") for t in tokens]
        zid = str(rig.zid())
        nodes = [f for f in fields if f[5] == "NN"]
        assert [(f[2], f[6], f[7], f[8]) for f in nodes] == [(zid, "%", "%grapple", "rig_emulator")]
        publishers = {f[9].replace("%", "/"): f for f in fields if f[5] == "MP"}
        assert set(publishers) == {f"/grapple/{zt.TOPICS[name][0]}" for name in zt.RIG_TOPICS}
        assert all(f[3] == nodes[0][3] != f[4] for f in publishers.values())  # the node's, each its own entity
        subscriptions = {f[9].replace("%", "/") for f in fields if f[5] == "MS"}
        assert subscriptions == {"/grapple/controller/status"}
        got: dict[str, list] = {topic: [] for topic in publishers}
        subs = [ros.declare_subscriber(f"{DOMAIN}/{topic.strip('/')}/{f[10]}/{f[11]}",
                                       lambda s, topic=topic: got[topic].append((s.payload.to_bytes(), s.attachment)))
                for topic, f in publishers.items()]
        time.sleep(0.5)
        with busy_cpus(2):  # the rig's machine loaded: no sample may drop for it
            _publish_ticks(sensors, 20)
        time.sleep(0.5)
        store = zt.typestore()
        for topic, f in publishers.items():
            samples = got[topic]
            # none dropped, though the rig's topics are congestion control DROP: the transmit queue holds
            # a tick's samples while Zenoh's thread waits for a CPU (zt.TX_QUEUE_BATCHES)
            assert len(samples) == 20, (topic, len(samples))
            token = "/".join(f)
            for sequence_expected, (payload, attached) in enumerate(samples, start=1):
                raw = attached.to_bytes()
                sequence, stamp_ns, length = struct.unpack_from("<qqB", raw)
                assert (len(raw), length, sequence) == (33, 16, sequence_expected), (topic, sequence)
                assert abs(stamp_ns / 1e9 - time.time()) < 10
                assert raw[17:] == xxhash.xxh3_128(token.encode()).digest()[::-1]
                ros_type = zt.TOPICS[next(k for k, v in zt.TOPICS.items() if f"/grapple/{v[0]}" == topic)][1]
                assert f[10] == ros2_graph.dds_type(ros_type)
                store.deserialize_cdr(payload, ros_type)  # the payload is the type the token names
        for sub in subs:
            sub.undeclare()
    finally:
        stack.close()
        ros.close()
        rig.close()


@pytest.mark.parametrize("require", [False, True], ids=["attachment-optional", "attachment-required"])
def test_our_side_takes_an_rmw_zenoh_publishers_samples_and_refuses_a_garbled_attachment(require):
    """The bridge's inbox on rmw_zenoh keys: a gyro sample published as the design says (attachment
    and all) is taken; one with a garbled attachment is counted and dropped; one with none is taken
    from a plain Zenoh publisher unless hil.ros2_require_attachment says otherwise."""
    from bus_adapters.bridge_io import PoseInbox

    rig, bridge = _pair()
    keys = zt.Keys("grapple", DOMAIN)
    inbox = PoseInbox(bridge, keys, require_attachment=require)
    try:
        imu = rig.declare_publisher(keys.imu)
        gid = bytes(16)

        def put(attachment: bytes | None) -> None:
            payload = zt.encode_imu(time.time(), [0, 0, 0, 1], [0, 0, 0.1])
            imu.put(payload) if attachment is None else imu.put(payload, attachment=attachment)
            time.sleep(0.05)

        deadline = time.monotonic() + 5
        sequence = 1
        while inbox.counters.imu == 0 and time.monotonic() < deadline:  # until the route is up
            put(struct.pack("<qqB16s", sequence, time.time_ns(), 16, gid))
            sequence += 1
        assert inbox.counters.imu >= 1
        taken = inbox.counters.imu
        put(b"\x01\x02\x03")
        put(struct.pack("<qqB16s", 5, time.time_ns(), 15, gid))
        assert inbox.counters.bad_attachment == 2 and inbox.counters.imu == taken
        put(None)
        assert inbox.counters.imu == taken + (0 if require else 1)
        assert inbox.counters.bad_attachment == 2 + (1 if require else 0)
    finally:
        inbox.close()
        bridge.close()
        rig.close()


@pytest.mark.parametrize("ros_domain", [None, DOMAIN], ids=["bridge-keys", "rmw_zenoh-keys"])
def test_a_viewer_that_joins_late_still_gets_the_latched_models_and_camera_mount(ros_domain):
    """The bridge's latched topics (robot and target descriptions, the camera's static transform) are
    published once, before any viewer exists; a transient-local reader that connects afterwards (a
    Zenoh advanced subscriber asking for history, as rmw_zenoh's and zenoh-bridge-ros2dds's do) gets
    each from the publication cache, with its attachment on rmw_zenoh keys."""
    import zenoh.ext

    from bus_adapters.bridge_io import PoseInbox

    port = _free_port()
    bridge = zt.open_session(zt.loopback_config(port))
    keys = zt.Keys("grapple", ros_domain)
    inbox = PoseInbox(bridge, keys)
    viewer = None
    try:
        inbox.publish_latched("<robot name='arm'/>", "<robot name='target'/>",
                              ("ee", zt.CAMERA_FRAME, (0.0, 0.085, 0.03), (0.5, -0.5, 0.5, 0.5)))
        time.sleep(0.3)
        viewer = zt.open_session(zt.loopback_config(_free_port(), (port,)))
        got: dict[str, list] = {name: [] for name in zt.LATCHED_TOPICS}
        subs = [zenoh.ext.declare_advanced_subscriber(
            viewer, keys.key(name), lambda s, name=name: got[name].append((s.payload.to_bytes(), s.attachment)),
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True)) for name in zt.LATCHED_TOPICS]
        deadline = time.monotonic() + 5
        while not all(got.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        store = zt.typestore()
        assert [len(got[name]) for name in zt.LATCHED_TOPICS] == [1, 1, 1], got
        assert store.deserialize_cdr(got["robot_description"][0][0], "std_msgs/msg/String").data == "<robot name='arm'/>"
        tf = store.deserialize_cdr(got["tf_static"][0][0], "tf2_msgs/msg/TFMessage").transforms[0]
        assert (tf.header.frame_id, tf.child_frame_id, tf.transform.translation.y) == ("ee", zt.CAMERA_FRAME, 0.085)
        for [(_, attached)] in got.values():
            assert (attached is None) == (ros_domain is None)
            assert attached is None or ros2_graph.parse_attachment(attached.to_bytes()).sequence == 1
        for sub in subs:
            sub.undeclare()
    finally:
        inbox.close()
        if viewer is not None:
            viewer.close()
        bridge.close()
