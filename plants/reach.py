"""Can the arm reach the capture pose at all? An inverse-kinematics check, independent of the planner,
that tells a geometric impossibility from a planner failure in a campaign.

The capture pose is the EE origin at the capture point with the capture attitude (the EE's x axis
against the interface's), for the target where it is at time t (coasting from the scenario's initial
pose and velocities). The base is held at its initial pose (a floating base recoils a little as the
arm reaches out, which makes reaching slightly harder, so a "no" here is a "no" there too). Damped
least squares from several starts, joint limits respected.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from plants.config import PlantConfig
from plants.description import describe
from plants.geometry import quat_to_matrix, rpy_to_quat

POSITION_TOLERANCE_M = 0.002
ANGLE_TOLERANCE_RAD = np.radians(2.0)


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


def capture_reachable(config: PlantConfig, t: float = 0.0, starts: int = 12, seed: int = 0) -> bool:
    """True if some arm configuration within the joint limits puts the EE at the capture pose."""
    robot = describe(config.robot)
    planar = robot.base_joint == "planar"
    model = pin.buildModelFromUrdf(str(robot.urdf), pin.JointModelPlanar() if planar else pin.JointModelFreeFlyer())
    data = model.createData()
    q = pin.neutral(model)
    R0 = quat_to_matrix(rpy_to_quat(config.base_rpy))
    if planar:
        yaw = np.arctan2(R0[1, 0], R0[0, 0])
        q[:4] = [config.base_position[0], config.base_position[1], np.cos(yaw), np.sin(yaw)]
        plane_height = config.base_position[2]
    else:
        q[:7] = np.concatenate([config.base_position, rpy_to_quat(config.base_rpy)])
        plane_height = 0.0
    arm_q = [model.joints[model.getJointId(n)].idx_q for n in robot.arm_joints]
    arm_v = [model.joints[model.getJointId(n)].idx_v for n in robot.arm_joints]
    low, high = model.lowerPositionLimit[arm_q], model.upperPositionLimit[arm_q]
    ee = model.getFrameId(robot.ee_link)
    goal = capture_pose(config, t)
    goal = pin.SE3(goal.rotation, goal.translation - np.array([0.0, 0.0, plane_height]))  # the model's plane is z = 0
    rows = [0, 1, 5] if planar else list(range(6))  # a planar arm controls x, y and yaw only
    rng = np.random.default_rng(seed)
    initial = robot.initial_q if config.initial_q is None else np.asarray(config.initial_q, float)
    for k in range(starts):
        q[arm_q] = initial if k == 0 else rng.uniform(low, high)
        for _ in range(300):
            pin.framesForwardKinematics(model, data, q)
            error = pin.log6(data.oMf[ee].actInv(goal)).vector[rows]
            if (np.linalg.norm(error[:2] if planar else error[:3]) < POSITION_TOLERANCE_M
                    and np.linalg.norm(error[2:] if planar else error[3:]) < ANGLE_TOLERANCE_RAD):
                return True
            J = pin.computeFrameJacobian(model, data, q, ee, pin.LOCAL)[np.ix_(rows, arm_v)]
            step = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(len(rows)), error)
            q[arm_q] = np.clip(q[arm_q] + np.clip(step, -0.3, 0.3), low, high)
    return False
