"""Encoding and checking of the rig's CAN frames (message sets: bus_adapters/dbc.py, through cantools).

Each profile has two sides behind the same methods: the bridge's (`enable_frames`, `joint_command`,
`gripper_command`, `read` for what the drives send) and the drives' (`accept` for what the bridge
sends, `joint_state`, `gripper_state`, `heartbeat`). This module holds the plain profile and what
both share; bus_adapters/secoc.py holds the authenticated one; `bridge_side` and `drive_side` pick.

Plain profile: the bridge signs its command frames (rolling counter + CRC-8 SAE J1850 over the
identifier's low byte and the payload); a drive accepts a command frame only if its CRC is right and
its counter advanced (by 1 to 7 modulo 16: a lost frame is a gap, a repeat or a step backwards is
stale). Everything that is rejected is counted, by reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import can
import cantools

from bus_adapters.dbc import (
    ENABLE_ID,
    GRIPPER_COMMAND_ID,
    GRIPPER_NODE,
    GRIPPER_STATE_ID,
    HEARTBEAT_BASE,
    JOINT_COMMAND_BASE,
    JOINT_STATE_BASE,
    database,
)
from bus_adapters.frame_core import CommandCore, MessageEncoder
from bus_adapters.transports import SetupError

ENABLE, DISABLE, ESTOP = 1, 0, 2
NMT_OPERATIONAL = 5
MAX_COUNTER_STEP = 7  # a counter may skip lost frames, but not by half its range or more


class ProfileMismatch(SetupError):
    """The rig and the bridge speak different CAN profiles (hil.can_profile): refused at start."""


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8 = _crc8_table()


def crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850: polynomial 0x1D, initial value 0xFF, final XOR 0xFF (check "123456789" -> 0x4B)."""
    crc = 0xFF
    for b in data:
        crc = _CRC8[crc ^ b]
    return crc ^ 0xFF


def frame_crc(arbitration_id: int, payload: bytes) -> int:
    """The CRC of a command frame: over the identifier's low byte (so a frame for one joint cannot pass
    for another's) and every payload byte but the last, which carries the CRC."""
    return crc8_j1850(bytes([arbitration_id & 0xFF]) + payload[:-1])


def _message(frame_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)


class JointCommandFrames:
    """The joint command frames, as both profiles' bridge sides make them: a frame per joint from the
    frame core's encoder (`_encoder`), signed or counted as the profile's `_command_signing(joint)`
    says (the key or None, then the freshness value or counter)."""

    def _command_items(self, joints, velocity, acceleration, enable: bool) -> list[tuple]:
        return [(JOINT_COMMAND_BASE + joint, {"VelocityCmd": velocity[i], "AccelCmd": acceleration[i], "Enable": int(enable)},
                 *self._command_signing(joint)) for i, joint in enumerate(joints)]

    def joint_commands(self, velocity, acceleration, enable: bool = True):
        """The command frames of joints 1..len(velocity), as a frame array, made by the frame core in one
        call (`commands`, a CommandCore: the same frames as joint_command's, from the same counters)."""
        return self.commands.make(velocity, acceleration, enable)

    def joint_command(self, joint: int, velocity: float, acceleration: float = 0.0, enable: bool = True) -> can.Message:
        return self._encoder().messages(self._command_items([joint], [velocity], [acceleration], enable))[0]


class CommandSigner(JointCommandFrames):
    """The bridge side of the plain profile: command frames with rolling counters and CRCs."""

    profile = "plain"

    def __init__(self) -> None:
        self.commands = CommandCore(self.profile)
        self.counters = self.commands.sent  # frame id -> last counter sent (the joints' in the core)
        self.last_reject: str | None = None  # why read() refused its last frame

    def ready(self) -> bool:
        """Whether enable frames can be made now (the plain profile needs nothing from the drives)."""
        return True

    def enable_frames(self, command: int) -> list[can.Message]:
        return [self.enable(command)]

    def last_counter(self, joint: int) -> int:
        """The 4-bit counter of the last command frame for a joint (what its drive echoes)."""
        return self.counters.get(JOINT_COMMAND_BASE + joint, 0)

    def read(self, msg: can.Message) -> tuple[str, dict] | None:
        decoded = decode(msg)
        self.last_reject = None if decoded is not None else "malformed"
        return decoded

    def sync_frames(self) -> list[can.Message]:
        return []  # no freshness to resynchronise

    def _signed(self, frame_id: int, signals: dict) -> can.Message:
        return plain_encoder().messages([(frame_id, signals, None, self._next_counter(frame_id))])[0]

    def _next_counter(self, frame_id: int) -> int:
        counter = (self.counters.get(frame_id, 0) + 1) & 0xF
        self.counters[frame_id] = counter
        return counter

    def _encoder(self) -> MessageEncoder:
        return plain_encoder()

    def _command_signing(self, joint: int) -> tuple[None, int]:
        return None, self._next_counter(JOINT_COMMAND_BASE + joint)

    def gripper_command(self, close: bool) -> can.Message:
        return self._signed(GRIPPER_COMMAND_ID, {"Close": int(close)})

    def enable(self, command: int) -> can.Message:
        return self._signed(ENABLE_ID, {"Command": command})


