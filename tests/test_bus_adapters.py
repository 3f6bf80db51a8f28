"""The rig interface pieces on their own: DBC, frame codecs, CRC and counter checks, drive logic,
CDR payloads, Zenoh configuration and a real loopback session, the cross-process CAN transport."""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import can
import numpy as np
import pytest
import zenoh

from bus_adapters import zenoh_topics as zt
from bus_adapters.can_protocol import ENABLE, CommandReceiver, CommandSigner, crc8_j1850, database, decode, gripper_state, heartbeat, joint_state
from bus_adapters.dbc import DBC_PATHS, DOC_PATH, PROFILES, dbc_text, doc_markdown
from bus_adapters.drives import DriveSet


@pytest.mark.parametrize("profile", PROFILES)
def test_dbc_files_are_current_and_load(profile):
    assert DBC_PATHS[profile].read_text() == dbc_text(profile), "run: python -m bus_adapters.dbc"
    assert DOC_PATH.read_text() == doc_markdown(), "run: python -m bus_adapters.dbc"
    db = database(profile)
    assert all(not m.is_extended_frame and m.frame_id < 0x800 and m.length <= 8 for m in db.messages)  # classic CAN
    enable = "SessionEnable1" if profile == "secoc" else "EnableEStop"
    assert {"JointCommand1", "JointState6", "GripperCommand", "GripperState", enable, "HeartbeatBridge"} <= \
        {m.name for m in db.messages}


def test_crc8_sae_j1850_check_value():
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_j1850(b"") == 0x00


def test_every_message_round_trips():
    signer = CommandSigner()
    frames = [signer.joint_command(j, 0.123456 * j, -0.25) for j in range(1, 7)]
    frames += [signer.gripper_command(True), signer.enable(ENABLE), gripper_state(0.5, True, False), heartbeat(3, 5, 200)]
    frames += [joint_state(j, -1.234567, 0.4321, True, False, False, 9, 3) for j in range(1, 7)]
    for frame in frames:
        name, signals = decode(frame)
        assert frame.dlc == database().get_message_by_name(name).length
        if name.startswith("JointCommand"):
            j = int(name[-1])
            assert signals["VelocityCmd"] == pytest.approx(0.123456 * j, abs=1e-6) and signals["AccelCmd"] == -0.25
        if name.startswith("JointState"):
            assert signals["Position"] == pytest.approx(-1.234567, abs=1e-6)
            assert signals["Velocity"] == pytest.approx(0.4321, abs=1e-4) and signals["CommandErrors"] == 3
    assert decode(can.Message(arbitration_id=0x555, data=b"\0", is_extended_id=False)) is None


