"""The kinematic plant's variables and its step, as CasADi expressions.

A pure step `(x, u, p, t, h, noise) -> (x', y)` like the planner's, plus `init(p, noise) -> (x0, y0)`
for the state and readings at t = 0 (they depend on the parameters: poses, sensors). `noise` is a
fresh vector of uniform and standard normal draws per call, which the FMU's instance draws from a
generator seeded by the `seed` parameter: the same seed gives the same run.

Per communication step of length h, in the order of plants/kinematic.py: the gripper command is
taken (a held handle stays held) and may latch the handle at t; two midpoint substeps move the arm
at the commanded rates, the fingers at 0.1 m/s and the base by the momentum it must keep (zero: the
robot starts at rest), and the target coasts; the handle may latch at t + h; then the sensors are
read at t + h (plants/sensors.py: encoders and gyro at their rates, the hand-eye and global cameras
taking frames at theirs and delivering each one `latency` later through a queue of QUEUE_SLOTS).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np
import pinocchio as pin

from controller.kinematics import arm_kinematics, base_jacobian, base_selection, frame_jacobian_base, momentum_matrices
from controller.robot_model import RobotModel
from controller.step import Layout
from controller.symbolic import cholesky_solve, rotation_about, skew
from controller.variables import Variable, ranged_variable
from plants.config import SENSOR_FAULT_KINDS, EncoderModel, GlobalCameraModel, GyroModel, HandEyeCameraModel
from plants.description import FINGER_SPEED, RobotDescription
from plants.readings import PLANNER_READINGS
from plants.sensors import GRASP_CLOSED_FRACTION

SUBSTEPS = 2  # midpoint substeps per communication step (0.01 s at the shipped 0.02 s)
QUEUE_SLOTS = 16  # hand-eye frames in flight: latency x rate must stay below this
GLOBAL_SLOTS = 8
TIME_TOLERANCE = 1e-9  # s, as the Python sensors: a sample due at t is due at t - 1e-9 too
FRAMES = ("base", "ee", "camera", "interface", "target")
COUNTERS = ("frames_taken", "frames_delivered", "frames_dropped", "frames_stale", "frames_marker_unseen",
            "frames_non_finite", "frames_overrun")
EYE_SLOT = Layout([("deliver_at", 1), ("pending", 1), ("has_pos", 1), ("has_rest", 1), ("in_view", 1), ("valid", 1),
                   ("twist_valid", 1), ("pos", 3), ("quat", 4), ("vel", 3), ("omega", 3)])
GLOBAL_SLOT = Layout([("deliver_at", 1), ("pending", 1), ("pos", 3), ("quat", 4)])



def variable_table(robot: RobotDescription, planner_inputs: list[Variable]) -> list[Variable]:
    """Inputs, parameters and outputs of the plant FMU (its contract: docs/plant_fmu.md). The readings
    are the planner's inputs of the same names, as outputs: one definition of what connects."""
    n = len(robot.arm_joints)
    eye, glob, enc, gyro = HandEyeCameraModel(), GlobalCameraModel(), EncoderModel(), GyroModel()
    table = [
        ranged_variable("qd_cmd", "input", np.zeros(n), "rad/s", "Joint rate set points (the planner's qd_cmd)"),
        ranged_variable("close_gripper", "input", 0, "", "Close the gripper (the planner's close_gripper)", "boolean"),
        ranged_variable("initial_q", "parameter", robot.initial_q, "rad", "Arm angles at t = 0", lo=-100, hi=100),
        ranged_variable("initial_base_position", "parameter", (0, 0, 0), "m", "Base position at t = 0 (world)", lo=-1e3, hi=1e3),
        ranged_variable("initial_base_rpy", "parameter", (0, 0, 0), "rad", "Base roll, pitch, yaw at t = 0 (a planar base: yaw only)",
                        lo=-10, hi=10),
        ranged_variable("base_fixed", "parameter", 0, "", "The base is held still (no momentum conservation)", "boolean"),
        ranged_variable("initial_target_position", "parameter", (1.3, 0, 0), "m", "Target body origin at t = 0", lo=-1e3, hi=1e3),
        ranged_variable("initial_target_rpy", "parameter", (0, 0, math.pi), "rad", "Target roll, pitch, yaw at t = 0", lo=-10, hi=10),
        ranged_variable("initial_target_linear_velocity", "parameter", (0, 0, 0), "m/s", "Target velocity (coasting)", lo=-10, hi=10),
        ranged_variable("initial_target_angular_velocity", "parameter", (0, 0, 0), "rad/s", "Target angular velocity (world axes)",
                        lo=-10, hi=10),
        ranged_variable("camera_rate", "parameter", eye.rate_hz, "1/s", "Hand-eye camera frame rate", lo=0.1, hi=1000),
        ranged_variable("camera_latency", "parameter", eye.latency_s, "s", "Hand-eye frame delivery latency", lo=0, hi=10),
        ranged_variable("camera_position_noise", "parameter", eye.position_noise_m, "m", "Marker position noise, 1 sigma per axis",
                        lo=0, hi=10),
        ranged_variable("camera_angle_noise", "parameter", eye.angle_noise_rad, "rad", "Marker attitude noise, 1 sigma per axis",
                        lo=0, hi=10),
        ranged_variable("camera_velocity_noise", "parameter", eye.velocity_noise_m_s, "m/s", "Marker velocity noise", lo=0, hi=10),
        ranged_variable("camera_omega_noise", "parameter", eye.omega_noise_rad_s, "rad/s", "Marker angular rate noise", lo=0, hi=10),
        ranged_variable("camera_dropout", "parameter", eye.dropout, "1", "Probability that a hand-eye frame is lost", lo=0, hi=1),
        ranged_variable("camera_fov", "parameter", math.radians(robot.fov_deg), "rad", "Full field of view of the hand-eye camera",
                        lo=1e-3, hi=math.pi),
        ranged_variable("camera_min_range", "parameter", eye.min_range_m, "m", "Closest the marker is seen", lo=0, hi=100),
        ranged_variable("camera_max_range", "parameter", eye.max_range_m, "m", "Farthest the marker is seen", lo=0, hi=100),
        ranged_variable("camera_measures_twist", "parameter", 0, "", "The camera also measures the marker's twist (paper 2.2)",
                        "boolean"),
        ranged_variable("global_rate", "parameter", glob.rate_hz, "1/s", "Global camera frame rate", lo=0.1, hi=1000),
        ranged_variable("global_latency", "parameter", glob.latency_s, "s", "Global camera latency", lo=0, hi=10),
        ranged_variable("global_position_noise", "parameter", glob.position_noise_m, "m", "Global camera position noise", lo=0, hi=10),
        ranged_variable("global_angle_noise", "parameter", glob.angle_noise_rad, "rad", "Global camera attitude noise", lo=0, hi=10),
        ranged_variable("global_dropout", "parameter", glob.dropout, "1", "Probability that a global frame is lost", lo=0, hi=1),
        ranged_variable("encoder_rate", "parameter", enc.rate_hz, "1/s", "Encoder sample rate", lo=0.1, hi=1e5),
        ranged_variable("encoder_resolution", "parameter", enc.resolution_rad, "rad", "Encoder quantisation step (0: ideal)",
                        lo=0, hi=1),
        ranged_variable("encoder_rate_noise", "parameter", enc.rate_noise_rad_s, "rad/s", "Joint rate noise", lo=0, hi=10),
        ranged_variable("gyro_rate", "parameter", gyro.rate_hz, "1/s", "Gyro sample rate", lo=0.1, hi=1e5),
        ranged_variable("gyro_rate_noise", "parameter", gyro.rate_noise_rad_s, "rad/s", "Gyro noise", lo=0, hi=10),
        *[ranged_variable(f"fault_{kind}", "parameter", (0, 0), "s", f"Window [start, end) of a {kind} sensor fault", lo=0, hi=1e9)
          for kind in SENSOR_FAULT_KINDS],
        ranged_variable("capture_offset", "parameter", robot.capture_offset, "m", "Capture point: this far along the EE x axis",
                        lo=0, hi=10),
        ranged_variable("capture_radius", "parameter", robot.capture_radius, "m", "Radius of the capture zone", lo=1e-6, hi=1),
        ranged_variable("seed", "parameter", 0, "", "Seed of the noise and dropout generator", "integer", lo=0, hi=2**31 - 1),
    ]
    readings = {v.name: replace(v, causality="output") for v in planner_inputs if v.name in PLANNER_READINGS}
    readings["q"] = replace(readings["q"], start=tuple(float(a) for a in robot.initial_q))
    table += [readings[name] for name in PLANNER_READINGS]
    table.append(ranged_variable("q_true", "output", robot.initial_q, "rad", "True arm angles"))
    for frame in FRAMES:
        table += [ranged_variable(f"{frame}_position", "output", (0, 0, 0), "m", f"True {frame} position (world)"),
                  ranged_variable(f"{frame}_orientation", "output", (0, 0, 0, 1), "1", f"True {frame} attitude (xyzw, world)"),
                  ranged_variable(f"{frame}_velocity", "output", (0, 0, 0), "m/s", f"True {frame} velocity (world)"),
                  ranged_variable(f"{frame}_angular_velocity", "output", (0, 0, 0), "rad/s", f"True {frame} angular velocity")]
    table += [
        ranged_variable("finger_position", "output", 0, "m", "Finger travel from open"),
        ranged_variable("gripper_closed", "output", 0, "1", "Finger travel as a fraction of the full travel"),
        ranged_variable("captured", "output", 0, "", "The handle is held", "boolean"),
        ranged_variable("marker_in_view", "output", 0, "", "Truth of the last delivered hand-eye frame: marker in view", "boolean"),
        *[ranged_variable(name, "output", 0, "", f"Hand-eye camera counter: {name.removeprefix('frames_')}", "integer")
          for name in COUNTERS],
    ]
    return table


