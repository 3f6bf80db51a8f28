"""What the sensors hand the planner, as plain data (numpy only, no physics): a scenario's parser
and the FMU contract's names read these without loading a plant."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np


@dataclass
class Readings:
    """One set of sensor outputs; field names follow the planner FMU's inputs."""

    q: np.ndarray
    qd: np.ndarray
    base_quat: np.ndarray = field(default_factory=lambda: np.array([0.0, 0, 0, 1]))
    base_omega: np.ndarray = field(default_factory=lambda: np.zeros(3))
    marker_pos_cam: np.ndarray = field(default_factory=lambda: np.array([0.0, 0, 1]))
    marker_quat_cam: np.ndarray = field(default_factory=lambda: np.array([0.0, 0, 0, 1]))
    marker_vel_cam: np.ndarray = field(default_factory=lambda: np.zeros(3))
    marker_omega_cam: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vision_valid: bool = False
    twist_valid: bool = False
    vision_seq: int = 0
    global_pos_base: np.ndarray = field(default_factory=lambda: np.zeros(3))
    global_quat_base: np.ndarray = field(default_factory=lambda: np.array([0.0, 0, 0, 1]))
    global_valid: bool = False
    global_seq: int = 0
    grasp_confirmed: bool = False  # the gripper's own signal: fingers closed on the handle
    marker_in_view: bool = False  # ground truth of the last hand-eye frame (for records, not for the FMU)


# the readings a plant hands the planner FMU, by its input names (marker_in_view is truth, for records)
PLANNER_READINGS = tuple(f.name for f in fields(Readings) if f.name != "marker_in_view")


@dataclass
class CameraCounters:
    # frames_taken = frames_delivered + frames_dropped + frames_stale + frames_in_flight
    frames_taken: int = 0
    frames_delivered: int = 0
    frames_dropped: int = 0  # lost (random dropout or a camera_dropout fault)
    frames_stale: int = 0  # repeated by the driver (stale_samples fault)
    frames_in_flight: int = 0  # taken, not yet delivered (the camera's latency): at a run's end, the last one or two
    frames_marker_unseen: int = 0  # delivered with the marker out of view or hidden
    frames_non_finite: int = 0
