"""The drive side of the rig's CAN bus, as the rig emulator runs it: one node per joint and a gripper.

Each drive accepts only command frames that verify under its profile (bus_adapters/secoc.py: signed
in the session that enabled it; plain: CRC and rolling counter), clamps every command to its rate
limit and the DBC's range, follows the commanded rate within its own acceleration limit while
enabled, and holds (decelerates to zero at that limit, then stays) when disabled, e-stopped, or when
no valid command arrived within the watchdog timeout. Drives publish their state every tick and a
heartbeat at 10 Hz.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import can
import numpy as np

from bus_adapters.can_link import CanLinkServer
from bus_adapters.can_protocol import (
    ENABLE,
    ESTOP,
    MAX_COUNTER_STEP,
    NMT_OPERATIONAL,
    PlainDriveSide,
    RejectCounters,
    database,
    drive_side,
)
from bus_adapters.can_transport import BusConfig, open_bus
from bus_adapters.dbc import GRIPPER_NODE, JOINT_COMMAND_SIGNALS, state_node
from bus_adapters.frame_core import DriveCore, as_messages, frames_of, take_in_runs

VELOCITY_RANGE = next(s[7] for s in JOINT_COMMAND_SIGNALS if s[0] == "VelocityCmd")  # the DBC's maximum (rad/s)

HEARTBEAT_PERIOD_S = 0.1
FLOOD_ID = 0x321  # an identifier of no node of the rig (the can_flood fault)


@dataclass
class DriveCounters:
    frames_received: int = 0
    frames_sent: int = 0
    unknown_frames: int = 0
    other_frames: int = 0  # frames of the rig's set that are not for the drives (the bridge's heartbeat)
    watchdog_trips: int = 0
    rejected: RejectCounters = field(default_factory=RejectCounters)

    def as_dict(self) -> dict:
        r = self.rejected
        # frames_received = accepted + the rejected_* counts + unknown_frames + other_frames
        return {"frames_received": self.frames_received, "frames_sent": self.frames_sent,
                "unknown_frames": self.unknown_frames, "other_frames": self.other_frames,
                "watchdog_trips": self.watchdog_trips,
                "accepted": r.accepted, "rejected_bad_crc": r.bad_crc, "rejected_stale_counter": r.stale_counter,
                "rejected_malformed": r.malformed, "rejected_bad_mac": r.bad_mac, "rejected_no_session": r.no_session,
                "counter_gaps": r.counter_gaps, "resyncs": r.resyncs}


class DriveSet:
    """The joint drives and the gripper node behind one CAN bus."""

    def __init__(self, bus: can.BusABC, n_joints: int, qdd_max: np.ndarray, watchdog_s: float = 0.1,
                 silent_joints: tuple[int, ...] = (), qd_max: np.ndarray | None = None, side=None):
        """`side`: the drives' side of the CAN profile (can_protocol.drive_side); plain by default."""
        self.bus, self.n = bus, n_joints
        self.side = side if side is not None else PlainDriveSide(n_joints)
        self._known_ids = {m.frame_id for m in database(self.side.profile).messages}
        self.qdd_max = np.asarray(qdd_max, dtype=float)
        # whatever arrives, a drive runs at most its rate limit, and never beyond the DBC's range
        limit = np.full(n_joints, VELOCITY_RANGE) if qd_max is None else np.asarray(qd_max, dtype=float)
        self.qd_max = np.minimum(limit, VELOCITY_RANGE)
        self.watchdog_s = watchdog_s
        self.counters = DriveCounters(rejected=self.side.counts)
        # the targets, and the profile's command state, live in the frame core's table: its compiled
        # taker of the usual joint commands and the profile's rules (_take) share them
        self.core = DriveCore(self.side.profile, n_joints, self.qd_max, MAX_COUNTER_STEP)
        self.side.attach(self.core)
        self.target = self.core.target  # commanded rates of the last valid frames
        self.last_valid = self.core.last_valid
        self.joint_enabled = np.zeros(n_joints, dtype=bool)
        self.estopped = False
        self.close_gripper = False
        self.tripped = np.zeros(n_joints, dtype=bool)
        self.rate = np.zeros(n_joints)  # what the drives actually run (the plant's servo set points)
        self.silent = set(silent_joints)  # 1-based joints whose transmitters have failed
        self.last_seen = -np.inf  # when the last frame of any kind arrived
        self._next_heartbeat = 0.0
        self._heartbeat_counter = 0
        self._prepared: np.ndarray | None = None  # the next instant's frames
        self._unsent: tuple = ()  # what making them took: the heartbeat's time and counter, the side's state mark

    @property
    def enabled(self) -> bool:
        """Every joint drive is enabled."""
        return bool(self.joint_enabled.all())

    def poll(self, now: float) -> None:
        """Take every frame waiting on the bus: runs of usual joint commands by the frame core, any other
        frame by _take."""
        messages = []
        while (msg := self.bus.recv(0.0)) is not None:
            messages.append(msg)
        if not messages:
            return
        self.counters.frames_received += len(messages)
        self.last_seen = now
        take_in_runs(self.core, frames_of(messages), now, lambda i: self._take(messages[i], now))
        table, counts = self.core.table, self.side.counts
        counts.accepted, counts.counter_gaps = counts.accepted + table.accepted, counts.counter_gaps + table.counter_gaps
        table.accepted = table.counter_gaps = 0

    def _take(self, msg: can.Message, now: float) -> None:
        """One frame with every rule of the profile: what the frame core leaves."""
        command_frame = self.side.node_of(msg.arbitration_id)
        if command_frame is None:
            # what a CAN controller's acceptance filter drops (not bus.set_filters: on a virtual bus
            # a dropped frame ends recv(0) early, leaving the commands queued behind a flood)
            if msg.arbitration_id not in self._known_ids:
                self.counters.unknown_frames += 1
            else:
                self.counters.other_frames += 1
            return
        signals = self.side.accept(msg)
        if signals is None:
            return
        kind, node = command_frame
        if kind == "enable":
            self._enable(node, int(signals["Command"]))
        elif kind == "gripper":
            self.close_gripper = bool(signals["Close"])  # the fingers open again when told (a retry)
        else:
            command = signals["VelocityCmd"] if signals["Enable"] else 0.0
            self.target[node - 1] = min(max(command, -self.qd_max[node - 1]), self.qd_max[node - 1])
            self.last_valid[node - 1] = now

    def _enable(self, node: int, command: int) -> None:
        """An enable, disable or e-stop for one node (0: every node, the plain profile's broadcast).
        An e-stop latches for all drives (one e-stop chain); anything but an enable ends the session."""
        nodes = list(range(1, self.n + 1)) + [GRIPPER_NODE] if node == 0 else [node]
        self.estopped = self.estopped or command == ESTOP
        for n in nodes:
            if n <= self.n:
                self.joint_enabled[n - 1] = command == ENABLE and not self.estopped
            if command != ENABLE:
                self.side.end_session(n)

    def step(self, now: float, dt: float) -> np.ndarray:
        """The joint rates the drives run over the next dt: the command, within the acceleration limit;
        zero (reached at that limit) when holding."""
        stale = now - self.last_valid > self.watchdog_s
        newly = stale & ~self.tripped & np.isfinite(self.last_valid)
        self.counters.watchdog_trips += int(newly.sum())
        self.tripped = stale & np.isfinite(self.last_valid)
        hold = stale | ~self.joint_enabled | self.estopped
        goal = np.where(hold, 0.0, self.target)
        self.rate = self.rate + np.clip(goal - self.rate, -self.qdd_max * dt, self.qdd_max * dt)
        return self.rate.copy()

    def publish(self, now: float, q: np.ndarray, qd: np.ndarray, gripper_closed: float, grasped: bool = False) -> None:
        """State frames of every drive (except silent ones) and the gripper; heartbeats at 10 Hz."""
        self.prepare(now, q, qd, gripper_closed, grasped)
        self.send_prepared()

    def prepare(self, now: float, q: np.ndarray, qd: np.ndarray, gripper_closed: float, grasped: bool = False) -> None:
        """publish's frames of the instant `now`, made now and sent by send_prepared. Made again before
        they were sent (a rig stalled since: its states are to echo the commands taken meanwhile), they
        replace the unsent frames under the same freshness values and heartbeat."""
        side = self.side
        if self._prepared is not None:
            self._next_heartbeat, self._heartbeat_counter, mark = self._unsent
            side.rewind_states(mark)
        self._unsent = (self._next_heartbeat, self._heartbeat_counter, side.state_mark())
        errors = side.counts.rejected + side.counts.counter_gaps
        items = []  # the tick's frames, made by the frame core in one call
        beat = now >= self._next_heartbeat
        if beat:  # first: a bridge that has just started learns the challenges (secoc)
            self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            self._heartbeat_counter += 1
            for node in [j + 1 for j in range(self.n) if j + 1 not in self.silent] + [GRIPPER_NODE]:
                items += side.heartbeat_items(node, NMT_OPERATIONAL, self._heartbeat_counter, errors)
        for j in range(self.n):
            if j + 1 not in self.silent:
                items += side.joint_state_items(j + 1, q[j], qd[j], bool(self.joint_enabled[j]), bool(self.tripped[j]),
                                                self.estopped, errors)
        items += side.gripper_state_items(gripper_closed, self.close_gripper, False, grasped)
        if beat:  # last: each node's whole state freshness, after this tick's states (secoc)
            items += [item for item in side.sync_items() if state_node(item[0]) not in self.silent]
        self._prepared = side.encoder.encode(items)

    def send_prepared(self) -> None:
        """The frames the last publish made, on the bus."""
        if self._prepared is not None:
            frames, self._prepared = self._prepared, None
            self._send(frames)

    def _send(self, frames: np.ndarray) -> None:
        """A frame array on the bus, in order."""
        for frame in as_messages(frames):
            self.bus.send(frame)
        self.counters.frames_sent += len(frames)


