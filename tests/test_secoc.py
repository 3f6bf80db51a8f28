"""The authenticated CAN profile (bus_adapters/secoc.py): sessions bound to each node's challenge,
truncated freshness and MACs within classic CAN frames, and the attacks they stop: forged, corrupted,
replayed and reordered frames, a foreign key, an old session, forged states. Over python-can's
virtual bus, with the real drive logic and the bridge's link."""

from __future__ import annotations

import time

import can
import numpy as np
import pytest

from bus_adapters.bridge_io import JointLink, TransmitFaults
from bus_adapters.can_protocol import DISABLE, ENABLE, ESTOP, CommandSigner, bridge_side, database, drive_side
from bus_adapters.dbc import JOINT_COMMAND_BASE, JOINT_STATE_BASE
from bus_adapters.drives import DriveSet
from bus_adapters.frame_core import frames_of
from bus_adapters.secoc import SecocDrives, next_freshness

KEY = bytes(range(32))
N = 3


@pytest.fixture
def rig(request):
    """(bridge link, drives, a third party's bus) on one virtual channel."""
    channel = f"secoc_{request.node.name}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    drives = DriveSet(buses[1], N, qdd_max=np.full(N, 100.0), watchdog_s=10.0, qd_max=np.full(N, 0.5),
                      side=drive_side("secoc", KEY, N))
    link = JointLink(buses[0], N, side=bridge_side("secoc", KEY, N), qd_max=np.full(N, 0.5))
    drives.publish(0.0, np.array([0.1, -0.2, 0.3]), np.zeros(N), 0.0)
    assert link.wait_for_states(-np.inf, time.monotonic() + 1.0)  # heartbeats first: the challenges are known
    yield link, drives, buses[2]
    for bus in buses:
        bus.shutdown()


def _poll(drives):
    drives.poll(time.monotonic())


def test_every_signed_frame_fits_classic_can_with_its_mac_last():
    db = database("secoc")
    for m in db.messages:
        signals = {s.name: s for s in m.signals}
        assert m.length <= 8
        if "MAC" in signals:
            mac = signals["MAC"]
            assert mac.start + mac.length == 8 * m.length and mac.length >= 16 and "Freshness" in signals
    names = {m.name for m in db.messages if "MAC" in {s.name for s in m.signals}}
    assert {"SessionEnable1", "JointCommand1", "GripperCommand", "JointState1", "GripperState"} <= names


def test_freshness_is_rebuilt_from_its_low_bits():
    assert next_freshness(0, 1, 4) == 1
    assert next_freshness(15, 0, 4) == 16 and next_freshness(17, 1, 4) == 33  # a repeat wraps forwards
    assert next_freshness(255, 3, 8) == 259


def test_a_session_enables_the_drives_and_commands_arrive_clamped_with_full_precision(rig):
    link, drives, _ = rig
    link.enable(True)
    _poll(drives)
    assert drives.enabled and drives.counters.rejected.rejected == 0
    link.send_commands(np.array([0.123456, -0.25, 0.9]), np.zeros(N), False)
    _poll(drives)
    assert drives.target == pytest.approx([0.123456, -0.25, 0.5], abs=2e-5)  # 0.9 clamped to qd_max
    drives.publish(1.0, np.array([0.1, -0.2, 0.3]), np.array([0.01, 0.0, -0.02]), 0.0)
    assert link.wait_for_states(time.monotonic() - 1e-3, time.monotonic() + 1.0)
    assert link.positions() == pytest.approx([0.1, -0.2, 0.3], abs=5e-5)
    assert link.health(time.monotonic(), 1.0, 3) is None  # counters echoed, nothing rejected


