"""The compiled frame core against the protocol's rules in Python: the same frames, the same table.

The bridge files each burst through `JointLink._file` (the compiled taker of the usual state frames,
Python's `_take` for the rest); a second link takes every frame with `_take` alone. Over a stream
with everything the rig's bus can bring (heartbeats with new challenges, syncs, lost and corrupted
frames, forged MACs, states the gate must refuse, changed command-error counts, unknown and short
frames), both end with the same readings, counters and freshness values.
"""

from __future__ import annotations

import hmac
import time

import can
import numpy as np
import pytest

from bus_adapters import secoc
from bus_adapters.bridge_io import JointLink
from bus_adapters.can_protocol import DISABLE, ENABLE, NMT_OPERATIONAL, bridge_side, drive_side, frame_crc
from bus_adapters.dbc import GRIPPER_NODE, database
from bus_adapters.drives import DriveSet
from bus_adapters.frame_core import LinkSealer, MessageEncoder, as_frames, as_messages, frames_array, frames_of, hmac_sha256
from bus_adapters.secoc import SecocDrives, state_key

KEY = bytes(range(32))
N = 4


def test_the_cores_hmac_is_hmac_sha256():
    rng = np.random.default_rng(3)
    for n in (0, 1, 31, 55, 56, 64, 65, 200):
        key, data = rng.bytes(int(rng.integers(1, 65))), rng.bytes(n)
        assert hmac_sha256(key, data) == hmac.digest(key, data, "sha256")


def test_a_link_record_opens_only_in_its_place_in_the_sequence():
    sealer, opener = LinkSealer(KEY, b"to-bridge"), LinkSealer(KEY, b"to-bridge")
    msgs = [can.Message(arbitration_id=0x181 + i, data=bytes(range(i, i + 5)), is_extended_id=False, timestamp=i)
            for i in range(4)]
    records = sealer.seal(frames_of(msgs))
    out = frames_array(4)
    assert opener.open(records[29:], out) == 0  # the second record first: out of place
    assert opener.open(records, out) == 4
    assert [f.arbitration_id for f in as_frames(out)] == [0x181, 0x182, 0x183, 0x184]
    assert [f.data for f in as_frames(out)] == [bytes(m.data) for m in msgs]
    tampered = bytearray(sealer.seal(frames_of(msgs[:2])))
    tampered[29 + 6] ^= 0x10
    assert opener.open(bytes(tampered), out) == 1  # the second does not verify


@pytest.mark.parametrize("profile", ["secoc", "plain"])
def test_every_message_is_encoded_as_cantools_encodes_it_and_signed_as_its_profile_says(profile):
    """The core's encoder against cantools and Python's hmac, for every message of the profile, over
    values anywhere in (and at the ends of) each signal's range."""
    encoder, rng = MessageEncoder(profile), np.random.default_rng(5)
    for message in database(profile).messages:
        names = {s.name for s in message.signals}
        made = {"Freshness", "MAC"} if "MAC" in names else {"Counter", "CRC"} if "CRC" in names else set()
        for _ in range(40):
            signals = {}
            for s in message.signals:
                if s.name in made:
                    continue
                value = rng.choice([s.minimum, s.maximum, rng.uniform(s.minimum, s.maximum)])
                signals[s.name] = float(value) if s.scale != 1 else int(round(value))
            key, count = rng.bytes(16), int(rng.integers(0, 2**40))
            got = as_frames(encoder.encode([(message.frame_id, signals, key, count)]))[0].data
            if "MAC" in names:
                fresh = next(s for s in message.signals if s.name == "Freshness")
                mac_bytes = next(s for s in message.signals if s.name == "MAC").length // 8
                head = message.encode({**signals, "Freshness": count & ((1 << fresh.length) - 1), "MAC": 0})[:-mac_bytes]
                expected = head + hmac.digest(key, message.frame_id.to_bytes(2, "big") + count.to_bytes(8, "big") + head,
                                              "sha256")[:mac_bytes]
            elif "CRC" in names:
                payload = message.encode({**signals, "Counter": count & 0xF, "CRC": 0})
                expected = payload[:-1] + bytes([frame_crc(message.frame_id, payload)])
            else:
                expected = message.encode(signals)
            assert got == bytes(expected), (message.name, signals)


