"""The two interfaces through which the HIL bridge (grapple/hil/bridge.py) reaches a rig: a joint bus and a
pose source. The shipped transports are CAN (bridge_io.JointLink) and Zenoh (bridge_io.PoseInbox);
another transport is another class with these methods, handed to HilBridge.open, and no edit of the
bridge's loop.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class JointBus(Protocol):
    """The rig's joint drives and gripper: states in, commands out, and the health of the link."""

    counters: object  # as_dict(): frame counters for summary.json
    grasped: bool  # the gripper's grasp sensor
    transport_error: str | None  # set once the transport failed

    def describe(self) -> str: ...
    def enable(self, on: bool = True) -> None: ...
    def wait_for_states(self, since: float, deadline: float) -> bool:
        """True once every joint has reported after `since` (monotonic s), False at `deadline`."""
    def positions(self) -> np.ndarray: ...
    def velocities(self) -> np.ndarray: ...
    def last_received(self) -> float: ...
    def send_commands(self, qd_cmd: np.ndarray, qdd_cmd: np.ndarray, close_gripper: bool) -> float:
        """Send the commands; returns when the last frame was handed over (monotonic s)."""
    def health(self, now: float, timeout_s: float, max_echo_lag: int, max_errors_per_s: int = 3,
               max_state_errors_per_s: int = 3) -> str | None:
        """Why the bridge must stop (a silent drive, rejected commands, ...), or None."""
    def close(self) -> None: ...


class PoseSource(Protocol):
    """The rig's cameras, gyro and ground truth, taken once per cycle; and the controller's status out."""

    counters: object  # as_dict(): sample counters for summary.json
    transport_delays: list[float]
    truth_history: list[dict]

    def wait_for_tick(self, since: float, timeout_s: float = ...) -> bool: ...
    def snapshot(self) -> tuple:
        """(vision sample, vision_seq, imu, global pose, global_seq, latest ground truth)."""
    def publish_status(self, level: int, name: str, values: dict) -> None: ...
    def close(self) -> None: ...