def state_layout(n: int) -> Layout:
    return Layout([
        ("q", n), ("finger", 1), ("base_p", 3), ("base_R", 9), ("target_p", 3), ("target_R", 9), ("target_v", 3),
        ("target_w", 3), ("captured", 1), ("grip_p", 3), ("grip_R", 9),
        ("next_encoder", 1), ("next_gyro", 1), ("next_eye", 1), ("next_global", 1),
        *[(HELD.get(name, name), size) for name, size in reading_sizes(n)], ("marker_in_view", 1),
        ("eye_queue", QUEUE_SLOTS * EYE_SLOT.size), ("eye_written", 1),
        ("global_queue", GLOBAL_SLOTS * GLOBAL_SLOT.size), ("global_written", 1),
        *[(name, 1) for name in COUNTERS]])


HELD = {"q": "q_reading", "qd": "qd_reading"}  # the state's names of the held encoder readings (q is the truth)


def reading_sizes(n: int) -> list[tuple[str, int]]:
    sizes = {"q": n, "qd": n, "base_quat": 4, "base_omega": 3, "marker_pos_cam": 3, "marker_quat_cam": 4,
             "marker_vel_cam": 3, "marker_omega_cam": 3, "global_pos_base": 3, "global_quat_base": 4}
    return [(name, sizes.get(name, 1)) for name in PLANNER_READINGS]


