"""Symbolic (CasADi SX) kinematics and momentum of a floating-base arm, built from a pinocchio Model.

Everything is expressed in the base frame (pinocchio joint 1) and depends only on the arm angles:
with zero total momentum the base twist follows from the arm rates, which gives the generalized
Jacobian J* = J_m - J_b H_b^-1 H_bm of the paper. Twists here are ordered [omega; v] as in the
paper; pinocchio orders [v; omega], which the tests account for.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin

from controller.robot_model import RobotModel
from controller.symbolic import cholesky_solve, skew


@dataclass(frozen=True)
class Pose:
    """A rigid transform as SX: rotation R (3x3) and translation p (3x1)."""

    R: ca.SX
    p: ca.SX

    def compose(self, other: Pose) -> Pose:
        return Pose(self.R @ other.R, self.p + self.R @ other.p)


def _const_pose(placement: pin.SE3) -> Pose:
    return Pose(ca.SX(ca.DM(placement.rotation)), ca.SX(ca.DM(placement.translation)))


def _revolute(axis: np.ndarray, angle: ca.SX) -> Pose:
    """Rotation about a fixed unit axis (Rodrigues); zero entries of the axis vanish from the SX graph."""
    K = ca.DM(skew(axis))
    R = ca.SX.eye(3) + ca.sin(angle) * K + (1 - ca.cos(angle)) * (K @ K)
    return Pose(R, ca.SX.zeros(3, 1))


def joint_axis(robot: RobotModel, jid: int) -> np.ndarray:
    """Rotation axis of a revolute joint in its own frame (from its motion subspace)."""
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, pin.neutral(robot.model))
    S = np.asarray(data.joints[jid].S).reshape(6, -1)
    return S[3:, 0] / np.linalg.norm(S[3:, 0])


@dataclass(frozen=True)
class ArmKinematics:
    """Joint poses in the base frame, for one symbolic configuration of the arm."""

    robot: RobotModel
    q: ca.SX
    joint_poses: dict[int, Pose]  # pinocchio joint id -> pose of its frame in the base frame
    axes_base: dict[int, ca.SX]  # joint id -> rotation axis in base coordinates

    def frame_pose(self, name: str) -> Pose:
        frame = self.robot.frame(name)
        parent = frame.parentJoint
        base = self.joint_poses[parent] if parent > 1 else Pose(ca.SX.eye(3), ca.SX.zeros(3, 1))
        return base.compose(_const_pose(frame.placement))

    def ancestors(self, jid: int) -> list[int]:
        chain = []
        while jid > 1:
            chain.append(jid)
            jid = self.robot.model.parents[jid]
        return chain


def arm_kinematics(robot: RobotModel, q: ca.SX) -> ArmKinematics:
    """Forward kinematics of every arm joint frame, relative to the base frame."""
    poses: dict[int, Pose] = {}
    axes: dict[int, ca.SX] = {}
    for k, jid in enumerate(robot.arm_joints):
        parent = robot.model.parents[jid]
        placement = _const_pose(robot.model.jointPlacements[jid])
        before = poses[parent].compose(placement) if parent > 1 else placement
        axis = joint_axis(robot, jid)
        poses[jid] = before.compose(_revolute(axis, q[k]))
        axes[jid] = before.R @ ca.DM(axis)
    return ArmKinematics(robot, q, poses, axes)


def frame_jacobian_base(kin: ArmKinematics, frame: str) -> ca.SX:
    """Arm Jacobian J_m of a frame's twist [omega; v] w.r.t. the arm rates, base coordinates, base still."""
    robot = kin.robot
    point = kin.frame_pose(frame).p
    chain = set(kin.ancestors(robot.frame(frame).parentJoint))
    cols = []
    for jid in robot.arm_joints:
        if jid in chain:
            z = kin.axes_base[jid]
            cols.append(ca.vertcat(z, ca.cross(z, point - kin.joint_poses[jid].p)))
        else:
            cols.append(ca.SX.zeros(6, 1))
    return ca.horzcat(*cols)


def base_jacobian(point: ca.SX) -> ca.SX:
    """J_b: twist [omega; v] of a point rigidly moved by the base twist [v_b; omega_b] (pinocchio order)."""
    return ca.vertcat(ca.horzcat(ca.SX.zeros(3, 3), ca.SX.eye(3)),
                      ca.horzcat(ca.SX.eye(3), -skew(point)))