# how long a poll waits at most for the link's thread to file the frames that came (s): after a stall
# of the rig's loop, a period's worth or more
INBOUND_PATIENCE_S = 0.002


class CanDrives(DriveSet):
    """The rig's drives as the emulator opens them (bus_adapters/can_joints.py open_rig): with what
    serves their bus (the loopback link) and the can_flood fault, closed by the rig's stack."""

    def __init__(self, settings, rig):
        hil, n = rig.hil, rig.n_joints
        if hil["can_profile"] != "secoc":
            rig.log("rig emulator: WARNING: CAN profile 'plain' (hil.can_profile): the drives accept any frame with a "
                    "right CRC")
        self.server = CanLinkServer(settings.bus.channel, hil["can_remote_port"], settings.key,
                                    profile=hil["can_profile"], log=rig.log) if settings.serve else None
        if self.server is not None:
            rig.stack.callback(self.server.close)
        bus = open_bus(settings.bus)
        rig.stack.callback(bus.shutdown)
        super().__init__(bus, n, rig.qdd_max, hil["drive_timeout_s"], qd_max=rig.qd_max,
                         side=drive_side(hil["can_profile"], settings.key, n))
        self.config = settings.bus
        floods = rig.faults_of("can_flood")
        self.flood = CanFlood(settings.bus, floods, rig.clock) if floods else None
        if self.flood is not None:
            rig.stack.callback(self.flood.close)

    def poll(self, now: float) -> None:
        """On a served link, every frame the bridge has written is filed first: the link's thread, at the
        loop's SCHED_FIFO priority, does not preempt it, and states made before it ran (after a stall, with
        many frames waiting) would echo commands older than those on the wire."""
        if self.server is not None:
            self.server.let_inbound_in(INBOUND_PATIENCE_S)
        super().poll(now)

    def _send(self, frames: np.ndarray) -> None:
        """On a served link straight to the bridge, at once (on the channel they would wait for the link's
        thread, which the tick's physics keeps from the interpreter)."""
        if self.server is None:
            return super()._send(frames)
        if self.server.send(frames):
            self.counters.frames_sent += len(frames)

    def describe(self) -> str:
        served = f" (served on 127.0.0.1:{self.server.port})" if self.server else ""
        return f"CAN {self.config.describe()}{served}"

    def rejected_frames(self) -> int:
        return self.counters.rejected.rejected

    def extra_counts(self) -> dict:
        return {"flood_frames": self.flood.sent if self.flood is not None else 0,
                "link_frames_filtered": self.server.counters.frames_filtered if self.server is not None else 0}