NOISE_UNIFORM = 2  # hand-eye dropout, global dropout


def noise_normals(n: int) -> int:
    return 12 + 6 + n + 3  # hand-eye pose and twist, global pose, encoder rates, gyro


# ---------------------------------------------------------------- small geometry
def _mat(v: ca.SX) -> ca.SX:
    return ca.reshape(v, 3, 3)


def _vec(R: ca.SX) -> ca.SX:
    return ca.reshape(R, 9, 1)


def matrix_to_quat(R: ca.SX) -> ca.SX:
    """xyzw quaternion of a rotation matrix (Shepperd: from the largest of w, x, y, z)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cands = [
        ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], 1 + tr),
        ca.vertcat(1 + R[0, 0] - R[1, 1] - R[2, 2], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[2, 1] - R[1, 2]),
        ca.vertcat(R[0, 1] + R[1, 0], 1 - R[0, 0] + R[1, 1] - R[2, 2], R[1, 2] + R[2, 1], R[0, 2] - R[2, 0]),
        ca.vertcat(R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 - R[0, 0] - R[1, 1] + R[2, 2], R[1, 0] - R[0, 1]),
    ]
    keys = [tr, R[0, 0], R[1, 1], R[2, 2]]
    best, key = cands[0], keys[0]
    for cand, k in zip(cands[1:], keys[1:], strict=True):
        take = k > key
        best, key = ca.if_else(take, cand, best), ca.if_else(take, k, key)
    q = best / ca.norm_2(best)
    return ca.if_else(q[3] < 0, -q, q)


def rpy_matrix(rpy: ca.SX) -> ca.SX:
    """Rz(yaw) Ry(pitch) Rx(roll), the URDF convention."""
    def axis(k, a):
        e = np.zeros(3)
        e[k] = 1.0
        return rotation_about(ca.DM(e), a)
    return axis(2, rpy[2]) @ axis(1, rpy[1]) @ axis(0, rpy[0])


def _left_jacobian(phi: ca.SX) -> ca.SX:
    """V(phi) of the SE(3) exponential: exp([v, phi]) moves the origin by V v."""
    theta = ca.sqrt(ca.sumsqr(phi) + 1e-30)
    K = skew(phi)
    small = theta < 1e-5
    a = ca.if_else(small, 0.5 - theta**2 / 24, (1 - ca.cos(theta)) / theta**2)
    b = ca.if_else(small, 1.0 / 6 - theta**2 / 120, (theta - ca.sin(theta)) / theta**3)
    return ca.SX.eye(3) + a * K + b * (K @ K)


def _active(window: ca.SX, t: ca.SX) -> ca.SX:
    return ca.logic_and(window[0] <= t, t < window[1])


def _due(next_time: ca.SX, rate: ca.SX, t: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(due, next) of a sampler at times k / rate, as plants/sensors.py's _Periodic."""
    period = 1.0 / rate
    due = t + TIME_TOLERANCE >= next_time
    later = next_time + period * (ca.floor((t + TIME_TOLERANCE - next_time) / period) + 1)
    return due, ca.if_else(due, later, next_time)


