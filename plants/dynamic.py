"""The pybullet plants: the air-bearing rig replica (`rig`) and the free-floating space robot
(`space`). Joint velocity servos with torque limits, real contacts, zero gravity (on the table
the air bearings carry the weight), the capture held by a fixed constraint.
"""

from __future__ import annotations

import numpy as np

from plants.base import CLEARANCE_CAP_M, Plant, Truth
from plants.geometry import rpy_to_quat
from plants.quiet_pybullet import pybullet as pb
from plants.scene import Scene

_FINGER_FORCE = 50.0


class PybulletPlant(Plant):
    """Rigid-body physics of robot and target in pybullet."""

    name = "pybullet"
    robot_name: str | None = None  # the robot this plant models; None: any

    def __init__(self) -> None:
        super().__init__()
        self.scene: Scene | None = None
        self._truth: Truth | None = None
        self._close = False

    def _reset_physics(self) -> None:
        cfg, robot = self.config, self.robot
        if self.robot_name is not None and cfg.robot != self.robot_name:
            raise ValueError(f"plant {self.name!r} models the {self.robot_name!r} robot, not {cfg.robot!r}")
        if self.scene is not None:
            self.scene.close()
        free = "planar" if robot.base_joint == "planar" else "free"
        target_mode = "planar" if robot.target_base_joint == "planar" else "free"
        self.scene = Scene(robot.urdf, "fixed" if cfg.base_fixed else free, robot.target_urdf, target_mode,
                           cfg.physics_step_s)
        q0 = robot.initial_q if cfg.initial_q is None else np.asarray(cfg.initial_q, dtype=float)
        s = self.scene
        joints = dict(zip(robot.arm_joints, q0, strict=True)) | dict.fromkeys(robot.finger_joints, 0.0)
        s.set_pose(s.robot, cfg.base_position, rpy_to_quat(cfg.base_rpy), joints)
        s.set_pose(s.target, cfg.target_position, rpy_to_quat(cfg.target_rpy), {}, cfg.target_linear_velocity,
                   cfg.target_angular_velocity)
        self._arm = [s.robot.joints[n] for n in robot.arm_joints]
        self._fingers = [s.robot.joints[n] for n in robot.finger_joints]
        self._frame_links = {"base": (s.robot, "base_link"), "ee": (s.robot, robot.ee_link),
                             "camera": (s.robot, robot.camera_link), "interface": (s.target, robot.interface_link),
                             "target": (s.target, "target_body")}
        self._close = False
        self._drive_fingers()
        self.command(np.zeros(len(self._arm)), False)
        self._truth = None

    def command(self, qd_cmd: np.ndarray, close_gripper: bool) -> None:
        s, c = self.scene, self.scene.client
        pb.setJointMotorControlArray(s.robot.uid, self._arm, pb.VELOCITY_CONTROL, targetVelocities=list(qd_cmd),
                                     forces=list(self.robot.effort), physicsClientId=c)
        close = close_gripper or self.captured  # a held handle stays held
        if close != self._close:
            self._close = close
            self._drive_fingers()
        self._latch_capture()

    def _drive_fingers(self) -> None:
        target = self.robot.finger_travel if self._close else 0.0
        pb.setJointMotorControlArray(self.scene.robot.uid, self._fingers, pb.POSITION_CONTROL,
                                     targetPositions=[target] * 2, forces=[_FINGER_FORCE] * 2,
                                     physicsClientId=self.scene.client)

    def advance(self, dt: float) -> None:
        substeps = max(1, round(dt / self.config.physics_step_s))
        for _ in range(substeps):
            self.scene.step()
            if not self.captured and self.scene.touching():
                self.contact_count += 1
        self.time += dt
        self._truth = None
        self._latch_capture()

    def _latch_capture(self) -> None:
        """While the fingers close, a handle inside the capture zone is caught and held."""
        if self._close and not self.captured and self.can_latch(self.truth()) and self.in_capture_zone(self.truth()):
            self.scene.attach(self.robot.ee_link)
            self.captured = True

    def truth(self) -> Truth:
        if self._truth is not None:
            return self._truth
        s, robot = self.scene, self.robot
        states = pb.getJointStates(s.robot.uid, self._arm + self._fingers, physicsClientId=s.client)
        n = len(self._arm)
        q, qd = np.array([st[0] for st in states[:n]]), np.array([st[1] for st in states[:n]])
        fingers = sum(st[0] for st in states[n:]) / (len(states) - n)
        self._truth = Truth(self.time, q, qd, self.captured, float(fingers / robot.finger_travel), self._frame)
        return self._truth

    def _frame(self, name: str):
        body, link = self._frame_links[name]
        return self.scene.frame(body, link)

    def poses(self) -> list[float]:
        s, robot = self.scene, self.robot
        ee_and_base = s.poses(s.robot, (robot.ee_link, "base_link"))
        return ee_and_base[:7] + s.poses(s.target, (robot.interface_link, "target_body")) + ee_and_base[7:]

    def momentum(self) -> tuple[np.ndarray, np.ndarray]:
        P_r, L_r = self.scene.momentum(self.scene.robot)
        P_t, L_t = self.scene.momentum(self.scene.target)
        return P_r + P_t, L_r + L_t

    def clearance(self) -> float:
        return 0.0 if self.scene.touching() else self.scene.clearance(CLEARANCE_CAP_M)

    def close(self) -> None:
        if self.scene is not None:
            self.scene.close()
            self.scene = None


class RigPlant(PybulletPlant):
    """The air-bearing rig replica: 3-DOF arm on a planar floating base, planar floating target."""

    name = "rig"
    robot_name = "rig"


class SpacePlant(PybulletPlant):
    """The 6-DOF arm on a free-floating satellite, with a free-floating (tumbling) target."""

    name = "space"
    robot_name = "space"
