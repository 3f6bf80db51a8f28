"""The FMU's variable table: one list that the step function, modelDescription.xml and the C wrapper
all read. Names are a contract (docs/architecture.md): add freely, rename never.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import IntEnum

import numpy as np
import pinocchio as pin

from controller.enums import AbortReason, Fault, Limiter, Mode, Phase
from controller.robot_model import RobotModel


def enum_description(enum: type[IntEnum]) -> str:
    """'0 NAME, 1 NAME, ...' for a variable's description."""
    return ", ".join(f"{int(m)} {m.name}" for m in enum)


@dataclass(frozen=True)
class Variable:
    name: str
    causality: str  # "input", "output", "parameter"
    kind: str  # "real", "integer", "boolean"
    start: tuple[float, ...]
    unit: str
    description: str
    minimum: float | None = None  # every scalar of a parameter within [minimum, maximum]; checked at initialization
    maximum: float | None = None
    enumeration: type[IntEnum] | None = None  # an integer whose values are this enumeration's (declared as its type)

    @property
    def size(self) -> int:
        return len(self.start)


def ranged_variable(name: str, causality: str, start, unit: str, description: str, kind: str = "real",
                    lo: float | None = None, hi: float | None = None) -> Variable:
    """A variable whose every scalar, where lo and hi are given, must lie within [lo, hi] (the plant FMU's
    table and the bus terminal's)."""
    return Variable(name, causality, kind, tuple(float(s) for s in np.atleast_1d(start)), unit, description, lo, hi)


def _v(name, causality, start, unit="", description="", kind="real", enumeration=None) -> Variable:
    start = tuple(float(s) for s in np.atleast_1d(start))
    return Variable(name, causality, kind, start, unit, description, enumeration=enumeration)


@dataclass(frozen=True)
class PlannerDefaults:
    """Robot-specific start values of parameters; build.py fills them from robots.toml."""

    tracking_point_T: tuple[float, float, float]
    capture_point_T: tuple[float, float, float]
    target_com_T: tuple[float, float, float]
    corridor_L: float
    capture_radius: float
    qdd_max: tuple[float, ...]


# plausibility bounds of the inputs (issue: a finite 1e200 must be a fault, not an overflow): name -> bound parameter
PLAUSIBILITY = {"q": "plausible_angle", "qd": "plausible_angular_rate", "base_omega": "plausible_angular_rate",
                "marker_pos_cam": "plausible_distance", "marker_vel_cam": "plausible_speed",
                "marker_omega_cam": "plausible_angular_rate", "global_pos_base": "plausible_distance"}
QUATERNION_INPUTS = ("base_quat", "marker_quat_cam", "global_quat_base")  # norms within quat_norm_tolerance of 1


# ranges of the parameters (inclusive; FMI min/max): beyond them a value cannot be meant, and the FMU
# refuses it at initialization instead of running with, say, vision_period = 0 or qd_max = -1
PARAMETER_RANGES = {
    "mode": (0, 2), "limiter": (0, 2), "kp_lin": (0, 100), "ki_lin": (0, 100), "kp_ang": (0, 100), "ki_ang": (0, 100),
    "k_predict": (0, 1), "entry_feedforward": (0, 1), "search_gain": (0, 10), "corridor_L": (1e-6, 10),
    "capture_radius": (1e-6, 1), "vision_period": (1e-4, 10), "vision_timeout": (1e-3, 1e3), "global_timeout": (1e-3, 1e3),
    "track_tolerance": (1e-6, 10), "track_settle_time": (0, 1e6), "gripper_close_time": (1e-3, 1e3),
    "capture_margin": (0.01, 1), "capture_samples": (1, 100), "vision_latency": (0, 10), "capture_speed_max": (0, 10),
    "max_attempts": (1, 100), "seek_timeout": (1e-3, 1e6), "retreat_hold_time": (0, 100),
    "entry_progress_time": (1e-3, 1e6), "entry_progress_step": (0, 10), "offset_abort_factor": (0.01, 1e3),
    "singularity_min": (0, 10), "reach_sigma_min": (0, 10), "reach_margin": (0, 100),
    "reach_abort_margin": (0, 100), "reach_retry_wait": (0, 1e6), "filter_alpha": (1e-3, 1), "filter_twist_weight": (0, 1),
    "plausible_angle": (1e-6, 1e9), "plausible_angular_rate": (1e-6, 1e9), "plausible_distance": (1e-6, 1e9),
    "plausible_speed": (1e-6, 1e9), "quat_norm_tolerance": (1e-6, 1), "v_lin_max": (1e-6, 10), "w_ang_max": (1e-6, 10),
    "integral_limit_angular": (0, 1e3), "integral_limit_linear": (0, 1e3), "dls_damping": (0, 10), "ang_weight": (1e-6, 10), "qd_max": (1e-6, 100),
    "qdd_max": (1e-6, 1e4),
}


