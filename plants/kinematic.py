"""The kinematic plant: ideal joint-rate servos, the base reacting so that the robot's momentum is
conserved (pinocchio's centroidal map), the target coasting; no contact dynamics, but the same
collision shapes posed in pybullet give a geometric clearance check. Fast: for tests and campaigns.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dgesv

from plants.base import BodyState, Plant, Truth
from plants.clearance import Clearance
from plants.description import FINGER_SPEED, RobotDescription
from plants.geometry import cross, matrix_to_quat, quat_to_matrix, rpy_to_quat
from plants.scene import Scene

_KINEMATIC_STEP = 0.01  # s: integration step of the base reaction


def free_momentum_rows(planar: bool) -> list[int]:
    """The momentum components a base is free in: x, y and yaw for a planar base, all six (in order)
    for a floating one."""
    return [0, 1, 5] if planar else list(range(6))


def momentum_base_velocity(model: pin.Model, data: pin.Data, q: np.ndarray, v: np.ndarray, nb: int,
                           rows: list[int]) -> np.ndarray:
    """The base velocity that keeps the robot's momentum zero (it starts at rest) while the joints move
    at v[nb:]; `rows`: free_momentum_rows."""
    Ag = pin.computeCentroidalMap(model, data, q)
    if len(rows) < len(Ag):  # a planar base: its free components (take: a fifth of fancy indexing's cost)
        Ag = Ag.take(rows, axis=0)
    # LAPACK's gesv, as numpy.linalg.solve calls it, without the wrapper's checks: a quarter of the cost
    # of the inner loop of plants/reach.py, which calls this a million times per envelope campaign
    _, _, base_v, info = dgesv(Ag[:, :nb], Ag[:, nb:] @ v[nb:])
    if info != 0:
        raise np.linalg.LinAlgError("the base's centroidal map is singular")
    return -base_v


def rigid_inertia(urdf: str) -> np.ndarray:
    """Rotational inertia of a whole (target) model about its body frame origin (body coordinates)."""
    model = pin.buildModelFromUrdf(urdf)
    data = model.createData()
    pin.ccrba(model, data, pin.neutral(model), np.zeros(model.nv))
    return data.Ig.inertia.copy()


def floating_model(robot: RobotDescription) -> pin.Model:
    """The robot's pinocchio model on its floating base (planar or free flyer), fingers as joints."""
    root = pin.JointModelPlanar() if robot.base_joint == "planar" else pin.JointModelFreeFlyer()
    return pin.buildModelFromUrdf(str(robot.urdf), root)


