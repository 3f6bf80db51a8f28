"""The rig interface's transports by name, python-can style: what a transport is, and which exist.

A rig is reached through two transports: a **joint bus** (joint states in, commands out; CAN ships)
and a **pose source** (camera, gyro and ground-truth samples in, the controller's status out; Zenoh
ships). Each is one module with the same five names:

  add_options(parser)             its command-line options (added to `grapple hil` and `grapple rig-emulator`)
  configure(options, hil, role)   its settings from those options and the scenario's [hil] table, checked
                                  before anything opens (SetupError names what is wrong)
  open_bridge(settings, rig)      the bridge's side: a JointBus or a PoseSource
  open_rig(settings, rig)         the rig's side (the emulator's): RigDrives or RigSensors

A new transport is one such module plus one line below (or an entry point in the `grapple.joint_buses`
or `grapple.pose_sources` group); scenarios select it with `hil.joint_bus` and `hil.pose_source`.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from importlib.metadata import entry_points
from types import ModuleType
from typing import Protocol

import numpy as np

JOINT_BUSES = {"can": "bus_adapters.can_joints"}
POSE_SOURCES = {"zenoh": "bus_adapters.zenoh_poses"}
KINDS = {"joint_bus": (JOINT_BUSES, "grapple.joint_buses"), "pose_source": (POSE_SOURCES, "grapple.pose_sources")}
BRIDGE, RIG = "bridge", "rig"  # the two sides a transport opens


class SetupError(Exception):
    """A transport cannot start as configured (a key file, an option, a profile the rig does not
    speak): the user mends it; waiting or retrying does not."""


@cache
def _registered(kind: str) -> dict[str, str]:
    shipped, group = KINDS[kind]
    return {**{ep.name: ep.value for ep in entry_points(group=group)}, **shipped}


def transport_names(kind: str) -> tuple[str, ...]:
    """The names a scenario may give as hil.joint_bus (kind "joint_bus") or hil.pose_source."""
    return tuple(sorted(_registered(kind)))


def transport(kind: str, name: str) -> ModuleType:
    """The module of a transport, imported on first use."""
    registered = _registered(kind)
    if name not in registered:
        raise SetupError(f"hil.{kind}: no transport {name!r} (known: {', '.join(transport_names(kind))})")
    return importlib.import_module(registered[name])


def all_transports() -> list[ModuleType]:
    """Every registered transport's module (for their command-line options)."""
    return [transport(kind, name) for kind in KINDS for name in transport_names(kind)]


@dataclass
class RigFacts:
    """What a transport is told about the rig it serves or reaches (the scenario's, read by grapple)."""

    hil: dict  # the scenario's [hil] table, defaults filled
    n_joints: int
    qd_max: np.ndarray  # the joints' rate limits (rad/s)
    qdd_max: np.ndarray  # and acceleration limits (rad/s^2)
    seed: int
    faults: list[dict]  # the scenario's hil.faults; each transport acts on its own kinds
    sensor_rates_hz: dict[str, float]  # "camera", "global_camera", "tick"
    camera_measures_twist: bool
    stack: contextlib.ExitStack  # closes whatever the transport opens, in reverse order
    traffic: object | None = None  # bus_adapters.traffic.Traffic: where the bridge's side records every frame
    clock: Callable[[], float | None] = field(default=lambda: None)  # the run's time on the rig, None before it starts
    log: Callable[[str], None] = print

    def faults_of(self, *kinds: str) -> list[dict]:
        return [f for f in self.faults if f["kind"] in kinds]


class JointBus(Protocol):
    """The bridge's side of the joint drives and gripper: states in, commands out, the link's health."""

    counters: object  # as_dict(): frame counters for summary.json
    grasped: bool  # the gripper's grasp sensor
    transport_error: str | None  # set once the transport failed
    profile_mismatch: str | None  # set when the rig speaks another profile
    encoding_s: float  # of the last send_commands: making (and signing) its frames, apart from sending them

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
    """The bridge's side of the cameras, gyro and ground truth, taken once per cycle; the status out."""

    counters: object  # as_dict(): sample counters for summary.json
    transport_delays: list[float]
    truth_history: list[dict]

    def describe(self) -> str: ...
    def wait_for_tick(self, since: float, timeout_s: float = ...) -> bool: ...
    def snapshot(self) -> tuple:
        """(vision sample, vision_seq, imu, global pose, global_seq, latest ground truth)."""
    def publish_status(self, level: int, name: str, values: dict) -> None: ...
    # optional, for a transport that carries them to a ROS 2 graph (the Zenoh one, hil.ros2):
    # publish_steps(channel, rows), run.mcap's "joints", "commands" and "status" messages as written, and
    # publish_latched(robot_urdf, target_urdf, camera_in_ee), the models and the camera's mount, once
    def close(self) -> None: ...


class RigDrives(Protocol):
    """The rig's side of the joint bus: the drives that take the commands and report the states."""

    counters: object  # as_dict(): frame counters for the truth record
    enabled: bool  # every joint drive is enabled
    close_gripper: bool
    silent: set[int]  # 1-based joints whose transmitters have failed (the drive_silent fault)
    last_seen: float  # when the last frame of any kind arrived (monotonic s)

    def describe(self) -> str: ...
    def poll(self, now: float) -> None: ...
    def step(self, now: float, dt: float) -> np.ndarray:
        """The rates the drives run this tick (the plant's servo set points)."""
    def publish(self, now: float, q: np.ndarray, qd: np.ndarray, gripper_closed: float, grasped: bool = False) -> None:
        """The drives' state frames (and heartbeats when due) of this instant; returns once they are on their way."""
    def prepare(self, now: float, q: np.ndarray, qd: np.ndarray, gripper_closed: float, grasped: bool = False) -> None:
        """publish's frames of the instant `now`, made now (before it) and sent at the next `send_prepared`."""
    def send_prepared(self) -> None:
        """Send what the last `prepare` made; returns once it is on its way."""
    def rejected_frames(self) -> int: ...
    def extra_counts(self) -> dict:
        """The transport's own counters for the truth record (e.g. CAN's flood and link filter)."""


class RigSensors(Protocol):
    """The rig's side of the pose source: the cameras and gyro publish, the bridge's status comes in.
    Each sensor sample is made when given and sent at the next `send_prepared`; the truth goes at once."""

    bridge_finished: bool  # the bridge said it has finished

    def marker_pose(self, stamp: float, position: np.ndarray, quat: np.ndarray) -> None: ...
    def marker_twist(self, stamp: float, velocity: np.ndarray, omega: np.ndarray) -> None: ...
    def empty_frame(self, stamp: float) -> None: ...
    def imu(self, stamp: float, quat: np.ndarray, omega: np.ndarray) -> None: ...
    def global_pose(self, stamp: float, position: np.ndarray, quat: np.ndarray) -> None: ...
    def truth(self, message: str, record: dict) -> None: ...
    def send_prepared(self) -> None: ...
    def describe(self) -> str: ...