@dataclass(frozen=True)
class Momentum:
    """Momentum matrices in the base frame: [P; L] = H_b [v_b; omega_b] + H_bm qdot."""

    H_b: ca.SX  # 6x6, pinocchio's M[:6, :6] for a free flyer
    H_bm: ca.SX  # 6xn


def momentum_matrices(kin: ArmKinematics) -> Momentum:
    """Spatial momentum of the whole robot about the base origin, split into base and arm parts."""
    robot = kin.robot
    model = robot.model
    bodies = [1, *robot.arm_joints]
    mass_total = 0.0
    first_moment = ca.SX.zeros(3, 1)
    rot_inertia = ca.SX.zeros(3, 3)
    com: dict[int, ca.SX] = {}
    mass: dict[int, float] = {}
    inertia: dict[int, ca.SX] = {}
    for jid in bodies:
        body = model.inertias[jid]
        pose = kin.joint_poses.get(jid, Pose(ca.SX.eye(3), ca.SX.zeros(3, 1)))
        mass[jid] = float(body.mass)
        com[jid] = pose.p + pose.R @ ca.DM(body.lever)
        inertia[jid] = pose.R @ ca.DM(body.inertia) @ pose.R.T
        mass_total += mass[jid]
        first_moment += mass[jid] * com[jid]
        C = skew(com[jid])
        rot_inertia += inertia[jid] - mass[jid] * (C @ C)
    H_b = ca.vertcat(ca.horzcat(mass_total * ca.SX.eye(3), -skew(first_moment)),
                     ca.horzcat(skew(first_moment), rot_inertia))
    cols = []
    for jid in robot.arm_joints:
        z, origin = kin.axes_base[jid], kin.joint_poses[jid].p
        linear, angular = ca.SX.zeros(3, 1), ca.SX.zeros(3, 1)
        for body in bodies[1:]:
            if jid in kin.ancestors(body):
                v_com = ca.cross(z, com[body] - origin)
                linear += mass[body] * v_com
                angular += inertia[body] @ z + mass[body] * ca.cross(com[body], v_com)
        cols.append(ca.vertcat(linear, angular))
    return Momentum(H_b, ca.horzcat(*cols))


def base_selection(robot: RobotModel) -> np.ndarray:
    """S: base joint velocity -> base twist [v_b; omega_b] (identity for a free flyer; vx, vy, wz if planar)."""
    if robot.base_type == "free-flyer":
        return np.eye(6)
    S = np.zeros((6, 3))
    S[0, 0] = S[1, 1] = S[5, 2] = 1.0
    return S


def rotate_twist(R: ca.SX, twist: ca.SX) -> ca.SX:
    """Change the coordinates of [omega; v] (rows of a Jacobian too) by the rotation R."""
    return ca.vertcat(R @ twist[:3, :], R @ twist[3:, :])


@dataclass(frozen=True)
class EeJacobians:
    """EE Jacobians in the EE frame, [omega; v] rows, arm-rate columns."""

    J_m: ca.SX  # base held still
    J_star: ca.SX  # generalized Jacobian, zero total momentum
    base_twist: ca.SX  # 6xn: the base's twist [v_b; omega_b] (base coordinates) per unit arm rate, zero momentum
    ee: Pose  # EE pose in the base frame
    camera: Pose  # camera pose in the base frame


def ee_jacobians(robot: RobotModel, q: ca.SX) -> EeJacobians:
    """J_m and J* of the end-effector, in EE coordinates, from the arm angles alone."""
    kin = arm_kinematics(robot, q)
    ee = kin.frame_pose(robot.ee_frame)
    J_m = frame_jacobian_base(kin, robot.ee_frame)
    mom = momentum_matrices(kin)
    S = ca.DM(base_selection(robot))
    H_b = S.T @ mom.H_b @ S
    base_rates = -cholesky_solve(H_b, S.T @ mom.H_bm)  # base joint velocity per unit arm rate
    base_twist = S @ base_rates
    J_star = J_m + base_jacobian(ee.p) @ base_twist
    return EeJacobians(rotate_twist(ee.R.T, J_m), rotate_twist(ee.R.T, J_star), base_twist, ee,
                       kin.frame_pose(robot.camera_frame))