@dataclass
class RejectCounters:
    bad_crc: int = 0
    stale_counter: int = 0  # repeated or stepped backwards
    malformed: int = 0  # wrong length
    bad_mac: int = 0  # secoc: forged, corrupted, replayed or reordered
    no_session: int = 0  # secoc: a command for a node that no session has enabled
    counter_gaps: int = 0  # frames that never arrived (accepted frames with a skipped counter)
    resyncs: int = 0  # secoc: sync frames that moved a receiver's freshness forward past lost frames
    # secoc: state frames before their node's heartbeat and StateSync told the key and the freshness (a
    # receiver that joins a running bus: up to a heartbeat period of them); not in `rejected`
    unsynced: int = 0
    accepted: int = 0

    def refuse(self, reason: str) -> None:
        """Count one frame refused for `reason` (a verifier's verdict; "stale" is a stale counter)."""
        name = "stale_counter" if reason == "stale" else reason
        setattr(self, name, getattr(self, name) + 1)

    @property
    def rejected(self) -> int:
        return self.bad_crc + self.stale_counter + self.malformed + self.bad_mac + self.no_session


@dataclass
class CommandReceiver:
    """The drive side: accepts a command frame once, in order, uncorrupted; counts the rest."""

    counts: RejectCounters = field(default_factory=RejectCounters)
    last_counter: dict[int, int] = field(default_factory=dict)

    def accept(self, msg: can.Message) -> dict | None:
        """The decoded signals of a valid command frame, or None (and a count) for a rejected one."""
        db_msg = database().get_message_by_frame_id(msg.arbitration_id)
        data = bytes(msg.data)
        if len(data) != db_msg.length:
            self.counts.malformed += 1
            return None
        if frame_crc(msg.arbitration_id, data) != data[-1]:
            self.counts.bad_crc += 1
            return None
        signals = db_msg.decode(data, scaling=True)
        counter = int(signals["Counter"])
        last = self.last_counter.get(msg.arbitration_id)
        if last is not None:
            step = (counter - last) & 0xF
            if step == 0 or step > MAX_COUNTER_STEP:
                self.counts.stale_counter += 1
                return None
            self.counts.counter_gaps += step - 1
        self.last_counter[msg.arbitration_id] = counter
        self.counts.accepted += 1
        return signals


