"""The robot and target as plants see them, read from plants/models/robots.toml."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plants.models.catalog import robot_entry, robot_files, robot_name
from plants.models.generate import finger_travel

FINGER_SPEED = 0.1  # m/s: how fast the kinematic plants' fingers close and open


@dataclass(frozen=True)
class RobotDescription:
    name: str
    ref: str  # the robot's reference (plants/models/catalog.py): what describe() was given
    urdf: Path
    target_urdf: Path
    base_joint: str  # "planar" or "free-flyer"
    target_base_joint: str
    ee_link: str
    camera_link: str
    interface_link: str
    arm_joints: tuple[str, ...]
    finger_joints: tuple[str, ...]
    finger_travel: float
    qd_max: np.ndarray
    effort: np.ndarray
    initial_q: np.ndarray
    fov_deg: float
    capture_offset: float  # capture point: this far along the ee x axis from the ee origin
    tracking_offset: float  # tracking point: this far in front of the handle along the interface x axis
    capture_radius: float
    target_mass: float


def describe(robot: str) -> RobotDescription:
    """The description of a robot by reference (plants/models/catalog.py): a shipped robot's name or a
    user's robot table entry; a clear error for an unknown one."""
    spec = robot_entry(robot)
    urdf, target_urdf = robot_files(robot)
    joints = spec["joints"]
    ee, target, plan = spec["end_effector"], spec["target"], spec["planner"]
    return RobotDescription(
        name=robot_name(robot), ref=robot, urdf=urdf, target_urdf=target_urdf,
        base_joint=spec["base_joint"], target_base_joint=target["base_joint"],
        ee_link=spec["ee_frame"], camera_link=spec["camera_frame"], interface_link=target["interface_frame"],
        arm_joints=tuple(j["name"] for j in joints), finger_joints=("finger_left_joint", "finger_right_joint"),
        finger_travel=finger_travel(ee),
        qd_max=np.array([j["velocity"] for j in joints]), effort=np.array([j["effort"] for j in joints]),
        initial_q=np.array(spec["initial_q"], dtype=float), fov_deg=spec["camera"]["fov_deg"],
        capture_offset=plan["capture_offset"], tracking_offset=plan["tracking_offset"],
        capture_radius=plan["capture_radius"], target_mass=target["mass"],
    )