# ---------------------------------------------------------------- the plant
@dataclass(frozen=True)
class PlantFunctions:
    step: ca.Function  # (x, u, p, t, h, noise) -> (x_next, y)
    init: ca.Function  # (p, noise) -> (x0, y0)  (outputs dense: the C code writes every entry)
    table: list[Variable]
    inputs: Layout
    params: Layout
    outputs: Layout
    state: Layout
    n_uniform: int
    n_normal: int


class _Model:
    """Builds the expressions for one robot (constants from its URDFs and robots.toml)."""

    def __init__(self, robot_model: RobotModel, robot: RobotDescription):
        self.rm, self.robot = robot_model, robot
        self.n = robot_model.n
        self.S = ca.DM(base_selection(robot_model))
        self.planar = robot_model.base_type == "planar"
        target = pin.buildModelFromUrdf(str(robot.target_urdf))
        data = target.createData()
        pin.framesForwardKinematics(target, data, pin.neutral(target))
        interface = data.oMf[target.getFrameId(robot.interface_link)]
        self.R_TI, self.p_TI = ca.DM(interface.rotation), ca.DM(interface.translation)

    def base_twist(self, q: ca.SX, qd: ca.SX, fixed: ca.SX) -> ca.SX:
        """[v_b; omega_b] in base axes that keeps the robot's momentum zero (pinocchio order)."""
        mom = momentum_matrices(arm_kinematics(self.rm, q))
        H = self.S.T @ mom.H_b @ self.S
        rates = -cholesky_solve(H, self.S.T @ mom.H_bm)
        return ca.if_else(fixed > 0.5, ca.SX.zeros(6), self.S @ rates @ qd)

    def frames(self, x: dict, qd: ca.SX, p: dict) -> dict[str, tuple]:
        """World pose and twist (position, R, velocity, angular velocity) of every frame of FRAMES."""
        q, R_b, p_b = x["q"], _mat(x["base_R"]), x["base_p"]
        kin = arm_kinematics(self.rm, q)
        tw_b = self.base_twist(q, qd, p["base_fixed"])
        w_b = R_b @ tw_b[3:]
        out = {"base": (p_b, R_b, R_b @ tw_b[:3], w_b)}
        for name, frame in (("ee", self.rm.ee_frame), ("camera", self.rm.camera_frame)):
            pose = kin.frame_pose(frame)
            twist = frame_jacobian_base(kin, frame) @ qd + base_jacobian(pose.p) @ tw_b  # [omega; v], base axes
            out[name] = (p_b + R_b @ pose.p, R_b @ pose.R, R_b @ twist[3:], R_b @ twist[:3])
        p_e, R_e, v_e, w_e = out["ee"]
        held = x["captured"] > 0.5
        R_t = ca.if_else(held, R_e @ _mat(x["grip_R"]), _mat(x["target_R"]))
        p_t = ca.if_else(held, p_e + R_e @ x["grip_p"], x["target_p"])
        w_t = ca.if_else(held, w_e, x["target_w"])
        v_t = ca.if_else(held, v_e + ca.cross(w_e, p_t - p_e), x["target_v"])
        out["target"] = (p_t, R_t, v_t, w_t)
        p_i = p_t + R_t @ self.p_TI
        out["interface"] = (p_i, R_t @ self.R_TI, v_t + ca.cross(w_t, p_i - p_t), w_t)
        return out

    def latch(self, x: dict, closing: ca.SX, p: dict, t: ca.SX) -> dict:
        """A closing gripper catches a handle inside the capture zone (not after closing on nothing,
        nor in a grasp_miss fault); the grip holds the target where it was caught."""
        f = self.frames(x, ca.SX.zeros(self.n), p)
        p_e, R_e, _, _ = f["ee"]
        gap = f["interface"][0] - (p_e + p["capture_offset"] * R_e[:, 0])
        closed = x["finger"] / self.robot.finger_travel
        catch = ca.logic_and(ca.logic_and(closing, x["captured"] < 0.5),
                             ca.logic_and(ca.logic_and(closed < 0.99, ca.logic_not(_active(p["fault_grasp_miss"], t))),
                                          ca.norm_2(gap) < p["capture_radius"]))
        p_t, R_t = f["target"][0], f["target"][1]
        return {**x, "captured": ca.if_else(catch, 1, x["captured"]),
                "grip_p": ca.if_else(catch, R_e.T @ (p_t - p_e), x["grip_p"]),
                "grip_R": ca.if_else(catch, _vec(R_e.T @ R_t), x["grip_R"])}

    def move(self, x: dict, qd: ca.SX, closing: ca.SX, p: dict, h: ca.SX) -> dict:
        travel = self.robot.finger_travel
        for _ in range(SUBSTEPS):
            hs = h / SUBSTEPS
            rate = ca.if_else(closing, ca.if_else(x["finger"] < travel, FINGER_SPEED, 0),
                              ca.if_else(x["finger"] > 0, -FINGER_SPEED, 0))
            tw = self.base_twist(x["q"] + qd * hs / 2, qd, p["base_fixed"])  # the midpoint rule
            R_b = _mat(x["base_R"])
            free = x["captured"] < 0.5
            x = {**x, "q": x["q"] + qd * hs, "finger": ca.fmin(ca.fmax(x["finger"] + rate * hs, 0), travel),
                 "base_p": x["base_p"] + R_b @ _left_jacobian(tw[3:] * hs) @ tw[:3] * hs,
                 "base_R": _vec(R_b @ rotation_about(tw[3:], hs)),
                 "target_p": ca.if_else(free, x["target_p"] + x["target_v"] * hs, x["target_p"]),
                 "target_R": ca.if_else(free, _vec(rotation_about(x["target_w"], hs) @ _mat(x["target_R"])),
                                        x["target_R"])}
        return x

    def read_sensors(self, x: dict, qd: ca.SX, p: dict, t: ca.SX, uniform: ca.SX, normal: ca.SX) -> dict:
        """The readings at t, updating the held values, clocks, queues and counters (plants/sensors.py)."""
        n, x = self.n, dict(x)
        f = self.frames(x, qd, p)
        counters = {name: x[name] for name in COUNTERS}
        due, x["next_encoder"] = _due(x["next_encoder"], p["encoder_rate"], t)
        res = p["encoder_resolution"]
        quantised = ca.if_else(res > 0, ca.floor(x["q"] / ca.fmax(res, 1e-300) + 0.5) * res, x["q"])
        x["q_reading"] = ca.if_else(due, quantised, x["q_reading"])
        x["qd_reading"] = ca.if_else(due, qd + p["encoder_rate_noise"] * normal[18:18 + n], x["qd_reading"])
        due, x["next_gyro"] = _due(x["next_gyro"], p["gyro_rate"], t)
        p_b, R_b, _, w_b = f["base"]
        x["base_quat"] = ca.if_else(due, matrix_to_quat(R_b), x["base_quat"])
        x["base_omega"] = ca.if_else(due, R_b.T @ w_b + p["gyro_rate_noise"] * normal[18 + n:21 + n], x["base_omega"])

        # hand-eye camera: take a frame, queue it for delivery `latency` later
        take, x["next_eye"] = _due(x["next_eye"], p["camera_rate"], t)
        counters["frames_taken"] += take
        lost = ca.logic_and(take, ca.logic_or(_active(p["fault_camera_dropout"], t), uniform[0] < p["camera_dropout"]))
        counters["frames_dropped"] += lost
        queued = ca.logic_and(take, ca.logic_not(lost))
        p_c, R_c, v_c, w_c = f["camera"]
        p_i, R_i, v_i, w_i = f["interface"]
        offset = p_i - p_c
        rel = R_c.T @ offset
        distance = ca.norm_2(rel)
        in_cone = ca.logic_and(rel[2] > 0, ca.atan2(ca.sqrt(rel[0] ** 2 + rel[1] ** 2), rel[2]) < p["camera_fov"] / 2)
        facing = ca.dot(R_i[:, 0], p_c - p_i) > 0
        in_range = ca.logic_and(p["camera_min_range"] <= distance, distance <= p["camera_max_range"])
        visible = ca.logic_and(ca.logic_and(in_cone, facing),
                               ca.logic_and(in_range, ca.logic_not(_active(p["fault_marker_out_of_view"], t))))
        non_finite = _active(p["fault_non_finite"], t)
        counters["frames_marker_unseen"] += ca.logic_and(queued, ca.logic_not(visible))
        counters["frames_non_finite"] += ca.logic_and(queued, non_finite)
        sigma = ca.vertcat(*[ca.repmat(p[k], 3, 1) for k in ("camera_position_noise", "camera_angle_noise",
                                                              "camera_velocity_noise", "camera_omega_noise")])
        e = normal[:12] * sigma
        slot = {
            "deliver_at": t + p["camera_latency"], "pending": 1, "has_pos": ca.logic_or(visible, non_finite),
            "has_rest": visible, "in_view": visible, "valid": ca.logic_or(visible, non_finite),
            "twist_valid": ca.logic_and(visible, p["camera_measures_twist"] > 0.5),
            "pos": ca.if_else(non_finite, ca.DM([math.nan] * 3), rel + e[:3]),
            "quat": matrix_to_quat(rotation_about(e[3:6], 1.0) @ R_c.T @ R_i),
            "vel": R_c.T @ (v_i - v_c - ca.cross(w_c, offset)) + e[6:9],
            "omega": R_c.T @ (w_i - w_c) + e[9:12],
        }
        x["eye_queue"], overrun = _enqueue(x["eye_queue"], x["eye_written"], EYE_SLOT, QUEUE_SLOTS, queued,
                                           EYE_SLOT.pack(slot))
        counters["frames_overrun"] += overrun
        x["eye_written"] += queued

        # deliver what is due: the newest due frame sets the readings, each one counts
        slots = [EYE_SLOT.unpack(s) for s in ca.vertsplit(x["eye_queue"], EYE_SLOT.size)]
        is_due = [ca.logic_and(s["pending"] > 0.5, s["deliver_at"] <= t + TIME_TOLERANCE) for s in slots]
        n_due = sum(is_due, ca.SX(0))
        stale = _active(p["fault_stale_samples"], t)
        counters["frames_stale"] += ca.if_else(stale, n_due, 0)
        counters["frames_delivered"] += ca.if_else(stale, 0, n_due)
        apply = ca.logic_not(stale)
        newest = _newest(slots, is_due)
        with_pos = _newest(slots, [ca.logic_and(d, s["has_pos"]) for d, s in zip(is_due, slots, strict=True)])
        with_rest = _newest(slots, [ca.logic_and(d, s["has_rest"]) for d, s in zip(is_due, slots, strict=True)])
        for key, source, field in (("vision_valid", newest, "valid"), ("twist_valid", newest, "twist_valid"),
                                   ("marker_in_view", newest, "in_view"), ("marker_pos_cam", with_pos, "pos"),
                                   ("marker_quat_cam", with_rest, "quat"), ("marker_vel_cam", with_rest, "vel"),
                                   ("marker_omega_cam", with_rest, "omega")):
            found, values = source
            x[key] = ca.if_else(ca.logic_and(apply, found), values[field], x[key])
        x["vision_seq"] = x["vision_seq"] + ca.if_else(apply, n_due, 0)
        kept = [EYE_SLOT.pack({**s, "pending": ca.if_else(d, 0, s["pending"])}) for s, d in zip(slots, is_due, strict=True)]
        x["eye_queue"] = ca.vertcat(*kept)

        # global camera
        take, x["next_global"] = _due(x["next_global"], p["global_rate"], t)
        queued = ca.logic_and(take, ca.logic_not(uniform[1] < p["global_dropout"]))
        e = normal[12:18] * ca.vertcat(ca.repmat(p["global_position_noise"], 3, 1), ca.repmat(p["global_angle_noise"], 3, 1))
        gslot = {"deliver_at": t + p["global_latency"], "pending": 1, "pos": R_b.T @ (p_i - p_b) + e[:3],
                 "quat": matrix_to_quat(rotation_about(e[3:], 1.0) @ R_b.T @ R_i)}
        x["global_queue"], _ = _enqueue(x["global_queue"], x["global_written"], GLOBAL_SLOT, GLOBAL_SLOTS, queued,
                                        GLOBAL_SLOT.pack(gslot))
        x["global_written"] += queued
        gslots = [GLOBAL_SLOT.unpack(s) for s in ca.vertsplit(x["global_queue"], GLOBAL_SLOT.size)]
        g_due = [ca.logic_and(s["pending"] > 0.5, s["deliver_at"] <= t + TIME_TOLERANCE) for s in gslots]
        found, values = _newest(gslots, g_due)
        x["global_pos_base"] = ca.if_else(found, values["pos"], x["global_pos_base"])
        x["global_quat_base"] = ca.if_else(found, values["quat"], x["global_quat_base"])
        x["global_valid"] = ca.if_else(found, 1, x["global_valid"])
        x["global_seq"] = x["global_seq"] + sum(g_due, ca.SX(0))
        x["global_queue"] = ca.vertcat(*[GLOBAL_SLOT.pack({**s, "pending": ca.if_else(d, 0, s["pending"])})
                                         for s, d in zip(gslots, g_due, strict=True)])

        closed = x["finger"] / self.robot.finger_travel
        x["grasp_confirmed"] = ca.logic_and(x["captured"] > 0.5, closed >= GRASP_CLOSED_FRACTION)
        x.update(counters)
        return x

    def outputs(self, x: dict, qd: ca.SX, p: dict) -> dict:
        f = self.frames(x, qd, p)
        y = {name: x[HELD.get(name, name)] for name in PLANNER_READINGS}
        y["q_true"] = x["q"]
        for frame in FRAMES:
            pos, R, v, w = f[frame]
            y.update({f"{frame}_position": pos, f"{frame}_orientation": matrix_to_quat(R), f"{frame}_velocity": v,
                      f"{frame}_angular_velocity": w})
        y.update(finger_position=x["finger"], gripper_closed=x["finger"] / self.robot.finger_travel,
                 captured=x["captured"], marker_in_view=x["marker_in_view"], **{c: x[c] for c in COUNTERS})
        return y


