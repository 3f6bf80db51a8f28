"""Is a capture physically possible at all? An inverse-kinematics check, independent of the planner,
that tells a geometric impossibility from a planner failure in a campaign.

The capture pose is the EE origin at the capture point with the capture attitude (the EE's x axis
against the interface's), for the target where it is at time t (coasting from the scenario's initial
pose and velocities).

A fixed base stays where it is. A floating base recoils as the arm moves (its momentum stays zero):
the check moves the arm along a straight joint-space path from its initial configuration and
integrates the base's reaction on the way, as the kinematic plant does, so the EE pose it tests is
one the robot can actually be in. (The base's attitude after a motion depends on the path; a
planner could steer it with joint cycles, which this one does not, so "no" means "not by a direct
motion".) Damped least squares with the generalized Jacobian, from several starts, joint limits
respected; a pose reached only at a singularity does not count.

A moving target is possible if at some time within the run the capture pose is reachable and the
EE, at its speed bound, could have got there along the approach a contact-free capture takes: to the
tracking point, then down the entry line.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from plants.config import PlantConfig
from plants.description import describe
from plants.geometry import quat_to_matrix, rpy_to_quat
from plants.kinematic import free_momentum_rows, momentum_base_velocity

POSITION_TOLERANCE_M = 0.002
ANGLE_TOLERANCE_RAD = np.radians(2.0)
PATH_STEP_RAD = 0.05  # the longest joint step of the base-reaction integration
ITERATIONS = 150
# a pose reached only at a singularity cannot be captured (the arm cannot move one way there): the
# smallest singular value of the Jacobian, angular rows weighted by ANGULAR_WEIGHT_M, must be at least
# SINGULAR_MIN_M (the planner's ang_weight, and half its singularity_min: the check is the lenient one)
ANGULAR_WEIGHT_M = 0.3
SINGULAR_MIN_M = 0.01
STALL_ITERATIONS = 10  # a start is given up after this many iterations without a 1 % improvement


def capture_pose(config: PlantConfig, t: float) -> pin.SE3:
    """Where the EE frame must be to capture, with the target coasted for t seconds."""
    robot = describe(config.robot)
    target = pin.buildModelFromUrdf(str(robot.target_urdf))
    data = target.createData()
    pin.framesForwardKinematics(target, data, pin.neutral(target))
    interface_in_target = data.oMf[target.getFrameId(robot.interface_link)]
    R0 = quat_to_matrix(rpy_to_quat(config.target_rpy))
    pose = pin.SE3(pin.exp3(np.asarray(config.target_angular_velocity) * t) @ R0,
                   np.asarray(config.target_position) + np.asarray(config.target_linear_velocity) * t)
    interface = pose * interface_in_target
    turn = pin.SE3(pin.exp3(np.array([0.0, 0.0, np.pi])), np.array([robot.capture_offset, 0.0, 0.0]))
    return interface * turn


@dataclass
class _Robot:
    """The robot at its initial state, and the index sets the check needs."""

    model: pin.Model
    data: pin.Data
    q0: np.ndarray
    arm_q: list[int]
    arm_v: list[int]
    nb: int
    rows: list[int]  # controlled EE twist components, and the free momentum components (same indices)
    ee: int
    plane_height: float
    base_fixed: bool

    @property
    def planar(self) -> bool:
        return len(self.rows) == 3


def _robot(config: PlantConfig) -> _Robot:
    robot = describe(config.robot)
    planar = robot.base_joint == "planar"
    model = pin.buildModelFromUrdf(str(robot.urdf), pin.JointModelPlanar() if planar else pin.JointModelFreeFlyer())
    q = pin.neutral(model)
    R0 = quat_to_matrix(rpy_to_quat(config.base_rpy))
    if planar:
        yaw = np.arctan2(R0[1, 0], R0[0, 0])
        q[:4] = [config.base_position[0], config.base_position[1], np.cos(yaw), np.sin(yaw)]
    else:
        q[:7] = np.concatenate([config.base_position, rpy_to_quat(config.base_rpy)])
    arm_q = [model.joints[model.getJointId(n)].idx_q for n in robot.arm_joints]
    arm_v = [model.joints[model.getJointId(n)].idx_v for n in robot.arm_joints]
    q[arm_q] = robot.initial_q if config.initial_q is None else np.asarray(config.initial_q, float)
    return _Robot(model, model.createData(), q, arm_q, arm_v, model.joints[1].nv, free_momentum_rows(planar),
                  model.getFrameId(robot.ee_link), config.base_position[2] if planar else 0.0, config.base_fixed)


def _moved_to(r: _Robot, arm: np.ndarray) -> np.ndarray:
    """The configuration after the arm moved straight (in joint space) from its start to `arm`, the
    base reacting on the way (midpoint rule, as the kinematic plant integrates it)."""
    q = r.q0.copy()
    if r.base_fixed:
        q[r.arm_q] = arm
        return q
    delta = arm - r.q0[r.arm_q]
    steps = max(1, int(np.ceil(np.max(np.abs(delta)) / PATH_STEP_RAD)))
    v = np.zeros(r.model.nv)
    v[r.arm_v] = delta / steps
    for _ in range(steps):
        v[: r.nb] = momentum_base_velocity(r.model, r.data, q, v, r.nb, r.rows)
        mid = pin.integrate(r.model, q, v / 2)
        v[: r.nb] = momentum_base_velocity(r.model, r.data, mid, v, r.nb, r.rows)
        q = pin.integrate(r.model, q, v)
    q[r.arm_q] = arm  # exact at the end, whatever the rounding on the way
    return q


def _jacobian(r: _Robot, q: np.ndarray) -> np.ndarray:
    """The EE Jacobian (local frame) of the arm joints, with the base's reaction when it floats (the
    generalized Jacobian)."""
    J = pin.computeFrameJacobian(r.model, r.data, q, r.ee, pin.LOCAL)[r.rows]
    if r.base_fixed:
        return J[:, r.arm_v]
    Ag = pin.computeCentroidalMap(r.model, r.data, q)[r.rows]
    return J[:, r.arm_v] - J[:, : r.nb] @ np.linalg.solve(Ag[:, : r.nb], Ag[:, r.arm_v])


def _reaches(r: _Robot, goal: pin.SE3, starts: int, rng: np.random.Generator) -> bool:
    low, high = r.model.lowerPositionLimit[r.arm_q], r.model.upperPositionLimit[r.arm_q]
    goal = pin.SE3(goal.rotation, goal.translation - np.array([0.0, 0.0, r.plane_height]))  # the model's plane is z = 0
    n_pos = 2 if r.planar else 3
    for k in range(starts):
        arm = r.q0[r.arm_q].copy() if k == 0 else rng.uniform(low, high)
        best, best_at = np.inf, 0
        for i in range(ITERATIONS):
            q = _moved_to(r, arm)
            pin.framesForwardKinematics(r.model, r.data, q)
            error = pin.log6(r.data.oMf[r.ee].actInv(goal)).vector[r.rows]
            J = _jacobian(r, q)
            if np.linalg.norm(error[:n_pos]) < POSITION_TOLERANCE_M and np.linalg.norm(error[n_pos:]) < ANGLE_TOLERANCE_RAD:
                weights = np.where(np.arange(len(r.rows)) < n_pos, 1.0, ANGULAR_WEIGHT_M)
                if np.linalg.svd(weights[:, None] * J, compute_uv=False)[-1] >= SINGULAR_MIN_M:
                    return True
                break  # reached, but at a singularity: another start may find another branch
            size = float(np.linalg.norm(error))
            if size < 0.99 * best:
                best, best_at = size, i
            elif i - best_at >= STALL_ITERATIONS:  # stuck (at a joint limit, or at a local minimum)
                break
            step = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(len(r.rows)), error)
            arm = np.clip(arm + np.clip(step, -0.3, 0.3), low, high)
    return False


def capture_reachable(config: PlantConfig, t: float = 0.0, starts: int = 8, seed: int = 0) -> bool:
    """True if some arm configuration within the joint limits, reached directly from the start (the
    base recoiling unless it is fixed), puts the EE at the capture pose of time t."""
    return _reaches(_robot(config), capture_pose(config, t), starts, np.random.default_rng(seed))


def capture_possible(config: PlantConfig, duration_s: float, ee_speed_max: float, dt: float = 1.0,
                     starts: int = 8, seed: int = 0) -> bool:
    """True if at some time t <= duration_s the capture pose is reachable and the EE, from its start at
    ee_speed_max, could be there by t: via the tracking point and the entry line (a static target:
    reachable at t = 0)."""
    r = _robot(config)
    robot = describe(config.robot)
    entry = robot.tracking_offset - robot.capture_offset
    rng = np.random.default_rng(seed)
    moving = np.any(config.target_linear_velocity) or np.any(config.target_angular_velocity)
    pin.framesForwardKinematics(r.model, r.data, r.q0)
    ee0 = r.data.oMf[r.ee].translation + np.array([0.0, 0.0, r.plane_height])
    for t in np.arange(0.0, duration_s + 1e-9, dt) if moving else [0.0]:
        goal = capture_pose(config, float(t))
        tracking = goal.translation - goal.rotation[:, 0] * entry  # the EE's x axis points down the entry line
        if moving and np.linalg.norm(tracking - ee0) + entry > ee_speed_max * t:
            continue
        if _reaches(r, goal, starts, rng):
            return True
    return False


@dataclass(frozen=True)
class Placement:
    """Where the target of a scenario may go for a capture from the robot's initial configuration."""

    reachable: bool  # the capture pose, as placed, is reachable (at t = 0)
    position: tuple[float, float, float]  # the proposed target position: the given one when it is reachable
    moved_m: float  # how far toward the base the proposal moves the target (0 when reachable; NaN: none found)
    room_m: float  # reachable as placed: how much further out, along the same line, it still is


