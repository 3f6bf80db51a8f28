"""The robot and target as pybullet bodies: loading (planar, free or fixed base), frame states,
contacts, clearance, momentum and the capture constraint.

The dynamic plants step this scene; the kinematic plant only poses it to ask for clearance.
A planar base is a fixed world link carrying an x slider, a y slider and a yaw joint: the
air-bearing table's three degrees of freedom, frictionless (their motors are switched off).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plants.base import BodyState
from plants.geometry import quat_rotations
from plants.quiet_pybullet import pybullet as pb

PLANAR_JOINTS = ("planar_x", "planar_y", "planar_yaw")
_SLIDER_MASS = 1e-4  # the slider links of a planar base; small next to any real link


def planar_urdf(urdf_text: str, root_link: str) -> str:
    """The URDF with a world link and three planar joints above its root link."""
    head, sep, rest = urdf_text.partition("  <link ")
    if not sep:
        raise ValueError("URDF has no link")
    inertial = (f'<inertial><mass value="{_SLIDER_MASS}"/>'
                '<inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/></inertial>')
    chain = ['  <link name="world"/>\n',
             f'  <link name="planar_x_link">{inertial}</link>\n', f'  <link name="planar_y_link">{inertial}</link>\n']
    joints = [("planar_x", "prismatic", "world", "planar_x_link", "1 0 0"),
              ("planar_y", "prismatic", "planar_x_link", "planar_y_link", "0 1 0"),
              ("planar_yaw", "continuous", "planar_y_link", root_link, "0 0 1")]
    for name, kind, parent, child, axis in joints:
        limit = '<limit lower="-100" upper="100" effort="0" velocity="100"/>' if kind == "prismatic" else ""
        chain.append(f'  <joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
                     f'<origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="{axis}"/>{limit}</joint>\n')
    return head + "".join(chain) + sep + rest


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b of k x 3 arrays (np.cross is slow on small arrays)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


@dataclass
class Body:
    """One multibody and the indices of its named links and joints."""

    uid: int
    mode: str  # "planar", "free" or "fixed"
    links: dict[str, int]  # link name -> pybullet link index (-1: the base)
    joints: dict[str, int]  # joint name -> joint index
    masses: np.ndarray  # per link index + 1 (base first)
    inertias: np.ndarray  # local principal inertias, same order
    root: int  # link index of the URDF root link
    colliding_links: tuple[int, ...]  # links with a collision shape
    base_inertial: tuple  # the base's inertial frame in its URDF frame (position, xyzw): pybullet places bases by it

    @property
    def moving_links(self) -> list[int]:
        return list(range(len(self.masses) - 1))


class Scene:
    """A pybullet world (DIRECT, zero gravity) holding the robot and the target."""

    def __init__(self, robot_urdf: Path, robot_mode: str, target_urdf: Path, target_mode: str, step_s: float):
        self.client = pb.connect(pb.DIRECT)
        self._tmp = tempfile.TemporaryDirectory(prefix="grapple_scene_")
        pb.setGravity(0, 0, 0, physicsClientId=self.client)
        pb.setTimeStep(step_s, physicsClientId=self.client)
        pb.setPhysicsEngineParameter(numSolverIterations=50, deterministicOverlappingPairs=1, physicsClientId=self.client)
        self.robot = self._load(robot_urdf, robot_mode, "base_link")
        self.target = self._load(target_urdf, target_mode, "target_body")
        self.grasp: int | None = None

    def _load(self, urdf: Path, mode: str, root: str) -> Body:
        path = urdf
        if mode == "planar":
            path = Path(self._tmp.name) / f"planar_{urdf.name}"
            path.write_text(planar_urdf(urdf.read_text(), root))
        flags = pb.URDF_USE_INERTIA_FROM_FILE
        uid = pb.loadURDF(str(path), useFixedBase=mode != "free", flags=flags, physicsClientId=self.client)
        c = self.client
        links = {pb.getBodyInfo(uid, physicsClientId=c)[0].decode(): -1}
        joints = {}
        for j in range(pb.getNumJoints(uid, physicsClientId=c)):
            info = pb.getJointInfo(uid, j, physicsClientId=c)
            joints[info[1].decode()] = j
            links[info[12].decode()] = j
        masses, inertias = [], []
        for link in range(-1, pb.getNumJoints(uid, physicsClientId=c)):
            pb.changeDynamics(uid, link, linearDamping=0, angularDamping=0, jointDamping=0, lateralFriction=0.3,
                              physicsClientId=c)
            info = pb.getDynamicsInfo(uid, link, physicsClientId=c)
            masses.append(info[0])
            inertias.append(info[2])
        # every joint starts free: velocity motors off (servos are switched on by the plant)
        for j in joints.values():
            pb.setJointMotorControl2(uid, j, pb.VELOCITY_CONTROL, force=0, physicsClientId=c)
        colliding = tuple(link for link in sorted(links.values()) if pb.getCollisionShapeData(uid, link, physicsClientId=c))
        base_inertial = pb.getDynamicsInfo(uid, -1, physicsClientId=c)[3:5]
        return Body(uid, mode, links, joints, np.array(masses), np.array(inertias), links[root], colliding, base_inertial)

    # --- state -------------------------------------------------------------------------------
    def set_pose(self, body: Body, position, quat, joint_positions: dict[str, float],
                 linear_velocity=(0, 0, 0), angular_velocity=(0, 0, 0)) -> None:
        """Place a body: root pose and velocity in world coordinates, joint angles by name."""
        c = self.client
        if body.mode == "planar":
            yaw = 2 * np.arctan2(quat[2], quat[3])
            pb.resetBasePositionAndOrientation(body.uid, [0, 0, position[2]], [0, 0, 0, 1], physicsClientId=c)
            for name, value, rate in zip(PLANAR_JOINTS, (position[0], position[1], yaw),
                                         (linear_velocity[0], linear_velocity[1], angular_velocity[2]), strict=True):
                pb.resetJointState(body.uid, body.joints[name], value, rate, physicsClientId=c)
        else:
            position, quat = pb.multiplyTransforms(position, quat, *body.base_inertial, physicsClientId=c)
            pb.resetBasePositionAndOrientation(body.uid, position, quat, physicsClientId=c)
            pb.resetBaseVelocity(body.uid, linear_velocity, angular_velocity, physicsClientId=c)
        if joint_positions:
            pb.resetJointStatesMultiDof(body.uid, [body.joints[name] for name in joint_positions],
                                        [[float(v)] for v in joint_positions.values()],
                                        [[0.0]] * len(joint_positions), physicsClientId=c)

    def place(self, body: Body, position, quat, joint_indices: list[int], joint_values) -> None:
        """Pose a body that is not planar for geometric queries only: velocities are left as they are."""
        c = self.client
        position, quat = pb.multiplyTransforms(position, quat, *body.base_inertial, physicsClientId=c)
        pb.resetBasePositionAndOrientation(body.uid, position, quat, physicsClientId=c)
        if joint_indices:
            pb.resetJointStatesMultiDof(body.uid, joint_indices, [[v] for v in joint_values], physicsClientId=c)

    def frame(self, body: Body, link_name: str) -> BodyState:
        """The URDF frame of a link: its pose and the velocity of its origin."""
        link = body.links[link_name]
        c = self.client
        if link == -1:
            com, orn = pb.getBasePositionAndOrientation(body.uid, physicsClientId=c)
            v, w = pb.getBaseVelocity(body.uid, physicsClientId=c)
            pos, orn = pb.multiplyTransforms(com, orn, *pb.invertTransform(*body.base_inertial), physicsClientId=c)
        else:
            st = pb.getLinkState(body.uid, link, computeLinkVelocity=1, computeForwardKinematics=1, physicsClientId=c)
            com, pos, orn, v, w = st[0], st[4], st[5], st[6], st[7]
        r = (pos[0] - com[0], pos[1] - com[1], pos[2] - com[2])
        v_origin = (v[0] + w[1] * r[2] - w[2] * r[1], v[1] + w[2] * r[0] - w[0] * r[2], v[2] + w[0] * r[1] - w[1] * r[0])
        return BodyState(np.array(pos), np.array(orn), np.array(v_origin), np.array(w))

    def poses(self, body: Body, link_names: tuple[str, ...]) -> list[float]:
        """Positions and xyzw quaternions of URDF link frames, flat, from one batched query (no velocities)."""
        c = self.client
        links = [body.links[n] for n in link_names]
        children = [k for k in links if k >= 0]
        states = iter(pb.getLinkStates(body.uid, children, computeForwardKinematics=1, physicsClientId=c)
                      if children else ())
        out: list[float] = []
        for link in links:
            if link == -1:
                com, orn = pb.getBasePositionAndOrientation(body.uid, physicsClientId=c)
                pos, orn = pb.multiplyTransforms(com, orn, *pb.invertTransform(*body.base_inertial), physicsClientId=c)
                out += [*pos, *orn]
            else:
                st = next(states)
                out += [*st[4], *st[5]]
        return out

    def momentum(self, body: Body) -> tuple[np.ndarray, np.ndarray]:
        """Linear momentum and angular momentum about the world origin of all moving links of a body."""
        c = self.client
        states = pb.getLinkStates(body.uid, body.moving_links, computeLinkVelocity=1, computeForwardKinematics=1,
                                  physicsClientId=c)
        rows = [(*st[0], *st[1], *st[6], *st[7]) for st in states]
        masses, inertias = body.masses[1:], body.inertias[1:]
        if body.mode == "free":  # a fixed or planar root's world link carries no momentum
            com, orn = pb.getBasePositionAndOrientation(body.uid, physicsClientId=c)
            v, w = pb.getBaseVelocity(body.uid, physicsClientId=c)
            rows.insert(0, (*com, *orn, *v, *w))
            masses, inertias = body.masses, body.inertias
        a = np.array(rows)
        com, quat, vel, omega = a[:, 0:3], a[:, 3:7], a[:, 7:10], a[:, 10:13]
        R = quat_rotations(quat)
        p_lin = masses[:, None] * vel
        spin = np.einsum("kij,kj->ki", R, inertias * np.einsum("kji,kj->ki", R, omega))
        orbital = _cross_rows(com, p_lin)
        return p_lin.sum(axis=0), (orbital + spin).sum(axis=0)

    def touching(self) -> bool:
        pts = pb.getContactPoints(self.robot.uid, self.target.uid, physicsClientId=self.client)
        return any(p[8] <= 0.0 for p in pts)

    def link_clearance(self, robot_link: int, target_link: int, max_distance: float) -> float:
        """Distance between one robot link's shapes and one target link's (0 if they overlap), at most
        max_distance: a twentieth of what a whole-body query costs."""
        pts = pb.getClosestPoints(self.robot.uid, self.target.uid, max_distance, linkIndexA=robot_link,
                                  linkIndexB=target_link, physicsClientId=self.client)
        return max(0.0, min((p[8] for p in pts), default=max_distance))

    def clearance(self, max_distance: float) -> float:
        """Smallest distance between robot and target (0 if they overlap), at most max_distance.

        When no robot link's bounding box reaches the target's box grown by max_distance (the approach,
        away from the target), the answer is max_distance and the exact query is skipped.
        """
        c, robot, target = self.client, self.robot.uid, self.target.uid
        boxes = [pb.getAABB(target, link, physicsClientId=c) for link in self.target.colliding_links]
        low = [min(box[0][i] for box in boxes) - max_distance for i in range(3)]
        high = [max(box[1][i] for box in boxes) + max_distance for i in range(3)]
        if not any(uid == robot for uid, _ in pb.getOverlappingObjects(low, high, physicsClientId=c) or ()):
            return max_distance
        pts = pb.getClosestPoints(robot, target, max_distance, physicsClientId=c)
        return max(0.0, min((p[8] for p in pts), default=max_distance))

    # --- capture -----------------------------------------------------------------------------
    def _com_frame(self, body: Body, link: int) -> tuple:
        if link == -1:
            return pb.getBasePositionAndOrientation(body.uid, physicsClientId=self.client)
        return pb.getLinkState(body.uid, link, computeForwardKinematics=1, physicsClientId=self.client)[:2]

    def attach(self, ee_link: str) -> None:
        """Hold the target rigidly in the hand, where it is now (constraint frames are the links' COM frames)."""
        c = self.client
        parent_link, child_link = self.robot.links[ee_link], self.target.root
        parent = self._com_frame(self.robot, parent_link)
        child = self._com_frame(self.target, child_link)
        rel_pos, rel_orn = pb.multiplyTransforms(*pb.invertTransform(*parent), *child)
        self.grasp = pb.createConstraint(self.robot.uid, parent_link, self.target.uid, child_link, pb.JOINT_FIXED,
                                         [0, 0, 0], rel_pos, [0, 0, 0], rel_orn, physicsClientId=c)
        pb.changeConstraint(self.grasp, maxForce=1e4, physicsClientId=c)

    def step(self) -> None:
        pb.stepSimulation(physicsClientId=self.client)

    def close(self) -> None:
        if pb.isConnected(self.client):
            pb.disconnect(self.client)
        self._tmp.cleanup()
