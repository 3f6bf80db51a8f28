"""The authenticated CAN profile, in the manner of AUTOSAR SecOC (message set: grapple_rig.dbc).

Keys, all derived from the rig secret K (the key file of bus_adapters/can_link.py) with HMAC-SHA256:
- each node (drives 1..6, gripper 7) draws a random 32-bit challenge at start and after every session
  it ends, and publishes it in its heartbeat;
- its state key, K_state = HMAC(K, "state" | node | challenge), signs what the node sends;
- the bridge opens a session on a node with a SessionEnable frame carrying its own 24-bit nonce and a
  MAC under K_session = HMAC(K, "session" | node | challenge | nonce); every later command to the
  node is signed with K_session. A node accepts commands only from the session that enabled it; a
  disable or an e-stop ends the session and draws a new challenge, so no recorded frame of any
  earlier session verifies again.
Every signed frame carries the low bits of a 64-bit freshness counter (the receiver rebuilds the
rest: the next value with those low bits after the last one accepted) and a truncated MAC over
identifier, full freshness and the bytes before the MAC, in the frame's last bytes. A corrupted,
forged, replayed or reordered frame does not verify and is counted; a skipped freshness value is a
lost frame, counted as a gap (what the plain profile's CRC and counter did). Commands count per
identifier; a node's state frames (JointState and JointRate of one tick, or GripperState) share one
counter. A receiver that lost more frames than the low bits tell apart would verify nothing again,
so each sender also sends its counter's low 32 bits, signed, at 10 Hz (StateSync from the nodes,
CommandSync from the bridge): the receiver moves forward to it and counts the frames between as lost.
"""

from __future__ import annotations

import hashlib
import hmac
import os
from collections.abc import MutableMapping
from dataclasses import dataclass, field

import can

from bus_adapters.can_protocol import DISABLE, ENABLE, JointCommandFrames, RejectCounters, database
from bus_adapters.dbc import (
    COMMAND_SYNC_BASE,
    GRIPPER_COMMAND_ID,
    GRIPPER_NODE,
    GRIPPER_STATE_ID,
    HEARTBEAT_BASE,
    JOINT_COMMAND_BASE,
    JOINT_RATE_BASE,
    JOINT_STATE_BASE,
    SESSION_ENABLE_BASE,
    STATE_SYNC_BASE,
    command_frame_id,
    state_frame_ids,
    state_node,
)
from bus_adapters.frame_core import CommandCore, MessageEncoder

LABEL = b"grapple-secoc/1 "


def _derive(key: bytes, purpose: bytes, *parts: bytes) -> bytes:
    return hmac.new(key, LABEL + purpose + b"".join(parts), hashlib.sha256).digest()[:16]


def state_key(rig_key: bytes, node: int, challenge: int) -> bytes:
    return _derive(rig_key, b"state", bytes([node]), challenge.to_bytes(4, "big"))


def session_key(rig_key: bytes, node: int, challenge: int, nonce: int) -> bytes:
    return _derive(rig_key, b"session", bytes([node]), challenge.to_bytes(4, "big"), nonce.to_bytes(3, "big"))


def frame_mac(key: bytes, frame_id: int, freshness: int, head: bytes, length: int) -> bytes:
    """The truncated MAC of a frame whose bytes before the MAC are `head`."""
    message = frame_id.to_bytes(2, "big") + freshness.to_bytes(8, "big") + head
    return hmac.digest(key, message, "sha256")[:length]  # one-shot: a third cheaper than hmac.new per frame


def next_freshness(last: int, low_bits: int, bits: int) -> int:
    """The first freshness value after `last` whose low `bits` bits are `low_bits`."""
    size = 1 << bits
    candidate = (last & ~(size - 1)) | low_bits
    return candidate + size if candidate <= last else candidate


@dataclass(frozen=True)
class _Layout:
    """Where a message's freshness and MAC are (MAC: the last `mac_bytes` bytes)."""

    fresh_bits: int
    mac_bytes: int