def _enqueue(queue: ca.SX, written: ca.SX, layout: Layout, slots: int, queued: ca.SX, entry: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Write `entry` into slot `written mod slots` when `queued`; (queue, 1 if a pending frame was overwritten)."""
    index = ca.fmod(written, slots)
    parts, overrun = [], ca.SX(0)
    for k, part in enumerate(ca.vertsplit(queue, layout.size)):
        here = ca.logic_and(queued, ca.fabs(index - k) < 0.5)
        overrun = overrun + ca.logic_and(here, part[layout.slices["pending"]] > 0.5)
        parts.append(ca.if_else(here, entry, part))
    return ca.vertcat(*parts), overrun


def _newest(slots: list[dict], chosen: list[ca.SX]) -> tuple[ca.SX, dict]:
    """(any chosen, the fields of the chosen slot delivered latest)."""
    best, found = ca.SX(-1e300), ca.SX(0)
    values = dict(slots[0])
    for s, c in zip(slots, chosen, strict=True):
        take = ca.logic_and(c, s["deliver_at"] >= best)
        values = {k: ca.if_else(take, s[k], values[k]) for k in values}
        best = ca.if_else(take, s["deliver_at"], best)
        found = ca.logic_or(found, c)
    return found, values


def build_plant_functions(robot_model: RobotModel, robot: RobotDescription, planner_inputs: list[Variable],
                          name: str = "plant") -> PlantFunctions:
    """The plant of `robot` (its kinematics from `robot_model`), its readings named as `planner_inputs`."""
    n = robot_model.n
    table = variable_table(robot, planner_inputs)
    lay = {c: Layout([(v.name, v.size) for v in table if v.causality == c]) for c in ("input", "parameter", "output")}
    lay_x = state_layout(n)
    n_normal = noise_normals(n)
    x_sym, u_sym, p_sym = ca.SX.sym("x", lay_x.size), ca.SX.sym("u", lay["input"].size), ca.SX.sym("p", lay["parameter"].size)
    t, h, noise = ca.SX.sym("t"), ca.SX.sym("h"), ca.SX.sym("noise", NOISE_UNIFORM + n_normal)
    uniform, normal = noise[:NOISE_UNIFORM], noise[NOISE_UNIFORM:]
    model = _Model(robot_model, robot)
    p = lay["parameter"].unpack(p_sym)
    u = lay["input"].unpack(u_sym)
    qd = ca.fmin(ca.fmax(u["qd_cmd"], -robot.qd_max), robot.qd_max)  # servos saturate at the URDF's rate limits

    x = lay_x.unpack(x_sym)
    closing = ca.logic_or(u["close_gripper"] > 0.5, x["captured"] > 0.5)  # a held handle stays held
    x = model.latch(x, closing, p, t)
    x = model.move(x, qd, closing, p, h)
    x = model.latch(x, closing, p, t + h)
    x = model.read_sensors(x, qd, p, t + h, uniform, normal)
    step = ca.Function(f"{name}_step", [x_sym, u_sym, p_sym, t, h, noise],
                       [ca.densify(lay_x.pack(x)), ca.densify(lay["output"].pack(model.outputs(x, qd, p)))],
                       ["x", "u", "p", "t", "h", "noise"], ["x_next", "y"], {"cse": True})

    R_b0 = rpy_matrix(p["initial_base_rpy"])
    if model.planar:  # a planar base keeps only the yaw
        R_b0 = rotation_about(ca.DM([0, 0, 1]), ca.atan2(R_b0[1, 0], R_b0[0, 0]))
    zero = ca.SX.zeros(n)
    x0 = {name_: ca.SX.zeros(size) for name_, size in lay_x.fields}
    x0.update(q=p["initial_q"], base_p=p["initial_base_position"], base_R=_vec(R_b0), target_p=p["initial_target_position"],
              target_R=_vec(rpy_matrix(p["initial_target_rpy"])), target_v=p["initial_target_linear_velocity"],
              target_w=p["initial_target_angular_velocity"], grip_R=_vec(ca.SX.eye(3)), q_reading=p["initial_q"],
              base_quat=ca.DM([0, 0, 0, 1]), marker_pos_cam=ca.DM([0, 0, 1]), marker_quat_cam=ca.DM([0, 0, 0, 1]),
              global_quat_base=ca.DM([0, 0, 0, 1]))
    x0 = model.read_sensors(x0, zero, p, ca.SX(0), uniform, normal)
    init = ca.Function(f"{name}_init", [p_sym, noise], [ca.densify(lay_x.pack(x0)), ca.densify(lay["output"].pack(model.outputs(x0, zero, p)))],
                       ["p", "noise"], ["x0", "y0"])
    return PlantFunctions(step, init, table, lay["input"], lay["parameter"], lay["output"], lay_x, NOISE_UNIFORM, n_normal)