def _stream(profile: str, ticks: int, rng: np.random.Generator) -> list[list[can.Message]]:
    """The rig's bursts, tick by tick, with the faults a bus can bring mixed in."""
    side = drive_side(profile, KEY, N)
    q, errors, bursts = np.zeros(N), 0, []
    for k in range(ticks):
        q += rng.normal(0, 0.002, N)
        qd = rng.normal(0, 0.1, N)
        if rng.random() < 0.05:
            errors += int(rng.integers(1, 3))  # the drives count rejected commands
        items = []
        if k % 10 == 0:
            for node in [*range(1, N + 1), GRIPPER_NODE]:
                items += side.heartbeat_items(node, NMT_OPERATIONAL, k, errors)
        for j in range(N):
            position = q[j] + (0.5 if rng.random() < 0.02 else 0.0)  # a jump no drive can make (a faulty drive)
            items += side.joint_state_items(j + 1, position, qd[j], True, False, False, errors)
        items += side.gripper_state_items(k / ticks, True, False, k > ticks // 2)
        if k % 10 == 5:
            items += side.sync_items()
        frames = side.encoder.messages(items)
        if k == ticks // 3 and profile == "secoc":
            side.end_session(2)  # node 2 restarts: a new challenge, a new state key
        bursts.append(_faults(frames, rng))
    return bursts


def _faults(frames: list[can.Message], rng: np.random.Generator) -> list[can.Message]:
    out = []
    for msg in frames:
        roll = rng.random()
        if roll < 0.03:
            continue  # lost
        data = bytearray(msg.data)
        if roll < 0.06:
            data[int(rng.integers(0, len(data)))] ^= 1 << int(rng.integers(0, 8))  # corrupted (or a forged MAC)
        elif roll < 0.07:
            data = data[:-1]  # short
        out.append(can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False))
        if roll > 0.99:
            out.append(msg)  # replayed
        if roll > 0.985 and roll <= 0.99:
            out.append(can.Message(arbitration_id=0x321, data=b"\x00" * 8, is_extended_id=False))  # no node's
    return out


def _table(link: JointLink) -> dict:
    c = link.core
    table = {name: getattr(c, name).tolist() for name in ("position", "velocity", "received_at", "rate_at", "enabled",
                                                         "watchdog", "estopped", "counter_echo", "sent_counter",
                                                         "reported_errors")}
    table |= {"gripper": (link.gripper_closed, link.grasped), "counters": link.counters.as_dict(),
              "implausible": link.implausible, "state_failures": list(link.state_failures),
              "error_events": list(link.error_events), "heartbeats": link.heartbeat_at.tolist(),
              "heard": link.heard_drives}
    if link.signer.profile == "secoc":
        table |= {"rejected": vars(link.signer.rejected), "received": dict(link.signer.received),
                  "keys": dict(link.signer.state_keys), "challenges": dict(link.signer.challenges)}
    return table


@pytest.fixture
def buses(request):
    buses = [can.Bus(interface="virtual", channel=f"core_{request.node.name}_{i}") for i in range(2)]
    yield buses
    for bus in buses:
        bus.shutdown()


@pytest.mark.parametrize("profile", ["secoc", "plain"])
def test_the_compiled_taker_files_what_the_protocol_rules_file(profile, buses, monkeypatch):
    compiled, reference = (JointLink(bus, N, side=bridge_side(profile, KEY, N), qd_max=np.full(N, 0.5)) for bus in buses)
    clock = [100.0]
    monkeypatch.setattr(time, "monotonic", lambda: clock[0])
    hot = 0
    for k, burst in enumerate(_stream(profile, 400, np.random.default_rng(11))):
        clock[0] += 0.01
        compiled._file(frames_of(burst))
        for frame in as_frames(frames_of(burst)):
            reference._take(frame, clock[0])
        for link in (compiled, reference):  # commands (sessions, once the challenges are known): the counters echoed
            if k == 1:
                link.enable(True)
            link.send_commands(np.full(N, 0.01 * (k % 7)), np.zeros(N), False)
        hot += sum(1 for m in burst if 0x180 < m.arbitration_id <= 0x1A0)
        assert _table(compiled) == _table(reference)
    taken = compiled.core.table.frames_taken
    assert taken > 0.8 * hot, (taken, hot)  # the compiled path did the work, not the fallback
    assert compiled.implausible > 0 and compiled.counters.frames_rejected > 0  # the faults reached the rules
    if profile == "secoc":
        assert compiled.signer.rejected.bad_mac > 0 and compiled.signer.rejected.counter_gaps > 0
    else:
        assert compiled.error_events