def test_forged_corrupted_and_replayed_commands_are_rejected_and_counted(rig):
    link, drives, attacker = rig
    link.enable(True)
    _poll(drives)
    link.send_commands(np.array([0.1, 0.1, 0.1]), np.zeros(N), False)
    _poll(drives)
    counts = drives.counters.rejected
    attacker.send(CommandSigner().joint_command(1, 0.4))  # a plain frame, CRC and counter right
    genuine = link.signer.joint_command(2, -0.3)
    for bit in range(64):  # any flipped bit of a genuine frame
        data = bytearray(genuine.data)
        data[bit // 8] ^= 1 << (bit % 8)
        attacker.send(can.Message(arbitration_id=genuine.arbitration_id, data=bytes(data), is_extended_id=False))
    attacker.send(can.Message(arbitration_id=JOINT_COMMAND_BASE + 3, data=genuine.data, is_extended_id=False))  # moved
    _poll(drives)
    assert drives.target == pytest.approx([0.1, 0.1, 0.1], abs=2e-5) and counts.bad_mac == 1 + 64 + 1
    attacker.send(genuine)  # the genuine frame, once: accepted ...
    _poll(drives)
    attacker.send(genuine)  # ... and replayed: rejected
    _poll(drives)
    assert drives.target[1] == pytest.approx(-0.3, abs=2e-5) and counts.bad_mac == 67
    # the bridge's next frames verify whatever was rejected before (no resync needed): braking is always accepted
    link.send_commands(np.zeros(N), np.zeros(N), False)
    _poll(drives)
    assert np.all(drives.target == 0.0)


def test_frames_of_a_foreign_key_or_an_ended_session_never_verify(rig):
    link, drives, attacker = rig
    intruder = bridge_side("secoc", bytes(32), N)  # the right protocol, the wrong key
    intruder.challenges = dict(link.signer.challenges)
    for frame in intruder.enable_frames(ENABLE):
        attacker.send(frame)
    _poll(drives)
    assert not drives.enabled and drives.counters.rejected.bad_mac == N + 1
    link.enable(True)
    _poll(drives)
    recorded = [link.signer.joint_command(j, 0.2) for j in range(1, N + 1)]  # recorded by a listener ...
    old_enable = link.signer.sessions[1].nonce
    link.enable(False)  # ... and the session ends: every node draws a new challenge
    _poll(drives)
    assert not drives.enabled and not drives.side.sessions
    for frame in recorded:
        attacker.send(frame)
    _poll(drives)
    assert np.all(drives.target == 0.0) and drives.counters.rejected.no_session == N
    assert old_enable not in {s.nonce for s in drives.side.sessions.values()}


def test_a_new_session_displaces_the_old_one_and_an_estop_latches(rig):
    link, drives, attacker = rig
    link.enable(True)
    _poll(drives)
    stale = link.signer.joint_command(1, 0.3)  # made in the first session, never sent
    second = bridge_side("secoc", KEY, N)  # another holder of the rig key (a restarted bridge)
    second.challenges = dict(link.signer.challenges)
    for frame in second.enable_frames(ENABLE):
        attacker.send(frame)
    _poll(drives)
    attacker.send(stale)
    _poll(drives)
    assert drives.target[0] == 0.0 and drives.counters.rejected.bad_mac == 1  # only the enabling session commands
    for frame in second.enable_frames(ESTOP):
        attacker.send(frame)
    _poll(drives)
    assert drives.estopped and not drives.enabled
    for frame in second.enable_frames(ENABLE):  # the challenge changed: a session cannot be reopened blind
        attacker.send(frame)
    _poll(drives)
    assert drives.estopped and not drives.enabled


def test_forged_states_never_reach_the_bridge(rig):
    link, drives, attacker = rig
    impostor = SecocDrives(bytes(32), N)  # drive logic with the wrong key
    before = link.positions().copy()
    for frame in impostor.encoder.messages(impostor.joint_state_items(1, 1.5, 0.0, True, False, False, 0)):
        attacker.send(frame)
    attacker.send(can.Message(arbitration_id=JOINT_STATE_BASE + 2, data=bytes(8), is_extended_id=False))
    time.sleep(0.01)
    link.wait_for_states(time.monotonic(), time.monotonic() + 0.05)  # reads what is queued
    assert link.positions() == pytest.approx(before) and link.counters.frames_rejected >= 2
    assert link.signer.rejected.bad_mac >= 2


def test_lost_frames_are_gaps_and_the_freshness_survives_its_wrap(rig):
    link, drives, _ = rig
    link.enable(True)
    _poll(drives)
    for k in range(600):  # more than two wraps of the 8-bit truncated freshness, every 7th frame lost
        frame = link.signer.joint_command(1, 0.001 * (k % 100))
        if k % 7:
            link.bus.send(frame)
            _poll(drives)
    counts = drives.counters.rejected
    assert counts.rejected == 0 and counts.counter_gaps == len(range(0, 600, 7))
    assert drives.target[0] == pytest.approx(0.001 * (599 % 100), abs=2e-5)


def test_disable_ends_the_session_for_every_node(rig):
    link, drives, _ = rig
    link.enable(True)
    _poll(drives)
    assert all(drives.side.session_open(n) for n in (1, 2, 3, 7))
    frames = link.signer.enable_frames(DISABLE)
    assert len(frames) == N + 1 and not link.signer.sessions


def _random_mac_states(joint: int, position: float, count: int, rng: np.random.Generator) -> list[can.Message]:
    """JointState frames an outsider on the bus forges: a chosen position, random freshness bits and a
    random MAC (without the node's state key, a MAC is a guess)."""
    message = database("secoc").get_message_by_frame_id(JOINT_STATE_BASE + joint)
    template = bytearray(message.encode({"Position": position, "Enabled": 1, "WatchdogTripped": 0, "EStopped": 0,
                                         "CounterEcho": 0, "Freshness": 0, "MAC": 0}))
    frames = []
    for mac, fresh in zip(rng.integers(0, 2**32, count), rng.integers(0, 16, count), strict=True):
        data = bytearray(template)
        data[3] = (data[3] & 0x0F) | (int(fresh) << 4)
        data[4:8] = int(mac).to_bytes(4, "little")
        frames.append(can.Message(arbitration_id=message.frame_id, data=bytes(data), is_extended_id=False))
    return frames


def test_a_random_mac_flood_of_forged_states_never_reaches_the_reading_and_stops_the_run(rig):
    """270 000 forged JointState frames (the issue's attack: 90 s at 3000 frames/s) between the drives'
    genuine states: no forged position is ever in the bridge's reading (32-bit MACs: 270 000 x 2^-32
    = 6e-5 expected forgeries, and the plausibility gate behind them), and the burst of failed frames
    is a reason to stop."""
    link, drives, _ = rig
    forged = 1.234
    frames = _random_mac_states(2, forged, 270_000, np.random.default_rng(7))
    q = np.array([0.1, -0.2, 0.3])
    for start in range(0, len(frames), 3000):
        drives.publish(time.monotonic(), q, np.zeros(N), 0.0)  # a genuine tick, as the drives keep sending
        link.wait_for_states(time.monotonic(), time.monotonic() + 1.0)
        link._file(frames_of(frames[start:start + 3000]))  # the compiled taker first, as in the bridge's loop
        assert link.position[1] != pytest.approx(forged)  # nothing genuine came since the tick: none got in
    assert link.positions() == pytest.approx(q, abs=1e-4)
    assert link.signer.rejected.bad_mac >= 270_000 and link.implausible == 0  # none verified: the gate had no work
    assert "state frames failed their MAC" in link.health(time.monotonic(), 10.0, 7, 1000)


def test_a_verified_state_no_drive_can_reach_is_refused_by_the_gate(rig):
    """A state under the node's own key (a faulty or compromised drive) whose position jumps faster than
    the joint's rate limit allows, or whose rate is beyond it: refused, counted, a failed state."""
    link, drives, _ = rig
    before = link.positions().copy()
    drives.publish(time.monotonic(), before + [1.1, 0.0, 0.0], np.zeros(N), 0.0)  # 1.1 rad in one tick
    link.wait_for_states(time.monotonic(), time.monotonic() + 0.05)
    assert link.positions()[0] == pytest.approx(before[0]) and link.implausible >= 1
    drives.publish(time.monotonic(), before + [0.01, 0.0, 0.0], np.array([0.0, 4.0, 0.0]), 0.0)  # 4 rad/s: beyond 1.5 qd_max
    link.wait_for_states(time.monotonic(), time.monotonic() + 0.05)
    assert link.positions()[0] == pytest.approx(before[0] + 0.01, abs=1e-4)  # a small step is taken
    assert link.velocities()[1] == 0.0 and link.implausible >= 2 and len(link.state_failures) >= 2


def test_a_bridge_that_lost_100_ticks_of_states_resynchronises_at_the_next_heartbeat(rig):
    link, drives, _ = rig
    for _ in range(100):  # ticks whose frames never reach the bridge: each node's counter moves on by 100
        for j in range(1, N + 1):
            drives.side.joint_state_items(j, 0.1, 0.0, False, False, False, 0)  # made, never sent
        drives.side.gripper_state_items(0.0, False, False, False)
    q = np.array([0.11, -0.21, 0.31])
    drives.publish(0.05, q, np.zeros(N), 0.0)  # before the heartbeat: 100 > 16 lost, nothing verifies
    link.wait_for_states(time.monotonic(), time.monotonic() + 0.05)
    assert link.positions() == pytest.approx([0.1, -0.2, 0.3], abs=1e-4)
    drives.publish(0.1, q, np.zeros(N), 0.0)  # the heartbeat's tick: states (still lost), then each StateSync
    link.wait_for_states(time.monotonic(), time.monotonic() + 0.05)
    drives.publish(0.11, q, np.zeros(N), 0.0)
    assert link.wait_for_states(time.monotonic() - 0.01, time.monotonic() + 0.5)
    assert link.positions() == pytest.approx(q, abs=1e-4)
    assert link.signer.rejected.resyncs == N + 1 and link.signer.rejected.counter_gaps >= 100 * (N + 1)  # a tick per node


def test_states_made_again_before_they_are_sent_echo_the_newer_command_under_the_same_freshness(rig):
    """A stalled rig makes its unsent states again after taking the commands that came meanwhile: the
    frames sent echo the newest command, carry the freshness values and the heartbeat of the frames they
    replace, and the bridge counts no gap; its next tick follows on."""
    link, drives, _ = rig
    link.enable(True)
    _poll(drives)
    q = np.array([0.11, -0.21, 0.31])
    for t in (0.02, 0.03):  # past the fixture's tick: both ticks' states reach the bridge
        drives.publish(t, q, np.zeros(N), 0.0)
        link.wait_for_states(time.monotonic() - 0.01, time.monotonic() + 0.5)
    sent_before = dict(drives.side.sent)
    drives.prepare(0.1, q, np.zeros(N), 0.0)  # a heartbeat's tick, made before the stall
    link.send_commands(np.full(N, 0.2), np.zeros(N), False)  # the bridge goes on meanwhile
    _poll(drives)
    drives.prepare(0.1, q, np.zeros(N), 0.0)  # made again at the instant
    drives.send_prepared()
    assert {node: sent - sent_before[node] for node, sent in drives.side.sent.items()} == dict.fromkeys(sent_before, 1)
    assert link.wait_for_states(time.monotonic() - 0.01, time.monotonic() + 0.5)
    echo = link.core.counter_echo
    assert list(echo) == [link.signer.last_counter(j) for j in range(1, N + 1)]  # the newest command, in every drive
    drives.publish(0.11, q, np.zeros(N), 0.0)
    assert link.wait_for_states(time.monotonic() - 0.01, time.monotonic() + 0.5)
    assert link.signer.rejected.counter_gaps == 0 and link.signer.rejected.rejected == 0
    assert drives._next_heartbeat > 0.1  # the heartbeat went out with the frames made again, not a tick later


def test_drives_that_lost_1000_commands_resynchronise_at_the_bridges_next_sync(rig):
    link, drives, _ = rig
    link.enable(True)
    _poll(drives)
    for _ in range(1000):  # commands that never arrive: 1000 > 256, the truncated freshness cannot tell
        link.signer.joint_command(1, 0.3)
    link.bus.send(link.signer.joint_command(1, 0.2))
    _poll(drives)
    assert drives.target[0] == 0.0 and drives.counters.rejected.bad_mac == 1
    for frame in link.signer.sync_frames():  # what the bridge sends with its heartbeat
        link.bus.send(frame)
    link.bus.send(link.signer.joint_command(1, 0.2))
    _poll(drives)
    assert drives.target[0] == pytest.approx(0.2, abs=2e-5)
    counts = drives.counters.rejected
    assert counts.resyncs == 1 and counts.counter_gaps >= 1000 and counts.bad_mac == 1


def test_delayed_commands_keep_their_order_with_the_heartbeat_and_sync_behind_them(rig):
    """The can_delay fault holds the bridge's frames as a slow transmit queue would: the CommandSync
    sent meanwhile goes out after the commands it covers, so the drives take every one late, and
    the frames sent after the window still wait their turn."""
    link, drives, _ = rig
    link.enable(True)
    _poll(drives)
    link.faults = [TransmitFaults(delay_s=0.03, start_s=0.0, end_s=time.monotonic() - link.t0 + 0.025)]
    sent, commanded = 0, []
    deadline = time.monotonic() + 0.3
    while time.monotonic() < deadline:  # 10 ms cycles through the window, and past the last delayed frame
        commanded.append(0.01 * (len(commanded) + 1))
        link.send_commands(np.full(N, commanded[-1]), np.zeros(N), False)
        _poll(drives)
        sent += 1
        time.sleep(0.01)
    _poll(drives)
    counts = link.counters
    assert counts.injected_delayed >= 2 * N and counts.queued_behind_delayed > 0  # the heartbeat, its syncs
    rejected = drives.counters.rejected
    assert rejected.rejected == 0 and rejected.counter_gaps == 0 and rejected.resyncs == 0  # the syncs moved nothing
    assert drives.target == pytest.approx(np.full(N, commanded[-1]), abs=2e-5)
    assert rejected.accepted >= sent * N
    link.faults[0].end_s = float("inf")  # a run that ends within the window: its disable waits for no one
    link.send_commands(np.zeros(N), np.zeros(N), False)
    link.enable(False)
    _poll(drives)
    assert not drives.joint_enabled.any() and drives.target == pytest.approx(np.zeros(N), abs=2e-5)
    assert drives.counters.rejected.rejected == 0


def test_an_old_sync_replayed_changes_nothing(rig):
    link, drives, attacker = rig
    link.enable(True)
    _poll(drives)
    link.bus.send(link.signer.joint_command(1, 0.1))
    old = link.signer.sync_frames()
    for _ in range(5):
        link.bus.send(link.signer.joint_command(1, 0.2))
    _poll(drives)
    for frame in old:
        attacker.send(frame)
    link.bus.send(link.signer.joint_command(1, 0.25))
    _poll(drives)
    assert drives.target[0] == pytest.approx(0.25, abs=2e-5) and drives.counters.rejected.resyncs == 0


@pytest.mark.parametrize("bridge_profile,drives_profile", [("plain", "secoc"), ("secoc", "plain")])
def test_a_bridge_of_the_other_profile_on_the_bus_refuses_to_start(bridge_profile, drives_profile, request):
    """On SocketCAN there is no link handshake: the drives' heartbeats tell their profile (their length),
    and the bridge refuses to start, naming both, instead of decoding the other profile's states."""
    channel = f"profiles_{request.node.name}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    try:
        drives = DriveSet(buses[1], N, qdd_max=np.ones(N), side=drive_side(drives_profile, KEY, N))
        link = JointLink(buses[0], N, side=bridge_side(bridge_profile, KEY, N))
        drives.publish(0.0, np.array([0.1, -0.2, 0.3]), np.zeros(N), 0.0)
        assert not link.wait_for_states(-np.inf, time.monotonic() + 1.0)
        assert link.profile_mismatch == (f"the drives speak CAN profile {drives_profile!r}, this bridge "
                                         f"{bridge_profile!r} (hil.can_profile): make them the same")
    finally:
        for bus in buses:
            bus.shutdown()


def test_the_drives_counters_add_up(rig):
    """Every frame the drives receive is counted once: accepted (commands, enables, syncs), rejected by
    reason, a frame of no node's (unknown), or one of the set that is not theirs (the bridge's heartbeat)."""
    link, drives, attacker = rig
    link.enable(True)
    for k in range(30):
        link.send_commands(np.full(N, 0.01 * k), np.zeros(N), k > 20)  # heartbeats and syncs go with them
        time.sleep(0.004)
    attacker.send(can.Message(arbitration_id=0x321, data=b"x", is_extended_id=False))  # no node's identifier
    attacker.send(CommandSigner().joint_command(1, -0.3))  # no MAC: rejected
    time.sleep(0.02)
    _poll(drives)
    c, r = drives.counters, drives.counters.rejected
    assert c.other_frames >= 1 and c.unknown_frames == 1 and r.rejected >= 1 and r.accepted > 3 * 30
    assert c.frames_received == r.accepted + r.rejected + c.unknown_frames + c.other_frames


def test_a_bridge_that_joins_a_running_bus_counts_the_states_it_cannot_verify_yet_apart(request):
    """Drives that have run for seconds (their state freshness past what the low bits tell apart): a new
    bridge cannot verify their states until a heartbeat gives the key and a StateSync the freshness.
    Those frames are counted as before the sync, not as rejected; every state after the sync verifies."""
    channel = f"secoc_{request.node.name}"
    drive_bus = can.Bus(interface="virtual", channel=channel)
    drives = DriveSet(drive_bus, N, qdd_max=np.full(N, 100.0), watchdog_s=10.0, qd_max=np.full(N, 0.5),
                      side=drive_side("secoc", KEY, N))
    q = np.array([0.1, -0.2, 0.3])
    now = 0.0
    for _ in range(300):  # 3 s of ticks before anyone listens: freshness 300, beyond 8 bits
        drives.publish(now, q, np.zeros(N), 0.0)
        now += 0.01
    bridge_bus = can.Bus(interface="virtual", channel=channel)
    link = JointLink(bridge_bus, N, side=bridge_side("secoc", KEY, N), qd_max=np.full(N, 0.5))
    try:
        for _ in range(5):  # joins 5 ticks before the next heartbeat (due every 0.1 s from the first)
            now += 0.01
            drives.publish(now - 0.1 + 0.05, q, np.zeros(N), 0.0)
        assert not link.wait_for_states(-np.inf, time.monotonic() + 0.05)
        assert link.counters.frames_before_sync == 5 * (2 * N + 1) and link.counters.frames_rejected == 0
        for _ in range(12):  # past the next heartbeat: its StateSyncs end the tick
            now += 0.01
            drives.publish(now, q, np.zeros(N), 0.0)
        assert link.wait_for_states(-np.inf, time.monotonic() + 1.0)
        assert link.counters.frames_rejected == 0 and link.signer.rejected.rejected == 0
        before = link.counters.frames_before_sync
        stamp = time.monotonic()
        drives.publish(now + 0.01, q + 0.01, np.zeros(N), 0.0)
        assert link.wait_for_states(stamp, time.monotonic() + 1.0)
        assert link.positions() == pytest.approx(q + 0.01, abs=5e-5) and link.counters.frames_before_sync == before
    finally:
        drive_bus.shutdown()
        bridge_bus.shutdown()