def total_momentum(model: pin.Model, data: pin.Data, q: np.ndarray, v: np.ndarray, plane_height: float,
                   target: BodyState, target_mass: float, target_inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear and angular momentum (about the world origin) of the robot at (q, v), by pinocchio's
    centroidal momentum, plus a rigid target's; a planar model sits `plane_height` above its plane."""
    h = pin.computeCentroidalMomentum(model, data, q, v)
    com = data.com[0] + np.array([0.0, 0.0, plane_height])
    R, m_v = target.rotation, target_mass * target.linear_velocity
    spin = R @ target_inertia @ R.T @ target.angular_velocity
    return h.linear + m_v, h.angular + cross(com, h.linear) + cross(target.position, m_v) + spin


class KinematicPlant(Plant):
    name = "kinematic"

    def __init__(self) -> None:
        super().__init__()
        self.scene: Scene | None = None
        self._truth: Truth | None = None

    def _reset_physics(self) -> None:
        cfg, robot = self.config, self.robot
        self.model = floating_model(robot)
        self.data = self.model.createData()
        # a planar base moves in the table's plane at the base's height; momentum normal to it goes to the table
        self._plane_height = cfg.base_position[2] if robot.base_joint == "planar" else 0.0
        self._momentum_rows = free_momentum_rows(robot.base_joint == "planar")
        q = pin.neutral(self.model)
        R0 = quat_to_matrix(rpy_to_quat(cfg.base_rpy))
        if robot.base_joint == "planar":
            yaw = np.arctan2(R0[1, 0], R0[0, 0])
            q[:4] = [cfg.base_position[0], cfg.base_position[1], np.cos(yaw), np.sin(yaw)]
        else:
            q[:7] = np.concatenate([cfg.base_position, rpy_to_quat(cfg.base_rpy)])
        self._arm_v = [self.model.joints[self.model.getJointId(n)].idx_v for n in robot.arm_joints]
        self._arm_q = [self.model.joints[self.model.getJointId(n)].idx_q for n in robot.arm_joints]
        self._finger_v = [self.model.joints[self.model.getJointId(n)].idx_v for n in robot.finger_joints]
        self._finger_q = [self.model.joints[self.model.getJointId(n)].idx_q for n in robot.finger_joints]
        q0 = robot.initial_q if cfg.initial_q is None else np.asarray(cfg.initial_q, dtype=float)
        q[self._arm_q] = q0
        self.q, self.v = q, np.zeros(self.model.nv)
        self.nb = self.model.joints[1].nv
        self._frames = {n: self.model.getFrameId(n) for n in ("base_link", robot.ee_link, robot.camera_link)}
        # the target: its body frame at its centre of mass, coasting; interface placement from its URDF
        target = pin.buildModelFromUrdf(str(robot.target_urdf))
        tdata = target.createData()
        pin.framesForwardKinematics(target, tdata, pin.neutral(target))
        self._interface_in_target = tdata.oMf[target.getFrameId(robot.interface_link)]
        self.target_pose = pin.SE3(quat_to_matrix(rpy_to_quat(cfg.target_rpy)), np.array(cfg.target_position, float))
        self.target_v = np.array(cfg.target_linear_velocity, float)
        self.target_w = np.array(cfg.target_angular_velocity, float)
        self._target_body_inertia = rigid_inertia(str(robot.target_urdf))
        self._grip: pin.SE3 | None = None
        self._qd_cmd = np.zeros(len(self._arm_v))
        self._close = False
        if self.scene is None:
            self.scene = Scene(robot.urdf, "fixed", robot.target_urdf, "fixed", cfg.physics_step_s)
            self.clearances = Clearance(self.scene, robot)
        self.clearances.reset()
        self._truth = None

    def command(self, qd_cmd: np.ndarray, close_gripper: bool) -> None:
        self._qd_cmd = np.asarray(qd_cmd, dtype=float).copy()
        self._close = close_gripper or self.captured  # a held handle stays held
        self._latch_capture()

    def _latch_capture(self) -> None:
        """While the fingers close, a handle inside the capture zone is caught and held."""
        if not self._close or self.captured:
            return
        truth = self.truth()
        if self.can_latch(truth) and self.in_capture_zone(truth):
            self.captured = True
            self._grip = pin.SE3(truth.ee.rotation, truth.ee.position).actInv(self.target_pose)

    def _base_velocity(self, v_joints: np.ndarray) -> np.ndarray:
        if self.config.base_fixed:
            return np.zeros(self.nb)
        return momentum_base_velocity(self.model, self.data, self.q, v_joints, self.nb, self._momentum_rows)

    def advance(self, dt: float) -> None:
        substeps = max(1, round(dt / _KINEMATIC_STEP))
        h = dt / substeps
        travel = self.robot.finger_travel
        for _ in range(substeps):
            v = np.zeros(self.model.nv)
            v[self._arm_v] = self._qd_cmd
            fingers = self.q[self._finger_q]
            v[self._finger_v] = np.where(self._close, np.where(fingers < travel, FINGER_SPEED, 0.0),
                                         np.where(fingers > 0, -FINGER_SPEED, 0.0))
            v[: self.nb] = self._base_velocity(v)
            self.v = v
            # midpoint: the base rate at the half step, for second-order accuracy of the reaction
            q_mid = pin.integrate(self.model, self.q, v * h / 2)
            q_saved, self.q = self.q, q_mid
            v[: self.nb] = self._base_velocity(v)
            self.q = pin.integrate(self.model, q_saved, v * h)
            self.q[self._finger_q] = np.clip(self.q[self._finger_q], 0, travel)
            if self._grip is None:
                self.target_pose = pin.SE3(pin.exp3(self.target_w * h) @ self.target_pose.rotation,
                                           self.target_pose.translation + self.target_v * h)
        self.v = v
        self.time += dt
        self._truth = None
        self._latch_capture()
        if not self.captured and self.clearances.touching(self._clearance_state()):
            self.contact_count += 1

    def _frame_state(self, name: str) -> BodyState:
        fid = self._frames[name]
        M = self.data.oMf[fid]
        twist = pin.getFrameVelocity(self.model, self.data, fid, pin.LOCAL_WORLD_ALIGNED)
        position = M.translation + np.array([0.0, 0.0, self._plane_height])
        return BodyState(position, matrix_to_quat(M.rotation), twist.linear.copy(), twist.angular.copy())

    def truth(self) -> Truth:
        if self._truth is not None:
            return self._truth
        model, data, robot = self.model, self.data, self.robot
        self.v[: self.nb] = self._base_velocity(self.v)  # consistent with the current configuration
        pin.forwardKinematics(model, data, self.q, self.v)
        pin.updateFramePlacements(model, data)
        base, ee, cam = (self._frame_state(n) for n in ("base_link", robot.ee_link, robot.camera_link))
        if self._grip is not None:
            self.target_pose = pin.SE3(ee.rotation, ee.position) * self._grip
            self.target_w = ee.angular_velocity
            self.target_v = ee.point_velocity(self.target_pose.translation)
        T = self.target_pose
        target = BodyState(T.translation.copy(), matrix_to_quat(T.rotation), self.target_v, self.target_w)
        I_T = T * self._interface_in_target
        interface = BodyState(I_T.translation.copy(), matrix_to_quat(I_T.rotation),
                              target.point_velocity(I_T.translation), self.target_w)
        q_arm = self.q[self._arm_q]
        fingers = self.q[self._finger_q]
        frames = {"base": base, "ee": ee, "camera": cam, "interface": interface, "target": target}
        self._truth = Truth(self.time, q_arm.copy(), self._qd_cmd.copy(), self.captured,
                            float(np.mean(fingers) / robot.finger_travel), frames.__getitem__)
        return self._truth

    def momentum(self) -> tuple[np.ndarray, np.ndarray]:
        """The robot's centroidal momentum (moved to the world origin) plus the coasting target's."""
        truth = self.truth()
        return total_momentum(self.model, self.data, self.q, self.v, self._plane_height, truth.target,
                              self.robot.target_mass, self._target_body_inertia)

    def _clearance_state(self) -> np.ndarray:
        return self.clearances.state(self.truth(), self.q[self._arm_q + self._finger_q])

    def clearance(self) -> float:
        """The same collision shapes, posed in pybullet (only when they can have come near)."""
        return self.clearances.value(self._clearance_state())

    def close(self) -> None:
        if self.scene is not None:
            self.scene.close()
            self.scene = None