class PlainDriveSide:
    """The drives' side of the plain profile: one receiver for all nodes, unsigned state frames."""

    profile = "plain"

    def __init__(self, n_joints: int) -> None:
        self.n = n_joints
        self.receiver = CommandReceiver()
        self.counts = self.receiver.counts

    def node_of(self, frame_id: int) -> tuple[str, int] | None:
        """("enable", 0) for the broadcast enable (every node), ("joint", j), ("gripper", 7); None for a
        frame that is not a command."""
        if frame_id == ENABLE_ID:
            return "enable", 0
        if frame_id == GRIPPER_COMMAND_ID:
            return "gripper", GRIPPER_NODE
        if JOINT_COMMAND_BASE < frame_id <= JOINT_COMMAND_BASE + self.n:
            return "joint", frame_id - JOINT_COMMAND_BASE
        return None

    def accept(self, msg: can.Message) -> dict | None:
        return self.receiver.accept(msg)

    def attach(self, core) -> None:
        """Keep the joints' command counters in the frame core's drive table (frame_core.DriveCore),
        which takes the usual joint commands."""
        core.counters.update(self.receiver.last_counter)
        self.receiver.last_counter = core.counters

    def state_mark(self) -> None:
        """What making state frames uses up (nothing: plain states carry no freshness)."""

    def rewind_states(self, mark: None) -> None:
        """Back to `mark`, for unsent state frames made again."""

    def echo(self, joint: int) -> int:
        return self.receiver.last_counter.get(JOINT_COMMAND_BASE + joint, 0)

    def end_session(self, node: int) -> None:
        pass  # no sessions

    encoder = property(lambda self: plain_encoder())

    def joint_state_items(self, joint: int, position: float, velocity: float, enabled: bool, watchdog: bool,
                          estopped: bool, command_errors: int) -> list[tuple]:
        return [_joint_state_item(joint, position, velocity, enabled, watchdog, estopped, self.echo(joint), command_errors)]

    def gripper_state_items(self, closed_fraction: float, closing: bool, watchdog: bool, grasped: bool) -> list[tuple]:
        return [_gripper_state_item(closed_fraction, closing, watchdog, grasped)]

    def sync_items(self) -> list[tuple]:
        return []  # no freshness to resynchronise

    def heartbeat_items(self, node: int, state: int, counter: int, command_errors: int) -> list[tuple]:
        return [_heartbeat_item(node, state, counter)]


def bridge_side(profile: str, key: bytes | None, n_joints: int):
    """The bridge's side of a CAN profile ("secoc" needs the rig key)."""
    if profile == "plain":
        return CommandSigner()
    from bus_adapters.secoc import SecocBridge

    return SecocBridge(key, tuple(range(1, n_joints + 1)) + (GRIPPER_NODE,))


def drive_side(profile: str, key: bytes | None, n_joints: int):
    """The drives' side of a CAN profile ("secoc" needs the rig key)."""
    if profile == "plain":
        return PlainDriveSide(n_joints)
    from bus_adapters.secoc import SecocDrives

    return SecocDrives(key, n_joints)


@cache
def plain_encoder() -> MessageEncoder:
    """The frame core's encoder of the plain profile's messages."""
    return MessageEncoder("plain")


def _joint_state_item(joint: int, position: float, velocity: float, enabled: bool, watchdog: bool, estopped: bool,
                      counter_echo: int, command_errors: int) -> tuple:
    return (JOINT_STATE_BASE + joint, {"Position": position, "Velocity": velocity, "Enabled": int(enabled),
                                       "WatchdogTripped": int(watchdog), "EStopped": int(estopped),
                                       "CounterEcho": counter_echo & 0xF, "CommandErrors": command_errors & 0xFF}, None, 0)


def _gripper_state_item(closed_fraction: float, closing: bool, watchdog: bool, grasped: bool) -> tuple:
    return (GRIPPER_STATE_ID, {"ClosedFraction": closed_fraction, "Closing": int(closing),
                               "WatchdogTripped": int(watchdog), "Grasped": int(grasped)}, None, 0)


def _heartbeat_item(node: int, state: int, counter: int) -> tuple:
    return (HEARTBEAT_BASE + node, {"State": state, "Counter": counter & 0xFF}, None, 0)


def joint_state(joint: int, position: float, velocity: float, enabled: bool, watchdog: bool, estopped: bool,
                counter_echo: int, command_errors: int) -> can.Message:
    return plain_encoder().messages([_joint_state_item(joint, position, velocity, enabled, watchdog, estopped,
                                                       counter_echo, command_errors)])[0]


def gripper_state(closed_fraction: float, closing: bool, watchdog: bool, grasped: bool = False) -> can.Message:
    return plain_encoder().messages([_gripper_state_item(closed_fraction, closing, watchdog, grasped)])[0]


def heartbeat(node: int, state: int, counter: int) -> can.Message:
    return plain_encoder().messages([_heartbeat_item(node, state, counter)])[0]


def decode(msg: can.Message, profile: str = "plain") -> tuple[str, dict] | None:
    """(message name, signals) of any frame of the profile's set, unverified; None for a frame it does
    not know or that does not decode."""
    try:
        db_msg = database(profile).get_message_by_frame_id(msg.arbitration_id)
        if len(msg.data) != db_msg.length:
            return None
        return db_msg.name, db_msg.decode(bytes(msg.data), scaling=True)
    except (KeyError, ValueError, cantools.database.errors.DecodeError):
        return None