def variable_table(robot: RobotModel, defaults: PlannerDefaults) -> list[Variable]:
    """All FMU variables for a robot, in value-reference order: inputs, parameters, outputs."""
    n = robot.n
    zeros_n = np.zeros(n)
    cam = robot.camera_in_ee()
    cam_quat = pin_quat(cam.rotation)
    inputs = [
        _v("q", "input", zeros_n, "rad", "Measured arm joint angles (encoders)"),
        _v("qd", "input", zeros_n, "rad/s", "Measured arm joint rates"),
        _v("base_quat", "input", (0, 0, 0, 1), "1", "Base attitude in the inertial frame (x, y, z, w), from the gyros"),
        _v("base_omega", "input", (0, 0, 0), "rad/s", "Base angular rate in base coordinates (gyros)"),
        _v("marker_pos_cam", "input", (0, 0, 1), "m", "Capture-interface marker position in the hand-eye camera frame"),
        _v("marker_quat_cam", "input", (0, 0, 0, 1), "1", "Capture-interface attitude in the hand-eye camera frame (x, y, z, w)"),
        _v("marker_vel_cam", "input", (0, 0, 0), "m/s", "Rate of change of marker_pos_cam, camera coordinates"),
        _v("marker_omega_cam", "input", (0, 0, 0), "rad/s", "Angular velocity of the interface relative to the camera, camera coordinates"),
        _v("vision_valid", "input", 0, "", "Hand-eye camera sees the marker in this sample", "boolean"),
        _v("twist_valid", "input", 0, "", "marker_vel_cam and marker_omega_cam are measured", "boolean"),
        _v("vision_seq", "input", 0, "", "Hand-eye sample counter; changes with each new camera sample", "integer"),
        _v("global_pos_base", "input", (0, 0, 0), "m", "Capture interface position in the base frame, from the global camera"),
        _v("global_quat_base", "input", (0, 0, 0, 1), "1", "Capture interface attitude in the base frame (x, y, z, w), global camera"),
        _v("global_valid", "input", 0, "", "Global camera sees the target in this sample", "boolean"),
        _v("global_seq", "input", 0, "", "Global camera sample counter", "integer"),
        _v("stop_request", "input", 0, "", "Stop safely now (a HIL bridge's transport or drive fault, an operator)", "boolean"),
        _v("grasp_confirmed", "input", 0, "", "The gripper's own signal: the fingers are closed on the handle", "boolean"),
    ]
    params = [
        _v("mode", "parameter", int(Mode.POSE_ONLY), "", "0 pose-only planning (2.1), 1 velocity feedback (2.2), 2 unplanned baseline",
           "integer", Mode),
        _v("limiter", "parameter", int(Limiter.TABLE1), "", "0 paper Table 1, 1 strict, 2 direction-preserving", "integer", Limiter),
        _v("base_fixed", "parameter", 0, "", "Base held still: use J_m instead of the generalized Jacobian", "boolean"),
        _v("kp_lin", "parameter", 0.6, "1/s", "Proportional gain on position errors"),
        _v("ki_lin", "parameter", 0.05, "1/s2", "Integral gain on position errors"),
        _v("kp_ang", "parameter", 0.8, "1/s", "Proportional gain on attitude errors"),
        _v("ki_ang", "parameter", 0.05, "1/s2", "Integral gain on attitude errors"),
        _v("k_predict", "parameter", 0.1, "1",
           "Fraction of the predicted attitude error removed per period, eq. (13) (1 = paper; 0.3 and more amplify camera noise)"),
        _v("entry_feedforward", "parameter", 1.0, "1",
           "Velocity feedback: fraction of the capture point's motion along the entry line fed forward (0 = eq. 14 as written)"),
        _v("search_gain", "parameter", 0.5, "1", "Gain factor in SEARCH (coarse global camera guidance)"),
        _v("corridor_L", "parameter", defaults.corridor_L, "m", "Largest offset from the entry line for advancing, eqs. (5, 6)"),
        _v("capture_radius", "parameter", defaults.capture_radius, "m", "Capture zone radius around the capture point"),
        _v("vision_period", "parameter", 0.1, "s", "Hand-eye camera period T"),
        _v("vision_timeout", "parameter", 2.0, "s",
           "Age of the last hand-eye sample that triggers SAFE_STOP (after 1.5 vision periods the EE holds still relative to the target)"),
        _v("global_timeout", "parameter", 1.0, "s", "Age of the last global-camera sample that triggers SAFE_STOP in SEARCH"),
        _v("track_tolerance", "parameter", 0.01, "m", "Distance to the tracking point that counts as arrived"),
        _v("track_settle_time", "parameter", 1.0, "s", "Time held at the tracking point before ENTER"),
        _v("gripper_close_time", "parameter", 2.0, "s",
           "Longest time from close_gripper to grasp_confirmed; then the fingers open and the attempt is aborted"),
        _v("capture_margin", "parameter", 0.6, "1", "Close only with the capture point inside this fraction of capture_radius"),
        _v("capture_samples", "parameter", 3, "", "Consecutive fresh samples inside the margin before closing", "integer"),
        _v("vision_latency", "parameter", 0.02, "s", "Camera latency: each sample is predicted forward by its age"),
        _v("capture_speed_max", "parameter", 0.01, "m/s", "Largest speed of the capture point relative to the EE for closing"),
        _v("max_attempts", "parameter", 3, "", "Capture attempts (aborted entries) before SAFE_STOP", "integer"),
        _v("seek_timeout", "parameter", 25.0, "s",
           "Longest time spent getting to the tracking point (APPROACH and RETREAT, TRACK relapses included) per attempt"),
        _v("retreat_hold_time", "parameter", 1.0, "s", "An aborted attempt holds against the target this long while the fingers open"),
        _v("entry_progress_time", "parameter", 6.0, "s", "ENTER aborts after this long without entry_progress_step of advance"),
        _v("entry_progress_step", "parameter", 0.003, "m", "Advance along the entry line that counts as progress"),
        _v("offset_abort_factor", "parameter", 3.0, "1", "ENTER aborts when the offset exceeds this multiple of corridor_L"),
        _v("singularity_min", "parameter", 0.02, "m",
           "ENTER aborts when the smallest singular value of the weighted Jacobian falls below this"),
        _v("reach_sigma_min", "parameter", 0.02, "m",
           "The reach gate: the smallest singular value of the weighted Jacobian (as singularity_min) at which the rest of "
           "the entry, flown ahead, may end"),
        _v("reach_margin", "parameter", 0.005, "m",
           "An entry starts only if the EE could go this much past the close zone's edge (reach_left, in TRACK)"),
        _v("reach_abort_margin", "parameter", 0.015, "m",
           "An entry aborts OUT_OF_REACH once the EE could not come within this much short of the close zone's edge "
           "(reach_left, in ENTER)"),
        _v("reach_retry_wait", "parameter", 5.0, "s",
           "A still target's capture point out of reach this long at the tracking point aborts the attempt OUT_OF_REACH, "
           "and the retreat takes the arm back to where the run began (a moving target is given seek_timeout)"),
        _v("target_filter", "parameter", 1, "", "Estimate the target's pose and twist with the filter (0: use each sample as it is)",
           "boolean"),
        _v("filter_alpha", "parameter", 0.2, "1", "Position and attitude gain of the target-state filter (0 < alpha <= 1)"),
        _v("filter_twist_weight", "parameter", 0.3, "1", "Weight of a measured twist against the filter's own (0 ... 1)"),
        _v("plausible_angle", "parameter", 20.0, "rad", "Largest plausible |q|: beyond it an input is a fault"),
        _v("plausible_angular_rate", "parameter", 20.0, "rad/s", "Largest plausible |qd|, |base_omega|, |marker_omega_cam|"),
        _v("plausible_distance", "parameter", 100.0, "m", "Largest plausible marker or target distance"),
        _v("plausible_speed", "parameter", 20.0, "m/s", "Largest plausible |marker_vel_cam|"),
        _v("quat_norm_tolerance", "parameter", 0.5, "1", "Largest plausible | |quaternion| - 1 | of a quaternion input"),
        _v("v_lin_max", "parameter", 0.05, "m/s", "EE linear speed bound on the planned twist"),
        _v("w_ang_max", "parameter", 0.3, "rad/s", "EE angular speed bound on the planned twist"),
        _v("integral_limit_angular", "parameter", 0.2, "rad.s", "Bound on each angular integrator state (the integral of an angle error)"),
        _v("integral_limit_linear", "parameter", 0.2, "m.s", "Bound on each linear integrator state (the integral of a position error)"),
        _v("dls_damping", "parameter", 0.02, "1", "Damping of the least-squares twist-to-rate map"),
        _v("ang_weight", "parameter", 0.3, "m", "Weight of angular against linear EE rates in least squares"),
        _v("qd_max", "parameter", robot.qd_limit, "rad/s", "Joint rate limits"),
        _v("qdd_max", "parameter", defaults.qdd_max, "rad/s2", "Joint acceleration limits"),
        _v("q_min", "parameter", robot.q_lower, "rad", "Lower joint position limits"),
        _v("q_max", "parameter", robot.q_upper, "rad", "Upper joint position limits"),
        _v("tracking_point_T", "parameter", defaults.tracking_point_T, "m", "Tracking point (EE origin) in the interface frame"),
        _v("capture_point_T", "parameter", defaults.capture_point_T, "m", "Capture point (EE origin) in the interface frame"),
        _v("capture_quat_T", "parameter", (0, 0, 1, 0), "1", "EE attitude at capture in the interface frame (x, y, z, w)"),
        _v("target_com_T", "parameter", defaults.target_com_T, "m", "Target centre of mass in the interface frame, eq. (10)"),
        _v("cam_pos_ee", "parameter", cam.translation, "m", "Camera optical centre in the EE frame (P of eq. 3)"),
        _v("cam_quat_ee", "parameter", cam_quat, "1", "Camera attitude in the EE frame (A_c of eq. 3), x, y, z, w"),
    ]
    outputs = [
        _v("qd_cmd", "output", zeros_n, "rad/s", "Commanded joint rates"),
        _v("qdd_cmd", "output", zeros_n, "rad/s2", "Commanded joint accelerations"),
        _v("q_cmd", "output", zeros_n, "rad", "Commanded joint angles for the end of the step"),
        _v("ee_twist_cmd", "output", np.zeros(6), "",
           "Planned EE twist (omega then v), EE frame (rad/s, m/s): ee_omega_cmd and ee_v_cmd in one vector, without a unit"),
        _v("ee_twist_est", "output", np.zeros(6), "",
           "EE twist from the measured joint rates (omega then v), EE frame: ee_omega_est and ee_v_est in one vector"),
        _v("ee_omega_cmd", "output", np.zeros(3), "rad/s", "Planned EE angular velocity, EE frame"),
        _v("ee_v_cmd", "output", np.zeros(3), "m/s", "Planned EE linear velocity, EE frame"),
        _v("ee_omega_est", "output", np.zeros(3), "rad/s", "EE angular velocity from the measured joint rates, EE frame"),
        _v("ee_v_est", "output", np.zeros(3), "m/s", "EE linear velocity from the measured joint rates, EE frame"),
        _v("phase", "output", int(Phase.SEARCH), "", enum_description(Phase), "integer", Phase),
        _v("offset", "output", 0, "m", "Distance of the EE origin from the entry line"),
        _v("capture_error", "output", 0, "m", "Distance of the EE origin from the capture point"),
        _v("in_corridor", "output", 0, "", "offset below corridor_L", "boolean"),
        _v("close_gripper", "output", 0, "", "Close the fingers", "boolean"),
        _v("safe_stop", "output", 0, "", "In SAFE_STOP", "boolean"),
        _v("fault", "output", int(Fault.NONE), "", enum_description(Fault), "integer", Fault),
        _v("attempt", "output", 1, "", "Capture attempt under way (1 first); an aborted entry starts the next", "integer"),
        _v("abort_reason", "output", int(AbortReason.NONE), "", "Why the last attempt was aborted: " + enum_description(AbortReason),
           "integer", AbortReason),
        _v("capture_error_predicted", "output", 0, "m",
           "Distance of the EE origin from the capture point, the sample predicted forward by its age"),
        _v("reach_left", "output", 0, "m",
           "How far the end of the rest of the entry, flown ahead with the base's reaction, is inside the reach: its smallest "
           "singular value less reach_sigma_min, less what it falls short of the close zone (reach_margin past it in TRACK, "
           "short of it in ENTER); < 0: out of reach"),
        _v("interface_pos_est", "output", (0, 0, 0), "m", "Capture interface position in the EE frame, as the planner uses it (filtered)"),
        _v("interface_vel_est", "output", (0, 0, 0), "m/s", "Estimated inertial velocity of the interface, EE coordinates"),
    ]
    unknown = set(PARAMETER_RANGES) - {v.name for v in params}
    if unknown:
        raise KeyError(f"PARAMETER_RANGES names no parameter: {sorted(unknown)}")
    params = [replace(v, minimum=PARAMETER_RANGES[v.name][0], maximum=PARAMETER_RANGES[v.name][1])
              if v.name in PARAMETER_RANGES else v for v in params]
    return inputs + params + outputs


def pin_quat(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix."""
    q = pin.Quaternion(np.asarray(R))
    q.normalize()
    return (q.x, q.y, q.z, q.w)


def by_causality(table: list[Variable], causality: str) -> list[Variable]:
    return [v for v in table if v.causality == causality]


def start_vector(variables: list[Variable]) -> np.ndarray:
    return np.concatenate([np.array(v.start) for v in variables]) if variables else np.zeros(0)