def placement_advice(config: PlantConfig, max_move_m: float = 0.5, step_m: float = 0.02) -> Placement:
    """Whether the target is in reach as placed, and if not the nearest placement that is, moving it
    horizontally toward the base in `step_m` steps (its attitude kept); if so, how much room there is
    further out. The same judge as the envelope's "possible" column (capture_reachable)."""
    target = np.asarray(config.target_position, dtype=float)
    inward = np.asarray(config.base_position, dtype=float) - target
    inward[2] = 0.0
    inward /= max(np.linalg.norm(inward), 1e-9)

    def reachable(d: float) -> bool:
        return capture_reachable(dataclasses.replace(config, target_position=tuple(target + d * inward)))

    steps = np.arange(step_m, max_move_m + 1e-9, step_m)
    if reachable(0.0):
        room = next((d for d in steps if not reachable(-d)), max_move_m + step_m) - step_m
        return Placement(True, _point(target), 0.0, round(float(room), 3))
    found = next((d for d in steps if reachable(float(d))), None)
    if found is None:
        return Placement(False, _point(target), float("nan"), 0.0)
    return Placement(False, _point(target + found * inward), round(float(found), 3), 0.0)


def _point(p: np.ndarray) -> tuple[float, float, float]:
    return tuple(round(float(x), 4) for x in p)