def _layouts() -> dict[int, _Layout]:
    out = {}
    for m in database("secoc").messages:
        signals = {s.name: s for s in m.signals}
        if "MAC" in signals:
            out[m.frame_id] = _Layout(signals["Freshness"].length, signals["MAC"].length // 8)
    return out


class _Codec:
    """Encodes and verifies the signed frames of the secoc message set."""

    def __init__(self) -> None:
        self.db = database("secoc")
        self.messages = {m.frame_id: m for m in self.db.messages}
        self.layouts = _layouts()
        self.encoder = MessageEncoder("secoc")  # the frame core makes every frame

    def sign(self, frame_id: int, signals: dict, key: bytes, freshness: int) -> can.Message:
        """The signed frame; every value is first held within its signal's DBC range (what it can carry)."""
        return self.encoder.messages([(frame_id, signals, key, freshness)])[0]

    def verify(self, msg: can.Message, key: bytes | None, last: int, sync: bool = False) -> tuple[int, dict] | str:
        """(full freshness, signals) of a frame that verifies under key after freshness `last`; else why
        not. `sync`: a sync frame, whose freshness carries the sender's counter as it is (the low 32
        bits): not behind `last` (a replayed older sync is "stale")."""
        frame_id, data = msg.arbitration_id, bytes(msg.data)
        message, layout = self.messages.get(frame_id), self.layouts.get(frame_id)
        if message is None or layout is None or len(data) != message.length:
            return "malformed"
        if key is None:
            return "no_session"
        signals = message.decode(data, scaling=True, decode_choices=False)
        low = int(signals["Freshness"])
        if sync:
            freshness = (last & ~((1 << layout.fresh_bits) - 1)) | low
            if freshness < last:
                return "stale"
        else:
            freshness = next_freshness(last, low, layout.fresh_bits)
        expected = frame_mac(key, frame_id, freshness, data[: -layout.mac_bytes], layout.mac_bytes)
        if not hmac.compare_digest(expected, data[-layout.mac_bytes:]):
            return "bad_mac"
        return freshness, signals

    def resync(self, msg: can.Message, key: bytes | None, last: int, counts: RejectCounters) -> int | str:
        """A sync frame's whole freshness, not behind `last`: the lost frames it skips are counted as a gap
        (and a resync) in `counts`; or why it does not verify, counted there too."""
        verdict = self.verify(msg, key, last, sync=True)
        if isinstance(verdict, str):
            counts.refuse(verdict)
            return verdict
        freshness = verdict[0]
        if freshness > last:
            counts.counter_gaps += freshness - last
            counts.resyncs += 1
        return freshness

    def plain(self, frame_id: int, signals: dict) -> can.Message:
        return self.encoder.messages([(frame_id, signals, None, 0)])[0]


@dataclass
class _BridgeSession:
    nonce: int
    key: bytes
    sent: MutableMapping[int, int] = field(default_factory=dict)  # frame id -> last freshness sent


class SecocBridge(JointCommandFrames):
    """The bridge's side: opens a session on each node, signs commands, verifies states."""

    profile = "secoc"

    def __init__(self, rig_key: bytes, nodes: tuple[int, ...] = ()) -> None:
        self.rig_key = rig_key
        self.codec = _Codec()
        self.challenges: dict[int, int] = {}  # node -> its current challenge (from its heartbeat)
        self.state_keys: dict[int, bytes] = {}
        self.received: dict[int, int] = {}  # state frame id -> last freshness accepted
        self.sessions: dict[int, _BridgeSession] = {}  # opened and ended through _open_session and _end_session
        self.commands = CommandCore(self.profile)  # the joints' command freshness and session keys, for the frame core
        self.nodes = nodes  # the nodes to enable (set by the link: its joints and the gripper)
        self.rejected = RejectCounters()
        self.last_reject: str | None = None  # why read() refused its last frame

    def ready(self) -> bool:
        """Whether every node's challenge is known (sessions can be opened)."""
        return all(n in self.challenges for n in self.nodes)

    def _signed(self, node: int, frame_id: int, signals: dict) -> can.Message:
        session = self.sessions.get(node)
        if session is None:  # no session (never enabled, or ended): a frame no drive accepts, counted there
            return self.codec.sign(frame_id, signals, bytes(16), 1)
        freshness = session.sent.get(frame_id, 0) + 1
        session.sent[frame_id] = freshness
        return self.codec.sign(frame_id, signals, session.key, freshness)

    def enable_frames(self, command: int) -> list[can.Message]:
        """One SessionEnable per node: a new session where there is none (enable or e-stop), else
        within the session; a disable or an e-stop ends it (the node draws a new challenge)."""
        frames = []
        for node in self.nodes:
            frame_id = SESSION_ENABLE_BASE + node
            session = self.sessions.get(node)
            if session is None:
                if command == DISABLE or node not in self.challenges:
                    continue  # nothing to disable; a node we have not heard from cannot be opened
                nonce = int.from_bytes(os.urandom(3), "big")
                session = self._open_session(node, nonce, session_key(self.rig_key, node, self.challenges[node], nonce))
                frames.append(self.codec.sign(frame_id, {"Command": command, "BridgeNonce": nonce}, session.key, 0))
            else:
                frames.append(self._signed(node, frame_id, {"Command": command, "BridgeNonce": session.nonce}))
            if command != ENABLE:
                self._end_session(node)
        return frames

    def _open_session(self, node: int, nonce: int, key: bytes) -> _BridgeSession:
        """A new session on a node: its commands' freshness from 0 (a joint's kept by the frame core)."""
        session = _BridgeSession(nonce, key, self.commands.open_session(node, key))
        self.sessions[node] = session
        return session

    def _end_session(self, node: int) -> None:
        if self.sessions.pop(node, None) is not None:
            self.commands.set_session(node, None)

    def _next_freshness(self, frame_id: int) -> int:
        session = self.sessions.get(frame_id - JOINT_COMMAND_BASE)
        if session is None:  # as in _signed: a frame no drive accepts, counted there
            return 1
        session.sent[frame_id] = freshness = session.sent.get(frame_id, 0) + 1
        return freshness

    def _command_key(self, joint: int) -> bytes:
        session = self.sessions.get(joint)
        return bytes(16) if session is None else session.key

    def _encoder(self) -> MessageEncoder:
        return self.codec.encoder

    def _command_signing(self, joint: int) -> tuple[bytes, int]:
        return self._command_key(joint), self._next_freshness(JOINT_COMMAND_BASE + joint)

    def gripper_command(self, close: bool) -> can.Message:
        return self._signed(GRIPPER_NODE, GRIPPER_COMMAND_ID, {"Close": int(close)})

    def last_counter(self, joint: int) -> int:
        session = self.sessions.get(joint)
        return 0 if session is None else session.sent.get(JOINT_COMMAND_BASE + joint, 0) & 0xF

    def sync_frames(self) -> list[can.Message]:
        """A CommandSync per node in session: the whole freshness of its commands, signed."""
        frames = []
        for node, session in self.sessions.items():
            sent = session.sent.get(command_frame_id(node), 0)
            if sent:
                frames.append(self.codec.sign(COMMAND_SYNC_BASE + node, {}, session.key, sent))
        return frames

    def _refuse(self, verdict: str) -> None:
        self.last_reject = verdict
        self.rejected.refuse(verdict)

    def _resync(self, msg: can.Message, node: int) -> tuple[str, dict] | None:
        ids = state_frame_ids(node)
        freshness = self.codec.resync(msg, self.state_keys.get(node), max(self.received.get(i, 0) for i in ids),
                                      self.rejected)
        if isinstance(freshness, str):
            self.last_reject = freshness
            return None
        for i in ids:
            self.received[i] = max(self.received.get(i, 0), freshness)
        return self.codec.messages[msg.arbitration_id].name, {"Freshness": freshness}

    def read(self, msg: can.Message) -> tuple[str, dict] | None:
        """(message name, signals) of a frame from the drives that verifies (heartbeats carry no MAC:
        a forged one can at most stop the run); None otherwise, counted by reason (`last_reject`)."""
        frame_id = msg.arbitration_id
        message = self.codec.messages.get(frame_id)
        if message is None or len(msg.data) != message.length:
            self._refuse("malformed")
            return None
        if frame_id >= HEARTBEAT_BASE:
            signals = message.decode(bytes(msg.data), scaling=True, decode_choices=False)
            node = frame_id - HEARTBEAT_BASE
            challenge = int(signals.get("Challenge", 0))
            if "Challenge" in signals and self.challenges.get(node) != challenge:
                self.challenges[node] = challenge
                self.state_keys[node] = state_key(self.rig_key, node, challenge)
                for i in state_frame_ids(node):
                    self.received.pop(i, None)
                self._end_session(node)  # the node has left our session (restarted, or ended it)
            return message.name, signals
        node = state_node(frame_id)
        if node is None:
            self._refuse("malformed")  # a frame the drives do not send
            return None
        if STATE_SYNC_BASE < frame_id:
            return self._resync(msg, node)
        last = self.received.get(frame_id)
        verdict = self.codec.verify(msg, self.state_keys.get(node), last or 0)
        if isinstance(verdict, str):
            if last is None:  # joined a running bus: no key, or no freshness, until the node's heartbeat and sync
                self.last_reject = "unsynced"
                self.rejected.unsynced += 1
                return None
            self._refuse(verdict)
            return None
        freshness, signals = verdict
        self.rejected.counter_gaps += freshness - self.received.get(frame_id, 0) - 1
        self.received[frame_id] = freshness
        return message.name, signals


class SecocDrives:
    """The drives' side: each node's challenge and session; verifies commands, signs states."""

    profile = "secoc"

    def __init__(self, rig_key: bytes, n_joints: int) -> None:
        self.rig_key, self.n = rig_key, n_joints
        self.codec = _Codec()
        self.counts = RejectCounters()
        self.challenges: dict[int, int] = {}
        self.state_keys: dict[int, bytes] = {}
        self.sent: dict[int, int] = {}  # node -> last freshness of its state frames
        self.sessions: dict[int, _BridgeSession] = {}
        self.received: dict[int, dict[int, int]] = {}  # node -> command frame id -> last freshness accepted
        self.echoes: dict[int, int] = {}
        self._core = None  # the frame core's drive table, once attached

    def attach(self, core) -> None:
        """Keep the joints' command state (sessions' keys, freshness values, echoes) in the frame core's
        drive table (frame_core.DriveCore), which takes the usual joint commands."""
        for joint in range(1, self.n + 1):
            core.received[joint].update(self.received.get(joint, {}))
            self.received[joint] = core.received[joint]
        core.echoes.update(self.echoes)
        self.echoes = core.echoes
        for node, session in self.sessions.items():
            core.set_session(node, session.key)
        self._core = core

    def _session_changed(self, node: int) -> None:
        if self._core is not None:
            session = self.sessions.get(node)
            self._core.set_session(node, None if session is None else session.key)

    def _challenge(self, node: int) -> int:
        if node not in self.challenges:
            self._new_challenge(node)
        return self.challenges[node]

    def _new_challenge(self, node: int) -> None:
        self.challenges[node] = int.from_bytes(os.urandom(4), "big")
        self.state_keys[node] = state_key(self.rig_key, node, self.challenges[node])
        self.sent.pop(node, None)

    def node_of(self, frame_id: int) -> tuple[str, int] | None:
        """("enable", node), ("sync", node), ("joint", j) or ("gripper", 7) for a frame of the bridge's;
        None for any other."""
        for kind, base in (("enable", SESSION_ENABLE_BASE), ("sync", COMMAND_SYNC_BASE)):
            if base < frame_id <= base + self.n or frame_id == base + GRIPPER_NODE:
                return kind, frame_id - base
        if frame_id == GRIPPER_COMMAND_ID:
            return "gripper", GRIPPER_NODE
        if JOINT_COMMAND_BASE < frame_id <= JOINT_COMMAND_BASE + self.n:
            return "joint", frame_id - JOINT_COMMAND_BASE
        return None

    def session_open(self, node: int) -> bool:
        return node in self.sessions

    def end_session(self, node: int) -> None:
        """The node leaves its session: a new challenge, so nothing of the old session verifies again."""
        self.sessions.pop(node, None)
        self._session_changed(node)
        self._new_challenge(node)

    def accept(self, msg: can.Message) -> dict | None:
        """The signals of a command frame that verifies in its node's session (a SessionEnable may open
        one); None, counted by reason, for everything else."""
        frame_id = msg.arbitration_id
        kind, node = self.node_of(frame_id) or (None, 0)
        message = self.codec.messages.get(frame_id)
        if message is None or len(msg.data) != message.length:
            self.counts.malformed += 1
            return None
        session = self.sessions.get(node)
        if kind == "sync":
            self._resync(msg, node, session)
            return None
        if kind == "enable":
            signals = message.decode(bytes(msg.data), scaling=True, decode_choices=False)
            nonce = int(signals["BridgeNonce"])
            if session is None or nonce != session.nonce:  # a new session: its key is bound to our challenge
                if int(signals["Freshness"]) != 0 or int(signals["Command"]) == DISABLE:
                    self.counts.no_session += 1
                    return None
                opened = _BridgeSession(nonce, session_key(self.rig_key, node, self._challenge(node), nonce))
                verdict = self.codec.verify(msg, opened.key, -1)  # freshness 0
                if isinstance(verdict, str):
                    self.counts.bad_mac += 1
                    return None
                self.sessions[node] = opened
                self._session_changed(node)
                received = self.received.setdefault(node, {})
                received.clear()  # the new session's frames count from 0
                received[frame_id] = 0
                self.counts.accepted += 1
                return verdict[1]
        received = self.received.setdefault(node, {})
        verdict = self.codec.verify(msg, None if session is None else session.key, received.get(frame_id, 0))
        if isinstance(verdict, str):
            self.counts.refuse(verdict)
            return None
        freshness, signals = verdict
        self.counts.counter_gaps += freshness - received.get(frame_id, 0) - 1
        received[frame_id] = freshness
        self.echoes[frame_id] = freshness & 0xF
        self.counts.accepted += 1
        return signals

    def _resync(self, msg: can.Message, node: int, session: _BridgeSession | None) -> None:
        """A CommandSync: the node's command freshness moved forward to the bridge's (the frames between
        were lost), if it verifies in the node's session."""
        received = self.received.setdefault(node, {})
        frame_id = command_frame_id(node)
        freshness = self.codec.resync(msg, None if session is None else session.key, received.get(frame_id, 0), self.counts)
        if not isinstance(freshness, str):
            self.counts.accepted += 1  # an authentic frame, whether or not it moved anything
            received[frame_id] = max(received.get(frame_id, 0), freshness)

    def echo(self, joint: int) -> int:
        return self.echoes.get(JOINT_COMMAND_BASE + joint, 0)

    @property
    def encoder(self) -> MessageEncoder:
        return self.codec.encoder

    def state_mark(self) -> tuple[dict[int, int], dict[int, int]]:
        """What making state frames uses up: each node's state freshness (under its challenge)."""
        return dict(self.sent), dict(self.challenges)

    def rewind_states(self, mark: tuple[dict[int, int], dict[int, int]]) -> None:
        """Back to `mark`, for unsent state frames made again: the freshness values they took are taken
        again, except a node's whose challenge has changed since (its freshness began anew)."""
        sent, challenges = mark
        for node in list(self.sent):
            if self.challenges.get(node) != challenges.get(node):
                continue
            if node in sent:
                self.sent[node] = sent[node]
            else:
                del self.sent[node]

    def _next_state_freshness(self, node: int) -> int:
        self._challenge(node)
        self.sent[node] = self.sent.get(node, 0) + 1
        return self.sent[node]

    def joint_state_items(self, joint: int, position: float, velocity: float, enabled: bool, watchdog: bool,
                          estopped: bool, command_errors: int) -> list[tuple]:
        """The JointState and the JointRate of one tick, under one freshness value (encoder items)."""
        freshness, key = self._next_state_freshness(joint), self.state_keys[joint]
        return [(JOINT_STATE_BASE + joint, {"Position": position, "Enabled": int(enabled), "WatchdogTripped": int(watchdog),
                                            "EStopped": int(estopped), "CounterEcho": self.echo(joint)}, key, freshness),
                (JOINT_RATE_BASE + joint, {"Velocity": velocity}, key, freshness)]

    def gripper_state_items(self, closed_fraction: float, closing: bool, watchdog: bool, grasped: bool) -> list[tuple]:
        freshness = self._next_state_freshness(GRIPPER_NODE)
        return [(GRIPPER_STATE_ID, {"ClosedFraction": closed_fraction, "Closing": int(closing),
                                    "WatchdogTripped": int(watchdog), "Grasped": int(grasped)},
                 self.state_keys[GRIPPER_NODE], freshness)]

    def sync_items(self) -> list[tuple]:
        """A StateSync per node that has sent states: the whole freshness of its state frames, signed."""
        return [(STATE_SYNC_BASE + node, {}, self.state_keys[node], sent) for node, sent in self.sent.items()]

    def heartbeat_items(self, node: int, state: int, counter: int, command_errors: int) -> list[tuple]:
        return [(HEARTBEAT_BASE + node, {"State": state, "Counter": counter & 0xFF, "Challenge": self._challenge(node),
                                         "CommandErrors": command_errors & 0xFF}, None, 0)]

