"""The HIL bridge's side of the rig interface: joint states in and signed commands out on CAN, camera
and gyro samples in from Zenoh, with the health checks that decide when the bridge must stop.

Fault injection for rehearsals sits here too, on the bridge's transmit path (lost, corrupted and
delayed command frames), counted so a run's summary can show that what was injected was caught.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import can
import numpy as np

from bus_adapters import ros2_graph
from bus_adapters import zenoh_topics as zt
from bus_adapters.can_protocol import DISABLE, ENABLE, NMT_OPERATIONAL, CommandSigner, database, heartbeat
from bus_adapters.dbc import (
    BRIDGE_NODE,
    GRIPPER_STATE_ID,
    HEARTBEAT_BASE,
    JOINT_RATE_BASE,
    JOINT_STATE_BASE,
    STATE_SYNC_BASE,
    state_node,
)
from bus_adapters.frame_core import RECORD, CommandCore, FrameCore, as_frames, as_messages, frames_of, joined, take_in_runs
from bus_adapters.secoc import SecocBridge
from bus_adapters.traffic import Traffic

REFRESH_S = 0.1  # the bridge's heartbeat period, and the longest gap between gripper commands
# the plausibility gate on measured states: a rate above GATE_RATE_FACTOR x the joint's limit (+ margin),
# or a position step larger than that rate allows since the last state, is no drive's
GATE_RATE_FACTOR, GATE_RATE_MARGIN = 1.5, 0.1  # -, rad/s
GATE_SLACK_S, GATE_STEP_RAD = 0.05, 1e-3  # arrival jitter allowed, and the encoders' own step
OTHER_PROFILE = {"secoc": "plain", "plain": "secoc"}
# a rig key's samples may come this many at once beyond its rate limit: bunched after a stall of the
# publisher, of the network, or of this process's own callbacks (which wait for the interpreter while
# the bridge starts: a third of a second of 100 Hz samples); a flood is still held to the limit
RATE_BURST = 32.0


def _rate_range(profile: str) -> float:
    """The largest joint rate a state frame of the profile can carry (rad/s)."""
    rates = [s for m in database(profile).messages for s in m.signals if s.name == "Velocity"]
    return max(s.maximum for s in rates)


def _heartbeat_length(profile: str) -> int:
    return next(m.length for m in database(profile).messages if m.frame_id == HEARTBEAT_BASE + 1)


@dataclass
class TransmitFaults:
    """Faults on the bridge's command frames: each frame is lost with `loss`, corrupted with `corrupt`
    (one payload bit flipped after signing), or held back by `delay_s`; each window is [start, end)."""

    loss: float = 0.0
    corrupt: float = 0.0
    delay_s: float = 0.0
    start_s: float = 0.0
    end_s: float = float("inf")


@dataclass
class LinkCounters:
    frames_sent: int = 0
    frames_received: int = 0
    frames_rejected: int = 0  # received frames that do not decode, or that no node of ours sends
    # state frames from before their node's heartbeat and StateSync told the key and the freshness (secoc):
    # a bridge that joins a running bus sees up to a heartbeat period of them, as on the rig
    frames_before_sync: int = 0
    frames_unsent: int = 0  # not sent because the bus had failed
    injected_lost: int = 0
    injected_corrupted: int = 0
    injected_delayed: int = 0
    queued_behind_delayed: int = 0  # other frames the bridge sent while delayed ones waited: kept behind them

    def as_dict(self) -> dict:
        return dict(vars(self))


class JointLink:
    """The joint drives and the gripper as the bridge sees them over CAN."""

    def __init__(self, bus: can.BusABC, n_joints: int, faults: list[TransmitFaults] | None = None, seed: int = 0,
                 side=None, traffic: Traffic | None = None, qd_max: np.ndarray | None = None):
        """`side`: the bridge's side of the CAN profile (can_protocol.bridge_side); plain by default.
        `traffic`: where every frame sent and received is recorded. `qd_max`: the joints' rate limits,
        for the plausibility gate on measured states (default: the DBC's range)."""
        self.bus, self.n = bus, n_joints
        self.traffic = traffic
        self.signer = side if side is not None else CommandSigner()
        self._heartbeat_sent_at = -np.inf  # our own
        self.counters = LinkCounters()
        self.faults = faults or []
        self.rng = np.random.default_rng(seed)
        self._delayed: deque[tuple[float, can.Message]] = deque()
        self._outbox: list[can.Message] | None = None  # the frames of the send_commands under way
        self.handed_over_at = time.monotonic()  # when the last frames went to the transport
        self._heartbeat_counter = 0
        self.transport_error: str | None = None  # set once the bus fails; nothing is sent after it
        self._gripper_sent: bool | None = None
        self._gripper_sent_at = -np.inf
        self.t0 = time.monotonic()
        # command frames the drives rejected or missed, as (arrival, how many) of each new report: a single
        # one is counted, only a sustained rate stops the run (see health)
        self.error_events: deque[tuple[float, int]] = deque()
        # state frames that failed their MAC or the plausibility gate (arrival times): a burst stops the run
        self.state_failures: deque[float] = deque()
        self.implausible = 0  # verified states the gate refused (a step or a rate no drive can make)
        limit = np.full(n_joints, _rate_range(self.signer.profile)) if qd_max is None else np.asarray(qd_max, float)
        self.gate_rate = GATE_RATE_FACTOR * limit + GATE_RATE_MARGIN
        # the joints' readings (and, secoc, the state keys and freshness values) live in the frame core's
        # table, which its compiled taker of the usual state frames and _take both use
        self.core = core = FrameCore(self.signer.profile, n_joints, self.gate_rate, GATE_SLACK_S, GATE_STEP_RAD)
        self.position, self.velocity, self.received_at, self.rate_at = (
            core.position, core.velocity, core.received_at, core.rate_at)
        self.heartbeat_at = core.heartbeat_at  # each node's last heartbeat (-inf: none yet)
        if isinstance(self.signer, SecocBridge):
            core.received.update(self.signer.received)
            core.state_keys.update(self.signer.state_keys)
            core.challenges.update(self.signer.challenges)
            self.signer.received, self.signer.state_keys = core.received, core.state_keys
            self.signer.challenges = core.challenges
        self._other_heartbeat = _heartbeat_length(OTHER_PROFILE[self.signer.profile])
        self.profile_mismatch: str | None = None
        self.encoding_s = 0.0  # of the last send_commands: the time spent making and signing its frames
        # only the frames the bridge reads reach it (kernel filters on SocketCAN): floods of other IDs do not
        try:
            bus.set_filters([{"can_id": base, "can_mask": 0x7F8} for base in (JOINT_STATE_BASE, JOINT_RATE_BASE,
                                                                               STATE_SYNC_BASE, HEARTBEAT_BASE)]
                            + [{"can_id": GRIPPER_STATE_ID, "can_mask": 0x7FF}])
        except Exception as exc:  # noqa: BLE001 - as in _transmit: a rig that closed the link at once
            self.transport_error = f"{type(exc).__name__}: {exc}"

    def _fault(self, now: float) -> TransmitFaults | None:
        t = now - self.t0
        return next((f for f in self.faults if f.start_s <= t < f.end_s), None)

    def _send(self, msg: can.Message, now: float) -> None:
        fault = self._fault(now)
        if fault is not None:
            if fault.loss and self.rng.random() < fault.loss:
                self.counters.injected_lost += 1
                return
            if fault.corrupt and self.rng.random() < fault.corrupt:
                data = bytearray(msg.data)
                data[0] ^= 0x01
                msg = can.Message(arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=False)
                self.counters.injected_corrupted += 1
            if fault.delay_s > 0:
                self._delayed.append((now + fault.delay_s, msg))
                self.counters.injected_delayed += 1
                return
        self._transmit(msg)

    def _transmit(self, msg: can.Message) -> None:
        """A frame out now, unless delayed frames wait: then it queues behind them, as in one transmit
        queue (a CommandSync that overtook the commands it covers would make the drives refuse them)."""
        if self._delayed:
            self._delayed.append((self._delayed[-1][0], msg))
            self.counters.queued_behind_delayed += 1
            return
        self._wire(msg)

    def _wire(self, msg: can.Message) -> None:
        if self._outbox is not None:  # within send_commands: the cycle's frames go out together
            self._outbox.append(frames_of([msg]))
            return
        self._transmit_all(frames_of([msg]))

    def _transmit_all(self, frames: np.ndarray) -> None:
        """Send a frame array in order: at once to a transport that takes several in one write (the CAN
        link's send_frames), else python-can frame by frame; `handed_over_at` says when they were
        handed over (monotonic s)."""
        if not len(frames) or self.transport_error is not None:
            self.counters.frames_unsent += len(frames)
            self.handed_over_at = time.monotonic()
            return
        sent = 0
        try:
            if hasattr(self.bus, "send_frames"):
                self.bus.send_frames(frames)
                sent = len(frames)
            else:
                for msg in as_messages(frames):
                    self.bus.send(msg)
                    sent += 1
        except Exception as exc:  # any backend's failure (each python-can transport raises its own types)
            self.transport_error = f"{type(exc).__name__}: {exc}"
        self.handed_over_at = time.monotonic()  # before the record's copy: the frames are the transport's now
        self._count_sent(frames, sent)

    def _count_sent(self, frames: np.ndarray, sent: int) -> None:
        """The first `sent` of these frames went out, the rest did not: counted, and recorded."""
        self.counters.frames_sent += sent
        self.counters.frames_unsent += len(frames) - sent
        if self.traffic is not None and sent:
            self.traffic.frame_array(frames[:sent], sent=True)

    def _receive(self, timeout: float) -> can.Message | None:
        if self.transport_error is not None:
            time.sleep(max(timeout, 0.0))
            return None
        try:
            return self.bus.recv(timeout)
        except Exception as exc:  # as in _transmit
            self.transport_error = f"{type(exc).__name__}: {exc}"
            return None

    def _receive_burst(self, timeout: float) -> np.ndarray:
        """Every frame there is now, waiting up to `timeout` for the first, as a frame array: the whole
        burst at once from a transport that hands one over (the CAN link's recv_frames), else python-can
        frame by frame."""
        if self.transport_error is not None or not hasattr(self.bus, "recv_frames"):
            messages = []
            while (msg := self._receive(timeout if not messages else 0.0)) is not None:
                messages.append(msg)
            frames = frames_of(messages)
        else:
            try:
                frames = self.bus.recv_frames(timeout)
            except Exception as exc:  # as in _transmit
                self.transport_error = f"{type(exc).__name__}: {exc}"
                return frames_of([])
        if self.traffic is not None and len(frames):
            self.traffic.frame_array(frames, sent=False)
        return frames

    def _file(self, frames: np.ndarray) -> None:
        """Take a burst in order: runs of usual state frames by the frame core, any other frame by _take."""
        now, core = time.monotonic(), self.core
        # the core's count, added after: _take counts the frames it takes itself
        by_core = take_in_runs(core, frames, now, lambda i: self._take(as_frames(frames[i:i + 1])[0], now))
        self.counters.frames_received += by_core
        table = core.table
        if table.counter_gaps or table.resyncs:
            self.signer.rejected.counter_gaps += table.counter_gaps
            self.signer.rejected.resyncs += table.resyncs
            table.counter_gaps = table.resyncs = 0

    def flush_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            self._wire(self._delayed.popleft()[1])

    def enable(self, on: bool = True) -> None:
        """Enable (or disable) every drive; enabling starts the run, so state failures before it (a
        bridge that joined a running bus before its first StateSync) are not held against it. A
        disable ends the run: the frames still delayed go out first, in order, and the disable last."""
        if on:
            self.state_failures.clear()
        now = time.monotonic()
        for frame in self.signer.enable_frames(ENABLE if on else DISABLE):
            self._send(frame, now)
        if not on:
            self.flush_delayed(float("inf"))
        self._note_counters()

    def _note_counters(self) -> None:
        """The command counters the drives should echo, for the frame core to file beside their states."""
        self.core.last_command[:] = [self.signer.last_counter(j + 1) for j in range(self.n)]

    def send_commands(self, qd_cmd: np.ndarray, qdd_cmd: np.ndarray, close_gripper: bool) -> float:
        """One command frame per joint and one for the gripper, in one write where the transport takes
        one; returns the time the joint commands were handed over."""
        began = time.perf_counter()  # making and signing the frames, apart from handing them over (the cycle's budget)
        commands = self.signer.joint_commands(qd_cmd[:self.n], qdd_cmd[:self.n])
        return self.send_made(commands, close_gripper, time.perf_counter() - began)

    @property
    def commands(self) -> CommandCore:
        """The frame core that makes the joint commands (for compiled code that makes them itself)."""
        return self.signer.commands

    def direct_send(self) -> tuple[int, int, int, int] | None:
        """How compiled code writes frames to this link's transport itself (CanLinkBus.direct_send), or
        None where it cannot (python-can transports)."""
        direct = getattr(self.bus, "direct_send", None)
        return direct() if direct is not None else None

    def sends_directly(self, now: float) -> bool:
        """Whether this cycle's joint commands may go out through direct_send: no failed transport, no
        command fault acting, no delayed frame waiting to go first."""
        return self.transport_error is None and not self._delayed and self._fault(now) is None

    def send_made(self, commands: np.ndarray, close_gripper: bool, encoding_s: float, written: int | None = None,
                  handed_over: float = 0.0) -> float:
        """The joint commands made (by send_commands, or by compiled code from the frame core), on the
        bus with the gripper's command and the heartbeat when due, in one write; `written`: compiled
        code already wrote that many bytes of their records through direct_send, at `handed_over`, and
        the rest follows. Returns when the joint commands were handed over (monotonic s)."""
        now = time.monotonic()
        self._outbox = []
        try:
            self._make_commands(now, commands, close_gripper, encoding_s, written, handed_over)
        finally:
            frames, self._outbox = self._outbox, None
        commands_at = self.handed_over_at
        self._transmit_all(joined(frames) if frames else frames_of([]))
        self._note_counters()  # for the states that echo them, filed after this
        return commands_at if written is not None else self.handed_over_at

    def _make_commands(self, now: float, commands: np.ndarray, close_gripper: bool, encoding: float,
                       written: int | None, handed_over: float) -> None:
        self.flush_delayed(now)
        if written is not None:
            self._finish_direct(commands, written, handed_over)
        elif self._fault(now) is None and not self._delayed:
            self._outbox.append(commands)
        else:  # the rehearsal's command faults act frame by frame
            for frame in as_messages(commands):
                self._send(frame, now)
        # the gripper latches its last command: it is sent when it changes and refreshed at 10 Hz,
        # which keeps a frame off most cycles (each costs the loop ~50 us on the loopback transport)
        if close_gripper != self._gripper_sent or now - self._gripper_sent_at >= REFRESH_S:
            self._gripper_sent, self._gripper_sent_at = close_gripper, now
            began = time.perf_counter()
            frame = self.signer.gripper_command(close_gripper)
            encoding += time.perf_counter() - began
            self._send(frame, now)
        self.encoding_s = encoding
        if now - self._heartbeat_sent_at >= REFRESH_S:
            self._heartbeat_sent_at = now
            self._heartbeat_counter += 1
            self._transmit(heartbeat(BRIDGE_NODE, NMT_OPERATIONAL, self._heartbeat_counter))
            for frame in self.signer.sync_frames():  # the drives catch up after lost commands (secoc); as the
                self._transmit(frame)  # heartbeat, outside the rehearsal's command faults

    def _finish_direct(self, commands: np.ndarray, written: int, handed_over: float) -> None:
        """The joint commands compiled code wrote `written` bytes of: the rest written, all counted."""
        try:
            self.bus.finish_direct(len(commands), written)
            sent = len(commands)
        except Exception as exc:  # as _transmit_all: the transport's own error types
            self.transport_error = f"{type(exc).__name__}: {exc}"
            sent = 0
        self.handed_over_at = max(handed_over, time.monotonic() if written < len(commands) * RECORD else 0.0)
        self._count_sent(commands, sent)

    def _command_errors(self, j: int, reported: int, now: float) -> None:
        """A drive's count of command frames it rejected or missed (modulo 256): each change is an event."""
        previous = int(self.core.reported_errors[j])  # -1: no report yet
        if previous >= 0 and reported != previous:
            self.error_events.append((now, (reported - previous) & 0xFF))
        self.core.reported_errors[j] = reported

    @property
    def heard_drives(self) -> bool:
        """A heartbeat of this profile came: the drives speak it."""
        return bool(self.core.table.heard_drives)

    @property
    def gripper_closed(self) -> float:
        return self.core.table.gripper_closed

    @property
    def grasped(self) -> bool:
        """The gripper's grasp sensor."""
        return bool(self.core.table.grasped)

    def _take(self, msg, now: float) -> None:
        """File one received frame (states only if they verify and pass the gate), with every rule of
        the profile: what the frame core leaves."""
        self.counters.frames_received += 1
        fid = msg.arbitration_id
        decoded = self.signer.read(msg)
        if decoded is None:
            if self.signer.last_reject == "unsynced":
                self.counters.frames_before_sync += 1
                return
            self.counters.frames_rejected += 1
            if state_node(fid) is not None and self.signer.last_reject in ("bad_mac", "malformed"):
                self.state_failures.append(now)
            elif HEARTBEAT_BASE <= fid <= HEARTBEAT_BASE + 0x7F and len(msg.data) == self._other_heartbeat:
                self.profile_mismatch = (f"the drives speak CAN profile {OTHER_PROFILE[self.signer.profile]!r}, this "
                                         f"bridge {self.signer.profile!r} (hil.can_profile): make them the same")
            return
        _, signals = decoded
        if JOINT_STATE_BASE < fid <= JOINT_STATE_BASE + self.n:
            j = fid - JOINT_STATE_BASE - 1
            if "CommandErrors" in signals:  # plain profile: in every state frame (secoc: in the heartbeat)
                self._command_errors(j, int(signals["CommandErrors"]), now)
            c = self.core
            velocity = signals.get("Velocity", c.velocity[j])  # secoc: in its own frame, JointRate
            if not self._plausible(j, signals["Position"], velocity, now):
                return
            c.position[j], c.received_at[j] = signals["Position"], now
            if "Velocity" in signals:
                c.velocity[j], c.rate_at[j] = velocity, now
            for flags, name in ((c.enabled, "Enabled"), (c.watchdog, "WatchdogTripped"), (c.estopped, "EStopped")):
                flags[j] = int(signals[name])
            c.counter_echo[j], c.sent_counter[j] = int(signals["CounterEcho"]), self.signer.last_counter(j + 1)
            return
        if JOINT_RATE_BASE < fid <= JOINT_RATE_BASE + self.n:
            j = fid - JOINT_RATE_BASE - 1
            if self._plausible(j, self.position[j], signals["Velocity"], now, rate_only=True):
                self.velocity[j], self.rate_at[j] = signals["Velocity"], now
        elif fid == GRIPPER_STATE_ID:
            self.core.table.gripper_closed = float(signals["ClosedFraction"])
            self.core.table.grasped = int(signals["Grasped"])
        elif HEARTBEAT_BASE <= fid <= HEARTBEAT_BASE + 0x7F:
            node = fid - HEARTBEAT_BASE
            self.heartbeat_at[node] = now
            self.core.table.heard_drives = 1
            if "CommandErrors" in signals and 1 <= node <= self.n:
                self._command_errors(node - 1, int(signals["CommandErrors"]), now)
        elif state_node(fid) is None:
            self.counters.frames_rejected += 1  # a frame the drives do not send

    def _plausible(self, j: int, position: float, velocity: float, now: float, rate_only: bool = False) -> bool:
        """Whether a verified state is one the drive can have reached: a rate within the gate, and a
        position no farther from the last one than that rate allows since it came (with GATE_SLACK_S
        for arrival jitter); a refused one counts as a failed state frame."""
        received_at = self.received_at[j]
        step_ok = rate_only or not np.isfinite(received_at) or \
            abs(position - self.position[j]) <= self.gate_rate[j] * (now - received_at + GATE_SLACK_S) + GATE_STEP_RAD
        if step_ok and abs(velocity) <= self.gate_rate[j] and np.isfinite(position) and np.isfinite(velocity):
            return True
        self.implausible += 1
        self.state_failures.append(now)
        return False

    def wait_for_states(self, since: float, deadline: float, poll: bool = False) -> bool:
        """Receive until every joint has a state newer than `since` (and, first, every node's
        challenge is known: secoc), or the deadline passes (False). `poll`: without sleeping on the
        bus, yielding the CPU between looks (the transports' threads at this loop's priority run)."""
        while self.transport_error is None and self.profile_mismatch is None:
            if (self.received_at > since).all() and (self.rate_at > since).all() and self.signer.ready() \
                    and (self.heard_drives or since > -np.inf):
                self._file(self._receive_burst(0.0))  # whatever else is queued
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            if not poll:
                self._file(self._receive_burst(remaining))
            elif len(frames := self._receive_burst(0.0)):
                self._file(frames)
            else:
                os.sched_yield()
        return False

    def close(self) -> None:
        """Shut the bus down; a bus that has already failed may fail again doing so, which changes nothing."""
        try:
            self.bus.shutdown()
        except Exception:  # noqa: BLE001 - a dead transport's shutdown error is of no interest
            pass

    def describe(self) -> str:
        info = str(self.bus.channel_info)
        return info if info.startswith("CAN") else f"CAN {info}"

    def last_received(self) -> float:
        """When the newest joint state arrived (monotonic s)."""
        return float(self.received_at.max())

    def positions(self) -> np.ndarray:
        return self.position.copy()

    def velocities(self) -> np.ndarray:
        return self.velocity.copy()

    def health(self, now: float, timeout_s: float, max_echo_lag: int, max_errors_per_s: int = 3,
               max_state_errors_per_s: int = 3) -> str | None:
        """Why the bridge must stop, or None: a drive silent for timeout_s, drives that rejected or
        missed more than max_errors_per_s command frames within the last second, more than
        max_state_errors_per_s state frames that failed their MAC or the gate within it (forged or
        corrupted states), a drive whose accepted commands lag ours, an e-stop, or a failed bus."""
        if self.transport_error is not None:
            return f"CAN transport failed ({self.transport_error})"
        while self.state_failures and now - self.state_failures[0] > 1.0:
            self.state_failures.popleft()
        if len(self.state_failures) > max_state_errors_per_s:
            return (f"{len(self.state_failures)} state frames failed their MAC or the plausibility gate in the last "
                    "second (forged or corrupted states on the bus)")
        c = self.core
        # the lag: against what we had sent when the drive's last state arrived
        if (drive := c.unhealthy_drive(now, timeout_s, max_echo_lag)) is not None:
            fault, j = drive
            if fault == "silent":
                return f"joint {j + 1} drive silent for {now - c.received_at[j]:.3f} s"
            if fault == "e-stopped":
                return f"joint {j + 1} e-stopped"
            return f"joint {j + 1} drive is {int(c.sent_counter[j] - c.counter_echo[j]) & 0xF} command frames behind"
        # after the lag: frames lost or late long enough for a CommandSync to move a drive past them are
        # refused too, and a loop stalled past both must still name the cause, not its consequence
        while self.error_events and now - self.error_events[0][0] > 1.0:
            self.error_events.popleft()
        recent = sum(n for _, n in self.error_events)
        if recent > max_errors_per_s:
            return f"drives rejected or missed {recent} command frames in the last second"
        return None


FRAME_GRACE_S = 0.003  # how long a marker pose waits for the twist of the same frame


@dataclass
class VisionSample:
    stamp: float
    valid: bool
    position: np.ndarray
    quat: np.ndarray
    velocity: np.ndarray
    omega: np.ndarray
    twist_valid: bool
    received_at: float


@dataclass
class InboxCounters:
    frames: int = 0  # empty frames (marker not seen)
    poses: int = 0
    twists: int = 0
    imu: int = 0
    global_poses: int = 0
    stale_rejected: int = 0  # samples whose stamp was older than the limit on arrival
    future_rejected: int = 0  # samples stamped later than now plus the clock skew allowed
    rate_dropped: int = 0  # samples beyond their key's rate limit and burst (a flood), dropped unread
    oversize_dropped: int = 0  # samples larger than max_sample_bytes, dropped before anything was kept
    unread_keys: int = 0  # samples on rig keys the bridge does not read: counted, neither kept nor recorded
    undecodable: int = 0
    # hil.ros2 = "rmw_zenoh": samples whose attachment is not rmw_zenoh's, or that have none where one is required
    bad_attachment: int = 0

    def as_dict(self) -> dict:
        return dict(vars(self))


@dataclass
class PoseInbox:
    """Latest camera, gyro and global-camera samples from Zenoh, taken by the bridge once per cycle.

    Stamps are the publisher's wall-clock times (time.time()); a sample older than `max_age_s` on
    arrival, or stamped more than `max_skew_s` in the future, is rejected and counted, so neither
    stale nor forged-fresh data reaches the FMU as new."""

    session: object
    keys: zt.Keys
    max_age_s: float = 0.3
    max_skew_s: float = 0.05  # the clocks of the rig's computers may differ by this much
    rate_limits: dict[str, float] = field(default_factory=dict)  # key -> most samples per second taken
    max_sample_bytes: int = 16384  # a larger sample is dropped unread (hil.max_sample_bytes)
    expect_twist: bool = False  # the camera measures the marker's twist: a pose waits briefly for it
    counters: InboxCounters = field(default_factory=InboxCounters)
    traffic: Traffic | None = None  # where every sample received is recorded, as received
    require_attachment: bool = False  # rmw_zenoh keys: a sample without an attachment is dropped too
    step_topics: bool = True  # publish run.mcap's joint and planner topics (publish_steps); hil.ros2 = "off": not

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._parts: dict[float, dict] = {}  # camera frames being assembled, by stamp
        self._buckets: dict[str, tuple[float, float]] = {}  # per key: samples it may still bring now, and when
        self.imu_arrived = -float("inf")
        self.transport_delays: list[float] = []  # publisher stamp to arrival of each marker pose (s)
        self.vision: VisionSample | None = None
        self.vision_seq = 0
        self.imu: tuple[float, np.ndarray, np.ndarray] | None = None
        self.global_pose: tuple[float, np.ndarray, np.ndarray] | None = None
        self.global_seq = 0
        self.status: dict = {}
        self.truth_history: list[dict] = []  # every truth record the rig published (10 Hz), for the figures
        k = self.keys
        # one subscriber for every rig key: its callback sees the samples in the order they were published
        self._handlers = {k.marker_pose: self._on_pose, k.marker_twist: self._on_twist, k.empty_frame: self._on_empty_frame,
                          k.imu: self._on_imu, k.global_pose: self._on_global, k.truth: self._on_truth}
        self._subs = [self.session.declare_subscriber(k.subtree("rig"), self._dispatch)]
        steps = (*zt.STEP_TOPICS.values(), *zt.LATCHED_TOPICS) if self.step_topics else ()
        self._publishers = zt.Publishers(self.session, k, "hil_bridge", ("status", *steps), reads=zt.RIG_TOPICS)
        self._status = self._publishers.pubs["status"]
        zt.make_serializers()  # the status the loop publishes, before the loop
        self._steps = {channel: self._publishers.pubs[topic] for channel, topic in zt.STEP_TOPICS.items() if topic in steps}

    def describe(self) -> str:
        return f"Zenoh prefix {self.keys.prefix}"

    def publish_status(self, level: int, name: str, values: dict) -> None:
        """The controller's status to the rig (the emulator ends its run on `finished`)."""
        self._status.put(zt.encode_status("controller", level, name, values))

    def publish_latched(self, robot_urdf: str, target_urdf: str, camera_in_ee: tuple[str, str, tuple, tuple]) -> None:
        """The robot's and the target's URDF and the camera's static transform (parent, child,
        translation, quaternion x y z w), once: late subscribers get them from the publication cache."""
        if not self.step_topics:
            return
        pubs = self._publishers.pubs
        pubs["robot_description"].put(zt.encode_string(robot_urdf))
        pubs["target_description"].put(zt.encode_string(target_urdf))
        pubs["tf_static"].put(zt.encode_static_transform(*camera_in_ee))

    def publish_steps(self, channel: str, rows: list[bytes]) -> None:
        """Messages of a run.mcap step channel ("joints", "commands", "status"), as recorded, on their
        topics (zenoh_topics.STEP_TOPICS); the record thread calls it with each block it writes."""
        publisher = self._steps.get(channel)
        if publisher is not None:
            for row in rows:
                publisher.put(row)

    def _dispatch(self, sample) -> None:
        """Zenoh's callback: what is not read, too large or too frequent is counted and dropped before
        its payload is copied; the rest is recorded as received and handed to its key's handler. On
        rmw_zenoh keys a sample's attachment, when it has one, must be rmw_zenoh's."""
        key = str(sample.key_expr)
        handler = self._handlers.get(key)
        if handler is None:
            self.counters.unread_keys += 1
            return
        if len(sample.payload) > self.max_sample_bytes:
            self.counters.oversize_dropped += 1
            return
        limit = self.rate_limits.get(key)
        if limit:  # a token bucket per key: a flood costs a comparison per sample, not a decode
            now = time.monotonic()
            tokens, last = self._buckets.get(key, (RATE_BURST, now))
            tokens = min(RATE_BURST, tokens + (now - last) * limit)
            if tokens < 1.0:
                self._buckets[key] = (tokens, now)
                self.counters.rate_dropped += 1
                return
            self._buckets[key] = (tokens - 1.0, now)
        if self.keys.ros_domain is not None:  # after the bucket: a flood is held to the rate before any copy
            attached = sample.attachment
            if (attached is None and self.require_attachment) or (
                    attached is not None and ros2_graph.parse_attachment(attached.to_bytes()) is None):
                self.counters.bad_attachment += 1
                return
        payload = sample.payload.to_bytes()
        if self.traffic is not None:
            self.traffic.sample(key, payload)
        handler(payload)

    def _fresh(self, stamp: float) -> bool:
        age = time.time() - stamp
        if age > self.max_age_s:
            self.counters.stale_rejected += 1
            return False
        if age < -self.max_skew_s:
            self.counters.future_rejected += 1
            return False
        return True

    def _decode(self, decoder, payload: bytes):
        try:
            return decoder(payload)
        except Exception:  # a payload that is not the CDR message it should be: counted, dropped
            self.counters.undecodable += 1
            return None

    def _on_pose(self, payload: bytes) -> None:
        if (m := self._decode(zt.decode_pose, payload)) is not None:
            with self._lock:
                self.counters.poses += 1
                if self._fresh(m[0]):
                    self._parts.setdefault(m[0], {"arrived": time.monotonic()})["pose"] = m
                    self.transport_delays.append(time.time() - m[0])
                self._changed.notify_all()

    def _on_twist(self, payload: bytes) -> None:
        if (m := self._decode(zt.decode_twist, payload)) is not None:
            with self._lock:
                self.counters.twists += 1
                self._parts.setdefault(m[0], {"arrived": time.monotonic()})["twist"] = m
                self._changed.notify_all()

    def _on_empty_frame(self, payload: bytes) -> None:
        if (m := self._decode(zt.decode_header, payload)) is not None:
            with self._lock:
                self.counters.frames += 1
                if self._fresh(m[0]):
                    self._parts.setdefault(m[0], {"arrived": time.monotonic()})["empty"] = True
                self._changed.notify_all()

    def _pending(self, now: float) -> bool:
        """A frame still being assembled: a pose waiting for its twist, within the grace time."""
        return any("pose" in p and "twist" not in p and self.expect_twist and now - p["arrived"] < FRAME_GRACE_S
                   for p in self._parts.values())

    def _assemble(self) -> None:
        """Turn complete camera frames into samples, oldest first: a pose with its twist (or alone when
        the camera measures no twist, or once the grace time has passed), or an empty frame."""
        now = time.monotonic()
        for stamp in sorted(self._parts):
            parts = self._parts[stamp]
            pose, twist = parts.get("pose"), parts.get("twist")
            if pose is None and not parts.get("empty"):
                if now - parts["arrived"] > 1.0:  # a twist whose pose never came
                    del self._parts[stamp]
                continue
            if pose is not None and twist is None and self.expect_twist and now - parts["arrived"] < FRAME_GRACE_S:
                continue
            del self._parts[stamp]
            zeros = np.zeros(3)
            self.vision = VisionSample(stamp, pose is not None, pose[2] if pose else np.array([0.0, 0, 1]),
                                       pose[3] if pose else np.array([0.0, 0, 0, 1]), twist[2] if twist else zeros,
                                       twist[3] if twist else zeros, twist is not None, parts["arrived"])
            self.vision_seq += 1

    def wait_for_tick(self, since: float, timeout_s: float = FRAME_GRACE_S) -> bool:
        """Wait (briefly) for the rig's tick on Zenoh: a gyro sample newer than `since`, the last message
        of each tick, and for a camera frame still arriving, so this cycle takes them, not the next."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while (self.imu_arrived <= since or self._pending(time.monotonic())) and \
                    (left := deadline - time.monotonic()) > 0:
                self._changed.wait(left)
            return self.imu_arrived > since

    def _on_imu(self, payload: bytes) -> None:
        if (m := self._decode(zt.decode_imu, payload)) is not None:
            with self._lock:
                self.imu = m
                self.imu_arrived = time.monotonic()
                self.counters.imu += 1
                self._changed.notify_all()

    def _on_global(self, payload: bytes) -> None:
        m = self._decode(zt.decode_pose, payload)
        if m is None:
            return
        with self._lock:
            if self._fresh(m[0]):
                self.global_pose = (m[0], m[2], m[3])
                self.global_seq += 1
                self.counters.global_poses += 1

    def _on_truth(self, payload: bytes) -> None:
        if (m := self._decode(zt.decode_status, payload)) is not None:
            with self._lock:
                self.status = m[3]
                self.truth_history.append(m[3])

    def snapshot(self):
        with self._lock:
            self._assemble()
            return self.vision, self.vision_seq, self.imu, self.global_pose, self.global_seq, dict(self.status)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._publishers.close()