class CanFlood:
    """The `can_flood` fault: another node on the rig's bus sending a foreign identifier at rate_hz
    within each window (of the run's time: `clock()`), in batches of a millisecond."""

    def __init__(self, can_config: BusConfig, faults: list[dict], clock) -> None:
        self.bus = open_bus(can_config)
        self.faults, self.clock = faults, clock
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="can-flood", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        frame = can.Message(arbitration_id=FLOOD_ID, data=b"flooding", is_extended_id=False, is_rx=True)
        # the frame goes straight into every other node's receive queue of the virtual channel: its own
        # send deep-copies each frame per receiver, which at 20k frames/s would load the emulator
        # itself far more than a real bus loads its nodes (they share the one immutable frame)
        queues = [q for q in self.bus.channel if q is not self.bus.queue]
        owed, last = 0.0, time.monotonic()
        while not self._stop.wait(0.001):
            now = time.monotonic()
            t = self.clock()
            active = next((f for f in self.faults if t is not None and f["start_s"] <= t < f["end_s"]), None)
            owed = owed + (now - last) * active["rate_hz"] if active else 0.0
            last = now
            while owed >= 1.0:
                for q in queues:
                    q.put_nowait(frame)
                self.sent += 1
                owed -= 1.0

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.bus.shutdown()