def _deterministic_challenges(monkeypatch):
    """Each node's challenges in a fixed sequence, so two drive sets draw the same ones."""
    drawn: dict[tuple[int, int], int] = {}

    def new_challenge(self, node: int) -> None:
        k = drawn[(id(self), node)] = drawn.get((id(self), node), -1) + 1
        self.challenges[node] = (0x9E3779B1 * (node + 16 * k)) & 0xFFFF_FFFF
        self.state_keys[node] = state_key(self.rig_key, node, self.challenges[node])
        self.sent.pop(node, None)

    monkeypatch.setattr(SecocDrives, "_new_challenge", new_challenge)


def _commands(profile: str, drives: DriveSet, ticks: int, rng: np.random.Generator):
    """What a bridge sends, tick by tick (enables, commands, gripper, syncs, a disable and a new
    session), with lost, corrupted, replayed and foreign frames mixed in; the drives' heartbeats
    of each tick tell it their challenges."""
    signer = bridge_side(profile, KEY, N)
    for k in range(ticks):
        if profile == "secoc":  # the drives' heartbeats tell the bridge their challenges
            for node in [*range(1, N + 1), GRIPPER_NODE]:
                signer.read(drives.side.encoder.messages(drives.side.heartbeat_items(node, NMT_OPERATIONAL, k, 0))[0])
        frames = []
        if k in (0, 250):
            frames += signer.enable_frames(ENABLE)
        if k == 200:
            frames += signer.enable_frames(DISABLE)
        frames += as_messages(signer.joint_commands(rng.uniform(-0.8, 0.8, N), rng.uniform(-5, 5, N), enable=k % 37 != 0))
        if k % 10 == 3:
            frames.append(signer.gripper_command(k > ticks // 2))
            frames += signer.sync_frames()
        if 120 <= k < 130:  # joint 1's frames lost for ten ticks: more than a plain counter may skip
            frames = [f for f in frames if f.arbitration_id != 0x101]
        yield _faults(frames, rng)


def _drive_table(drives: DriveSet) -> dict:
    side = drives.side
    table = {"target": drives.target.tolist(), "last_valid": drives.last_valid.tolist(),
             "enabled": drives.joint_enabled.tolist(), "gripper": drives.close_gripper, "estopped": drives.estopped,
             "counts": vars(side.counts).copy(), "unknown": drives.counters.unknown_frames,
             "other": drives.counters.other_frames, "echo": [side.echo(j) for j in range(1, N + 1)]}
    if side.profile == "secoc":
        table |= {"received": {node: dict(r) for node, r in side.received.items()},
                  "sessions": {node: (s.nonce, s.key) for node, s in side.sessions.items()}}
    else:
        table |= {"counters": dict(side.receiver.last_counter)}
    return table


@pytest.mark.parametrize("profile", ["secoc", "plain"])
def test_the_compiled_command_taker_applies_what_the_drives_rules_apply(profile, buses, monkeypatch):
    _deterministic_challenges(monkeypatch)
    qd_max = np.full(N, 0.5)
    compiled, reference = (DriveSet(bus, N, qdd_max=np.full(N, 10.0), qd_max=qd_max, side=drive_side(profile, KEY, N))
                           for bus in buses)
    sender = can.Bus(interface="virtual", channel=buses[0].channel_info.removeprefix("Virtual bus channel "))
    try:
        for k, burst in enumerate(_commands(profile, compiled, 400, np.random.default_rng(13))):
            now = 10.0 + 0.01 * k
            for msg in burst:
                sender.send(msg)
            compiled.poll(now)
            for msg in burst:
                reference._take(msg, now)
            assert _drive_table(compiled) == _drive_table(reference), k
    finally:
        sender.shutdown()
    taken = compiled.core.table.taken
    assert taken > 0.6 * 400 * N, taken  # the compiled path did the work, not the fallback
    counts = compiled.side.counts
    assert counts.rejected > 0 and counts.counter_gaps > 0  # the faults reached the rules


class _DictStore:
    """A bridge side's command store as dicts, the core not involved (CommandCore's interface)."""

    def open_session(self, node: int, key: bytes) -> dict:
        return {}

    def set_session(self, joint: int, key: bytes | None) -> None:
        pass


@pytest.mark.parametrize("profile", ["secoc", "plain"])
def test_the_cores_joint_commands_are_the_frames_the_profile_makes_one_at_a_time(profile, monkeypatch):
    """A cycle's command frames from the core (joint_commands, in one call) against the same frames
    made one at a time by the profile's rules (joint_command), on a twin bridge side, through
    sessions opened, ended by a disable, ended by a drive's new challenge and opened again: the same
    bytes, the same counters to echo, the same syncs."""
    monkeypatch.setattr(secoc.os, "urandom", lambda n: bytes(range(1, n + 1)))  # both sides draw the same nonces
    _deterministic_challenges(monkeypatch)
    drives = drive_side(profile, KEY, N)
    core, rules = bridge_side(profile, KEY, N), bridge_side(profile, KEY, N)
    rules.commands = _DictStore()  # the twin keeps every counter and freshness in Python dicts
    if profile == "plain":
        rules.counters = {}
    rng = np.random.default_rng(17)
    for k in range(120):
        if profile == "secoc":
            if k == 60:
                drives._new_challenge(2)  # joint 2's drive restarted: its session is gone until the next enable
            for node in [*range(1, N + 1), GRIPPER_NODE]:
                heartbeat = drives.encoder.messages(drives.heartbeat_items(node, NMT_OPERATIONAL, k, 0))[0]
                core.read(heartbeat), rules.read(heartbeat)
        if k in (0, 40, 80):
            assert [m.data for m in core.enable_frames(ENABLE)] == [m.data for m in rules.enable_frames(ENABLE)]
        if k == 30:
            assert [m.data for m in core.enable_frames(DISABLE)] == [m.data for m in rules.enable_frames(DISABLE)]
        # rates and accelerations beyond the DBC's ranges and a NaN too: held as the encoder holds them
        rate, accel = rng.uniform(-3, 3, N), rng.uniform(-50, 50, N)
        rate[k % N] = np.nan if k % 11 == 0 else rate[k % N]
        enable = k % 13 != 0
        made = as_frames(core.joint_commands(rate, accel, enable=enable))
        one_at_a_time = [rules.joint_command(j + 1, rate[j], accel[j], enable=enable) for j in range(N)]
        assert [(f.arbitration_id, f.data) for f in made] == [(m.arbitration_id, bytes(m.data)) for m in one_at_a_time], k
        assert [core.last_counter(j) for j in range(1, N + 1)] == [rules.last_counter(j) for j in range(1, N + 1)]
        assert [m.data for m in core.sync_frames()] == [m.data for m in rules.sync_frames()]
    if profile == "secoc":  # the run went through each kind of session change
        assert sorted(core.sessions) == [*range(1, N + 1), GRIPPER_NODE]


def _first_unhealthy_drive(received_at, estopped, sent_counter, counter_echo, now, timeout_s, max_echo_lag):
    """The drive checks' rule, one joint at a time: any silent drive first, then by joint an e-stop or
    a lag of the 4-bit echoed counter."""
    for j, at in enumerate(received_at):
        if now - at > timeout_s:
            return "silent", j
    for j in range(len(received_at)):
        if estopped[j]:
            return "e-stopped", j
        if (int(sent_counter[j]) - int(counter_echo[j])) & 0xF > max_echo_lag:
            return "lagging", j
    return None


def test_the_cores_drive_check_names_the_drive_the_rules_name():
    from bus_adapters.frame_core import FrameCore

    core = FrameCore("secoc", 6, np.full(6, 3.0), 0.05, 0.01)
    rng = np.random.default_rng(11)
    found = set()
    for _ in range(2000):
        core.received_at[:] = 100.0 - rng.choice([0.0, 0.01, 0.2, np.inf], size=6, p=[0.6, 0.25, 0.1, 0.05])
        core.estopped[:] = rng.random(6) < 0.05
        core.sent_counter[:] = rng.integers(0, 16, 6)
        core.counter_echo[:] = np.where(rng.random(6) < 0.8, core.sent_counter, rng.integers(0, 16, 6))
        lag = int(rng.integers(0, 15))
        expected = _first_unhealthy_drive(core.received_at, core.estopped, core.sent_counter, core.counter_echo,
                                          100.0, 0.1, lag)
        assert core.unhealthy_drive(100.0, 0.1, lag) == expected
        found.add(expected and expected[0])
    assert found == {None, "silent", "e-stopped", "lagging"}  # every outcome was drawn
