"""The drive side of the rig's CAN bus, as the rig emulator runs it: one node per joint and a gripper.

Each drive accepts only signed, in-order command frames (can_protocol.CommandReceiver), follows the
commanded rate within its own acceleration limit while enabled, and holds (decelerates to zero at
that limit, then stays) when disabled, e-stopped, or when no valid command arrived within the
watchdog timeout. Drives publish their state every tick and a heartbeat at 10 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can
import numpy as np

from bus_adapters.can_protocol import ENABLE, ESTOP, NMT_OPERATIONAL, CommandReceiver, RejectCounters, decode, gripper_state, heartbeat, joint_state
from bus_adapters.dbc import ENABLE_ID, GRIPPER_COMMAND_ID, GRIPPER_NODE, JOINT_COMMAND_BASE, JOINT_COMMAND_SIGNALS

VELOCITY_RANGE = next(s[7] for s in JOINT_COMMAND_SIGNALS if s[0] == "VelocityCmd")  # the DBC's maximum (rad/s)

HEARTBEAT_PERIOD_S = 0.1


@dataclass
class DriveCounters:
    frames_received: int = 0
    frames_sent: int = 0
    unknown_frames: int = 0
    watchdog_trips: int = 0
    rejected: RejectCounters = field(default_factory=RejectCounters)

    def as_dict(self) -> dict:
        r = self.rejected
        return {"frames_received": self.frames_received, "frames_sent": self.frames_sent,
                "unknown_frames": self.unknown_frames, "watchdog_trips": self.watchdog_trips,
                "accepted": r.accepted, "rejected_bad_crc": r.bad_crc, "rejected_stale_counter": r.stale_counter,
                "rejected_malformed": r.malformed, "counter_gaps": r.counter_gaps}


class DriveSet:
    """The joint drives and the gripper node behind one CAN bus."""

    def __init__(self, bus: can.BusABC, n_joints: int, qdd_max: np.ndarray, watchdog_s: float = 0.1,
                 silent_joints: tuple[int, ...] = (), qd_max: np.ndarray | None = None):
        self.bus, self.n = bus, n_joints
        self.qdd_max = np.asarray(qdd_max, dtype=float)
        # whatever arrives, a drive runs at most its rate limit, and never beyond the DBC's range
        limit = np.full(n_joints, VELOCITY_RANGE) if qd_max is None else np.asarray(qd_max, dtype=float)
        self.qd_max = np.minimum(limit, VELOCITY_RANGE)
        self.watchdog_s = watchdog_s
        self.receiver = CommandReceiver()
        self.counters = DriveCounters(rejected=self.receiver.counts)
        self.target = np.zeros(n_joints)  # commanded rates of the last valid frames
        self.last_valid = np.full(n_joints, -np.inf)
        self.echo = np.zeros(n_joints, dtype=int)
        self.enabled = False
        self.estopped = False
        self.close_gripper = False
        self.tripped = np.zeros(n_joints, dtype=bool)
        self.rate = np.zeros(n_joints)  # what the drives actually run (the plant's servo set points)
        self.silent = set(silent_joints)  # 1-based joints whose transmitters have failed
        self.last_seen = -np.inf  # when the last frame of any kind arrived
        self._next_heartbeat = 0.0
        self._heartbeat_counter = 0

    def poll(self, now: float) -> None:
        """Take every frame waiting on the bus."""
        while (msg := self.bus.recv(0.0)) is not None:
            self.counters.frames_received += 1
            self.last_seen = now
            fid = msg.arbitration_id
            if fid == ENABLE_ID or fid == GRIPPER_COMMAND_ID or JOINT_COMMAND_BASE < fid <= JOINT_COMMAND_BASE + self.n:
                signals = self.receiver.accept(msg)
                if signals is None:
                    continue
                if fid == ENABLE_ID:
                    command = int(signals["Command"])
                    self.estopped = self.estopped or command == ESTOP
                    self.enabled = command == ENABLE and not self.estopped
                elif fid == GRIPPER_COMMAND_ID:
                    self.close_gripper = bool(signals["Close"])  # the fingers open again when told (a retry)
                else:
                    j = fid - JOINT_COMMAND_BASE - 1
                    command = signals["VelocityCmd"] if signals["Enable"] else 0.0
                    self.target[j] = min(max(command, -self.qd_max[j]), self.qd_max[j])
                    self.last_valid[j] = now
                    self.echo[j] = int(signals["Counter"])
            elif decode(msg) is None:
                self.counters.unknown_frames += 1

    def step(self, now: float, dt: float) -> np.ndarray:
        """The joint rates the drives run over the next dt: the command, within the acceleration limit;
        zero (reached at that limit) when holding."""
        stale = now - self.last_valid > self.watchdog_s
        newly = stale & ~self.tripped & np.isfinite(self.last_valid)
        self.counters.watchdog_trips += int(newly.sum())
        self.tripped = stale & np.isfinite(self.last_valid)
        hold = stale | (not self.enabled) | self.estopped
        goal = np.where(hold, 0.0, self.target)
        self.rate = self.rate + np.clip(goal - self.rate, -self.qdd_max * dt, self.qdd_max * dt)
        return self.rate.copy()

    def publish(self, now: float, q: np.ndarray, qd: np.ndarray, gripper_closed: float, grasped: bool = False) -> None:
        """State frames of every drive (except silent ones) and the gripper; heartbeats at 10 Hz."""
        frames = [joint_state(j + 1, q[j], qd[j], self.enabled, bool(self.tripped[j]), self.estopped, int(self.echo[j]),
                              self.receiver.counts.rejected + self.receiver.counts.counter_gaps)
                  for j in range(self.n) if j + 1 not in self.silent]
        frames.append(gripper_state(gripper_closed, self.close_gripper, False, grasped))
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            self._heartbeat_counter += 1
            frames += [heartbeat(j + 1, NMT_OPERATIONAL, self._heartbeat_counter) for j in range(self.n)
                       if j + 1 not in self.silent]
            frames.append(heartbeat(GRIPPER_NODE, NMT_OPERATIONAL, self._heartbeat_counter))
        for frame in frames:
            self.bus.send(frame)
            self.counters.frames_sent += 1