def test_drive_rejects_corruption_repeats_and_wrong_ids_and_counts_them():
    signer, receiver = CommandSigner(), CommandReceiver()
    first = signer.joint_command(1, 0.1)
    assert receiver.accept(first) is not None
    assert receiver.accept(first) is None and receiver.counts.stale_counter == 1  # repeated counter
    for bit in range(64):  # any single flipped bit is caught by the CRC
        frame = signer.joint_command(1, 0.2)
        data = bytearray(frame.data)
        data[bit // 8] ^= 1 << (bit % 8)
        frame.data = data
        assert receiver.accept(frame) is None
    assert receiver.counts.bad_crc == 64
    good = signer.joint_command(2, 0.3)
    moved = can.Message(arbitration_id=0x103, data=good.data, is_extended_id=False)  # joint 2's frame sent as joint 3's
    assert receiver.accept(moved) is None and receiver.counts.bad_crc == 65
    short = can.Message(arbitration_id=0x101, data=b"\1\2", is_extended_id=False)
    assert receiver.accept(short) is None and receiver.counts.malformed == 1
    # lost frames are gaps, not rejections; stepping back is stale
    signer.joint_command(1, 0.4)
    signer.joint_command(1, 0.4)
    assert receiver.accept(signer.joint_command(1, 0.5)) is not None and receiver.counts.counter_gaps == 2
    assert receiver.counts.rejected == 67


def test_drive_watchdog_holds_within_its_acceleration_limit():
    bus_a = can.Bus(interface="virtual", channel="test_watchdog")
    bus_b = can.Bus(interface="virtual", channel="test_watchdog")
    drives = DriveSet(bus_b, 2, qdd_max=np.array([1.0, 1.0]), watchdog_s=0.1)
    signer = CommandSigner()
    bus_a.send(signer.enable(ENABLE))
    dt, now = 0.01, 0.0
    for _ in range(100):  # 1 s of commands: the drives ramp up at 1 rad/s^2 to 0.5 rad/s
        for j in (1, 2):
            bus_a.send(signer.joint_command(j, 0.5))
        drives.poll(now)
        rates = drives.step(now, dt)
        now += dt
    assert np.allclose(rates, 0.5)
    previous = rates
    for _ in range(100):  # the bridge falls silent
        drives.poll(now)
        rates = drives.step(now, dt)
        assert np.all(np.abs(rates - previous) <= 1.0 * dt + 1e-12)
        previous = rates
        now += dt
    assert np.all(rates == 0) and drives.counters.watchdog_trips == 2
    bus_a.shutdown()
    bus_b.shutdown()


def test_cdr_payloads_round_trip():
    stamp = 1_700_000_000.123456789
    t, frame, p, q = zt.decode_pose(zt.encode_pose(stamp, "hand_eye_camera", [0.1, -0.2, 0.3], [0, 0, 0.6, 0.8]))
    assert t == pytest.approx(stamp, abs=1e-9) and frame == "hand_eye_camera"
    assert np.allclose(p, [0.1, -0.2, 0.3]) and np.allclose(q, [0, 0, 0.6, 0.8])
    _, _, v, w = zt.decode_twist(zt.encode_twist(stamp, "hand_eye_camera", [1, 2, 3], [4, 5, 6]))
    assert np.allclose(v, [1, 2, 3]) and np.allclose(w, [4, 5, 6])
    _, q, w = zt.decode_imu(zt.encode_imu(stamp, [0, 0, 0, 1], [0, 0, 0.1]))
    assert np.allclose(q, [0, 0, 0, 1]) and np.allclose(w, [0, 0, 0.1])
    assert zt.decode_header(zt.encode_header(stamp, "x"))[1] == "x"
    assert zt.decode_status(zt.encode_status("c", 2, "m", {"phase": 3, "ok": True}))[3] == {"phase": 3, "ok": True}
    # the payloads are standard ROS 2 CDR: a little-endian encapsulation header first
    assert zt.encode_header(stamp, "x")[:2] == b"\x00\x01"


def test_the_fixed_layout_reader_gives_what_rosbags_gives_and_leaves_it_the_rest():
    """The bridge's fast path for the camera and gyro samples against rosbags' deserializer: the same
    stamp, frame and values for any frame id; a payload that is not exactly the layout goes to rosbags."""
    rng, store = np.random.default_rng(2), zt.typestore()

    def by_rosbags(data: bytes, kind: str):
        msg = store.deserialize_cdr(data, kind)
        return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9, msg.header.frame_id, msg

    for _ in range(200):
        stamp = float(rng.uniform(0, 2e9))
        frame = "f" * int(rng.integers(0, 24))
        a, b = rng.normal(size=3), rng.normal(size=4)
        pose = zt.encode_pose(stamp, frame, a, b)
        t, f, m = by_rosbags(pose, "geometry_msgs/msg/PoseStamped")
        assert zt._fixed_layout(pose, 7) is not None  # the fast path read it
        got = zt.decode_pose(pose)
        assert (got[0], got[1]) == (t, f)
        assert got[2].tolist() == [m.pose.position.x, m.pose.position.y, m.pose.position.z]
        assert got[3].tolist() == [m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w]
        twist = zt.encode_twist(stamp, frame, a, b[:3])
        t, f, m = by_rosbags(twist, "geometry_msgs/msg/TwistStamped")
        got = zt.decode_twist(twist)
        assert (got[0], got[1]) == (t, f) and zt._fixed_layout(twist, 6) is not None
        assert got[2].tolist() == [m.twist.linear.x, m.twist.linear.y, m.twist.linear.z]
        assert got[3].tolist() == [m.twist.angular.x, m.twist.angular.y, m.twist.angular.z]
        imu = zt.encode_imu(stamp, b, a)
        t, _, m = by_rosbags(imu, "sensor_msgs/msg/Imu")
        got = zt.decode_imu(imu)
        assert got[0] == t and zt._fixed_layout(imu, 37) is not None
        assert got[1].tolist() == [m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w]
        assert got[2].tolist() == [m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z]
        header = zt.encode_header(stamp, frame)
        h = store.deserialize_cdr(header, "std_msgs/msg/Header")
        assert zt.decode_header(header) == (h.stamp.sec + h.stamp.nanosec * 1e-9, h.frame_id)
        assert zt._fixed_layout(header, 0) is not None
    pose = zt.encode_pose(1.0, "cam", [1, 2, 3], [0, 0, 0, 1])
    for other in (pose[:-8], pose + bytes(8), b"\x01\x00" + pose[2:], pose[:16]):  # short, long, big-endian, cut
        assert zt._fixed_layout(other, 7) is None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_every_shipped_zenoh_config_stays_on_loopback():
    for config in (zt.loopback_config(7447, (7448,)), zt.router_config("tcp/127.0.0.1:7447", 7448)):
        doc = json.loads(config.get_json("scouting"))
        assert doc["multicast"]["enabled"] is False and doc["gossip"]["enabled"] is False
        endpoints = json.loads(config.get_json("listen/endpoints")) + json.loads(config.get_json("connect/endpoints"))
        assert all(e.startswith("tcp/127.0.0.1:") for e in endpoints)


def test_zenoh_loopback_sessions_carry_cdr_poses():
    a_port, b_port = _free_port(), _free_port()
    a = zt.open_session(zt.loopback_config(a_port))
    b = zt.open_session(zt.loopback_config(b_port, (a_port,)))
    keys = zt.Keys("grapple_test")
    got = []
    sub = b.declare_subscriber(keys.marker_pose, lambda s: got.append(zt.decode_pose(s.payload.to_bytes())))
    pub = a.declare_publisher(keys.marker_pose)
    deadline = time.monotonic() + 5
    while not got and time.monotonic() < deadline:
        pub.put(zt.encode_pose(1.0, "hand_eye_camera", [1, 2, 3], [0, 0, 0, 1]))
        time.sleep(0.05)
    sub.undeclare()
    a.close()
    b.close()
    assert got and np.allclose(got[0][2], [1, 2, 3])


def test_a_zenoh_config_file_that_is_missing_or_malformed_says_which_and_why(tmp_path):
    default = zt.loopback_config(7447)
    assert zt.load_config(None, default) is default
    with pytest.raises(ValueError, match="no Zenoh config file"):
        zt.load_config(tmp_path / "absent.json5", default)
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", scouting: { multicast: { enabled: 7 } } }')
    with pytest.raises(ValueError, match=r"bad\.json5 is not valid:\n.*expected a boolean") as err:
        zt.load_config(bad, default)
    assert ".rs:" not in str(err.value)  # the reader gets the problem, not zenoh's source location
    good = tmp_path / "good.json5"
    good.write_text('{ mode: "peer", scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }')
    assert zt.load_config(good, default) is not default


def test_both_sides_make_the_serializers_of_what_their_loops_put_before_the_loops(monkeypatch):
    """A serializer made on first use cost the rig 12-13 ms in a tick; both sides make theirs when
    their Zenoh side opens (rosbags keeps each made type in its store's cache)."""
    import contextlib

    from rosbags.typesys import Stores, get_typestore

    from bus_adapters.bridge_io import PoseInbox

    looped = {"geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TwistStamped", "sensor_msgs/msg/Imu",
              "std_msgs/msg/Header", "diagnostic_msgs/msg/DiagnosticStatus"}
    rig_port, bridge_port = _free_port(), _free_port()
    rig = zt.open_session(zt.loopback_config(rig_port))
    bridge = zt.open_session(zt.loopback_config(bridge_port, (rig_port,)))
    try:
        for side in ("rig", "bridge"):
            store = get_typestore(Stores.ROS2_HUMBLE)  # a store that has made nothing yet
            monkeypatch.setattr(zt, "typestore", lambda store=store: store)
            with contextlib.ExitStack() as stack:
                if side == "rig":
                    zt.RigPublishers(rig, zt.Keys("grapple_made"), stack)
                else:
                    PoseInbox(bridge, zt.Keys("grapple_made")).close()
            assert looped <= set(store.cache), side
    finally:
        rig.close()
        bridge.close()


def test_samples_from_the_future_are_rejected_like_stale_ones():
    from bus_adapters.bridge_io import PoseInbox

    a_port, b_port = _free_port(), _free_port()
    rig = zt.open_session(zt.loopback_config(a_port))
    bridge = zt.open_session(zt.loopback_config(b_port, (a_port,)))
    keys = zt.Keys("grapple_future")
    inbox = PoseInbox(bridge, keys, max_age_s=0.3)
    pub = rig.declare_publisher(keys.marker_pose)
    try:
        deadline = time.monotonic() + 5
        while inbox.counters.future_rejected == 0 and time.monotonic() < deadline:
            pub.put(zt.encode_pose(time.time() + 86400.0, "hand_eye_camera", [1, 2, 3], [0, 0, 0, 1]))  # a day ahead
            time.sleep(0.05)
        assert inbox.counters.future_rejected > 0 and inbox.snapshot()[0] is None
        before = inbox.counters.poses
        deadline = time.monotonic() + 5
        while inbox.counters.poses == before and time.monotonic() < deadline:
            pub.put(zt.encode_pose(time.time(), "hand_eye_camera", [1, 2, 3], [0, 0, 0, 1]))  # a fresh one passes
            time.sleep(0.05)
        assert inbox.counters.poses > before
    finally:
        inbox.close()
        pub.undeclare()
        bridge.close()
        rig.close()


def test_only_holders_of_the_rig_key_reach_the_bridge_over_zenoh(tmp_path):
    """An unauthenticated session, one with a wrong password, and one with the bridge's own credentials
    (access control by role: they may not publish the rig's keys) connect to both rig endpoints and
    publish a forged truth record saying captured: the bridge's inbox never sees it; the rig's does."""
    from bus_adapters.bridge_io import PoseInbox
    from bus_adapters.can_link import load_or_create_key

    key = load_or_create_key(tmp_path / "rig.key", create=True)
    keys = zt.Keys("grapple_auth")
    rig_port, bridge_port, evil_port, evil2_port, evil3_port = (_free_port() for _ in range(5))
    rig_auth, bridge_auth = zt.rig_auth(key, zt.RIG_USER, tmp_path), zt.rig_auth(key, zt.BRIDGE_USER, tmp_path)
    rig = zt.open_session(zt.loopback_config(rig_port, auth=rig_auth, prefix=keys.prefix))
    bridge = zt.open_session(zt.loopback_config(bridge_port, (rig_port,), auth=bridge_auth, prefix=keys.prefix))
    stranger = zt.open_session(zt.loopback_config(evil_port, (rig_port, bridge_port)))
    wrong = zt.SessionAuth(zt.RIG_USER, "guessed", rig_auth.dictionary_file)
    impostor = zt.open_session(zt.loopback_config(evil2_port, (rig_port, bridge_port), auth=wrong))
    posing = zt.open_session(zt.loopback_config(evil3_port, (rig_port, bridge_port), auth=bridge_auth, prefix=keys.prefix))
    inbox = PoseInbox(bridge, keys)
    forged = zt.encode_status("rig", 0, "truth", {"captured": True, "final": True})
    try:
        for session in (stranger, impostor, posing):
            pub = session.declare_publisher(keys.truth)
            for _ in range(20):
                pub.put(forged)
                time.sleep(0.02)
            pub.undeclare()
        assert inbox.snapshot()[5] == {}  # nothing from any of them
        genuine = rig.declare_publisher(keys.truth)
        deadline = time.monotonic() + 5
        while not inbox.snapshot()[5] and time.monotonic() < deadline:
            genuine.put(zt.encode_status("rig", 0, "truth", {"captured": False}))
            time.sleep(0.05)
        assert inbox.snapshot()[5] == {"captured": False}
        genuine.undeclare()
    finally:
        inbox.close()
        for session in (posing, impostor, stranger, bridge, rig):
            session.close()


@pytest.mark.parametrize("inputs", [(), ("marker_pose",)], ids=["reads-only", "marker-pose-in"])
@pytest.mark.parametrize("ros_domain", [None, 7], ids=["bridge-keys", "rmw_zenoh-keys"])
def test_the_ros_gateway_role_reads_the_rig_and_injects_nothing(tmp_path, ros_domain, inputs):
    """A session opened from the ROS 2 gateway's config (`grapple rig-key --ros-gateway-config`: user
    grapple-ros, connected to both rig endpoints): it receives the rig's samples and the controller's
    status, and what it publishes on the rig's keys (a pose, a truth record) and on the controller's
    reaches neither the bridge nor the rig; on Grapple's own keys (hil.ros2 = "bridge") and on the
    rmw_zenoh keys of a ROS 2 domain (hil.ros2 = "rmw_zenoh") alike. With the marker pose among
    hil.ros2_gateway_inputs, the gateway's poses reach the bridge, and still nothing else does."""

    from bus_adapters.bridge_io import PoseInbox
    from bus_adapters.can_link import load_or_create_key

    key = load_or_create_key(tmp_path / "rig.key", create=True)
    keys = zt.Keys("grapple_ros", ros_domain)
    rig_port, bridge_port = (_free_port() for _ in range(2))
    auth = {user: zt.rig_auth(key, user, tmp_path) for user in (zt.RIG_USER, zt.BRIDGE_USER)}
    rig = zt.open_session(zt.loopback_config(rig_port, auth=auth[zt.RIG_USER], prefix=keys.prefix, gateway_inputs=inputs))
    bridge = zt.open_session(zt.loopback_config(bridge_port, (rig_port,), auth=auth[zt.BRIDGE_USER], prefix=keys.prefix,
                                                gateway_inputs=inputs))
    config = zt.gateway_config(key, tmp_path, (rig_port, bridge_port), keys.prefix, inputs)
    assert config["transport"]["auth"]["usrpwd"]["user"] == zt.ROS_USER
    gateway = zt.open_session(zenoh.Config.from_json5(json.dumps(config)))
    inbox = PoseInbox(bridge, keys, max_age_s=5.0)
    seen_by_gateway, status_at_rig = [], []
    subscribers = [gateway.declare_subscriber("**", lambda s: seen_by_gateway.append(str(s.key_expr))),
                   rig.declare_subscriber(keys.status, lambda s: status_at_rig.append(s.payload.to_bytes()))]
    try:
        imu = rig.declare_publisher(keys.imu)
        deadline = time.monotonic() + 5
        while (keys.imu not in seen_by_gateway or inbox.snapshot()[2] is None) and time.monotonic() < deadline:
            imu.put(zt.encode_imu(time.time(), [0, 0, 0, 1], [0, 0, 0.1]))
            time.sleep(0.05)
        assert keys.imu in seen_by_gateway and inbox.snapshot()[2] is not None  # the routes are up both ways
        while keys.status not in seen_by_gateway and time.monotonic() < deadline + 5:
            inbox.publish_status(0, "TRACK", {"phase": 3})
            time.sleep(0.05)
        assert keys.status in seen_by_gateway  # the controller's status reaches the gateway
        forged = {keys.marker_pose: zt.encode_pose(time.time(), zt.CAMERA_FRAME, [0.1, 0.0, 0.5], [0, 0, 0, 1]),
                  keys.truth: zt.encode_status("rig", 0, "truth", {"captured": True}),
                  keys.status: zt.encode_status("controller", 0, "finished", {"finished": True})}
        before = len(status_at_rig)
        for key_expr, payload in forged.items():
            pub = gateway.declare_publisher(key_expr)
            for _ in range(20):
                pub.put(payload)
                time.sleep(0.01)
            pub.undeclare()
        time.sleep(0.2)
        vision, _, _, _, _, truth = inbox.snapshot()
        assert truth == {} and len(status_at_rig) == before  # no truth; nor did the rig hear a forged "finished"
        if inputs:
            assert vision is not None and inbox.counters.poses == 20  # the one topic a ROS 2 node may publish
        else:
            assert vision is None and inbox.counters.poses == 0
    finally:
        for sub in subscribers:
            sub.undeclare()
        inbox.close()
        for session in (gateway, bridge, rig):
            session.close()


def test_a_single_rejected_frame_is_counted_and_only_a_sustained_rate_stops():
    from bus_adapters.bridge_io import JointLink
    from bus_adapters.can_protocol import joint_state

    drives = can.Bus(interface="virtual", channel="rejects", receive_own_messages=False)
    bridge = can.Bus(interface="virtual", channel="rejects", receive_own_messages=False)
    link = JointLink(bridge, 1)
    try:
        def report(errors: int) -> str | None:
            sent = time.monotonic()
            drives.send(joint_state(1, 0.0, 0.0, True, False, False, 0, errors))
            assert link.wait_for_states(sent, sent + 2.0)
            return link.health(time.monotonic(), 5.0, 7, max_errors_per_s=3)

        assert report(250) is None  # what the drive counted before this bridge: the baseline
        assert report(251) is None  # one malformed frame: counted, the run goes on
        drives.send(can.Message(arbitration_id=0x321, data=b"flood", is_extended_id=False))  # a foreign ID: filtered
        assert "rejected or missed 4 command frames in the last second" in (report(254) or "")
        assert link.counters.frames_rejected == 0  # the foreign frame never reached the bridge's decoder
    finally:
        link.close()
        drives.shutdown()


def test_a_zenoh_flood_is_dropped_and_counted_not_queued():
    from bus_adapters.bridge_io import RATE_BURST, PoseInbox

    a_port, b_port = _free_port(), _free_port()
    rig = zt.open_session(zt.loopback_config(a_port))
    bridge = zt.open_session(zt.loopback_config(b_port, (a_port,)))
    keys = zt.Keys("grapple_flood")
    inbox = PoseInbox(bridge, keys, rate_limits={keys.imu: 200.0})
    pub = rig.declare_publisher(keys.imu, express=True)
    try:
        time.sleep(0.3)
        start = time.monotonic()
        for _ in range(5000):  # as fast as the publisher goes, for well under a second
            pub.put(zt.encode_imu(time.time(), [0, 0, 0, 1], [0, 0, 0]))
        elapsed = time.monotonic() - start
        seen, deadline = -1, time.monotonic() + 3
        while time.monotonic() < deadline:  # until nothing more arrives (Zenoh itself may drop some of a burst)
            total = inbox.counters.imu + inbox.counters.rate_dropped
            if total == seen:
                break
            seen = total
            time.sleep(0.3)
        taken, dropped = inbox.counters.imu, inbox.counters.rate_dropped
        assert 0 < taken + dropped <= 5000 and dropped > 4 * taken  # most of the flood never reached a decoder
        assert taken <= 200.0 * (time.monotonic() - start) + RATE_BURST  # never more than the limit and its burst let in
        assert elapsed < 5
    finally:
        inbox.close()
        pub.undeclare()
        bridge.close()
        rig.close()


def test_samples_bunched_after_a_stall_are_taken_within_the_burst():
    """Samples that come bunched after a stall (a publisher, or this process's callbacks, stalled: a
    default rehearsal once lost 1.7 % of its gyro samples so while the bridge started) are taken up to
    the burst, as the rate limit is a token bucket; a flood is still held to the rate (the test above)."""
    from bus_adapters.bridge_io import RATE_BURST, PoseInbox

    a_port, b_port = _free_port(), _free_port()
    rig = zt.open_session(zt.loopback_config(a_port))
    bridge = zt.open_session(zt.loopback_config(b_port, (a_port,)))
    keys = zt.Keys("grapple_bunched")
    inbox = PoseInbox(bridge, keys, rate_limits={keys.imu: 200.0})  # twice a 100 Hz gyro
    # blocking, not Zenoh's default of dropping at a congested link: on a busy machine the publisher's
    # transmit thread falls behind and Zenoh dropped some of the burst before it left, uncounted
    pub = rig.declare_publisher(keys.imu, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        # the route up (a sample taken), then a stall longer than the bucket takes to fill, then the late
        # samples together; waiting for each step's samples to be taken, not sleeping for it, keeps the
        # test's own timing out of the count on a busy machine
        deadline = time.monotonic() + 10
        while inbox.counters.imu == 0 and time.monotonic() < deadline:
            pub.put(zt.encode_imu(time.time(), [0, 0, 0, 1], [0, 0, 0]))
            time.sleep(0.05)
        time.sleep(0.2)  # nothing still on its way
        taken = inbox.counters.imu
        assert taken >= 1 and inbox.counters.rate_dropped == 0, inbox.counters
        time.sleep(2 * RATE_BURST / 200.0)  # the stall: the bucket refills to its burst
        for _ in range(int(RATE_BURST)):
            pub.put(zt.encode_imu(time.time(), [0, 0, 0, 1], [0, 0, 0]))
        while inbox.counters.imu + inbox.counters.rate_dropped < taken + RATE_BURST and time.monotonic() < deadline + 5:
            time.sleep(0.05)
        assert inbox.counters.imu == taken + RATE_BURST and inbox.counters.rate_dropped == 0, inbox.counters
    finally:
        inbox.close()
        pub.undeclare()
        bridge.close()
        rig.close()


def test_with_ros2_off_no_gateway_can_log_in(tmp_path):
    """hil.ros2 = "off": the rig's user dictionary has no ROS 2 gateway, so a session with the gateway's
    credentials gets nothing, while the bridge's user, from the same key, gets the rig's samples; and
    `grapple rig-key --ros-gateway-config` refuses to write a gateway config for such a scenario."""
    from bus_adapters.can_link import load_or_create_key
    from grapple.cli.main import main

    key = load_or_create_key(tmp_path / "keys" / "rig.key", create=True)
    keys = zt.Keys("grapple_off")
    rig_port = _free_port()
    rig = zt.open_session(zt.loopback_config(rig_port, auth=zt.rig_auth(key, zt.RIG_USER, tmp_path / "keys", ros_gateway=False),
                                             prefix=keys.prefix))
    gateway = zt.open_session(zenoh.Config.from_json5(json.dumps(zt.gateway_config(key, tmp_path / "gw", (rig_port,)))))
    bridge = zt.open_session(zt.loopback_config(_free_port(), (rig_port,), auth=zt.rig_auth(
        key, zt.BRIDGE_USER, tmp_path / "br", ros_gateway=False), prefix=keys.prefix))
    seen = {"gateway": 0, "bridge": 0}
    subs = [session.declare_subscriber(keys.imu, lambda _, who=who: seen.__setitem__(who, seen[who] + 1))
            for who, session in (("gateway", gateway), ("bridge", bridge))]
    try:
        imu = rig.declare_publisher(keys.imu)
        deadline = time.monotonic() + 5
        while seen["bridge"] < 10 and time.monotonic() < deadline:
            imu.put(zt.encode_imu(time.time(), [0, 0, 0, 1], [0, 0, 0.1]))
            time.sleep(0.02)
        assert seen["bridge"] >= 10 and seen["gateway"] == 0, seen
    finally:
        for sub in subs:
            sub.undeclare()
        for session in (gateway, bridge, rig):
            session.close()
    scenario = tmp_path / "off.toml"
    source = Path(__file__).resolve().parents[1] / "hil_scenarios" / "paper_exp3_capture_static.toml"
    scenario.write_text(source.read_text() + '\n[hil]\nros2 = "off"\n')
    assert main(["rig-key", "--key", str(tmp_path / "keys" / "rig.key"), "--ros-gateway-config", str(tmp_path / "gw.json"),
                 "--scenario", str(scenario)]) == 2
    assert not (tmp_path / "gw.json").exists()


def test_gateway_inputs_are_rig_sensor_topics_named_alike_in_the_scenario_schema():
    from grapple.spec.scenario import ROS_GATEWAY_INPUTS

    assert ROS_GATEWAY_INPUTS == zt.GATEWAY_INPUTS and "truth" not in zt.GATEWAY_INPUTS
    with pytest.raises(ValueError, match="rig sensor topics"):
        zt.role_access(gateway_inputs=("truth",))
