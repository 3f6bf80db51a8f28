"""The robot as the controller sees it: a pinocchio Model read from URDF, reduced to the arm.

The base joint is a free flyer or planar; the joints on the path from the base to the
end-effector are the arm (revolute only); every other joint (fingers, say) is locked at its
neutral position, its mass kept in the model.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin


class RobotModelError(ValueError):
    """A URDF the controller cannot use; the message names the problem."""


BASE_JOINTS = {"free-flyer": pin.JointModelFreeFlyer, "planar": pin.JointModelPlanar}
BASE_SHORTNAMES = {"JointModelFreeFlyer": "free-flyer", "JointModelPlanar": "planar"}
REVOLUTE_SHORTNAMES = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
URDF_BASE_TYPES = {"floating": "free-flyer", "planar": "planar"}


@dataclass(frozen=True)
class RobotModel:
    """Arm model (pinocchio Model with the base joint as joint 1) and the frames the planner uses."""

    name: str
    model: pin.Model
    base_type: str  # "free-flyer" or "planar"
    ee_frame: str
    camera_frame: str
    arm_joints: tuple[int, ...]  # pinocchio joint ids of the arm, base to tip
    q_lower: np.ndarray
    q_upper: np.ndarray
    qd_limit: np.ndarray

    @property
    def n(self) -> int:
        """Number of arm joints."""
        return len(self.arm_joints)

    @property
    def base_nq(self) -> int:
        return self.model.joints[1].nq

    @property
    def base_nv(self) -> int:
        return self.model.joints[1].nv

    def frame(self, name: str) -> pin.Frame:
        return self.model.frames[self.model.getFrameId(name)]

    def camera_in_ee(self) -> pin.SE3:
        """Placement of the camera frame in the ee frame, from the URDF."""
        data = self.model.createData()
        pin.framesForwardKinematics(self.model, data, pin.neutral(self.model))
        ee = data.oMf[self.model.getFrameId(self.ee_frame)]
        cam = data.oMf[self.model.getFrameId(self.camera_frame)]
        return ee.actInv(cam)

    def full_configuration(self, base_q: np.ndarray, q_arm: np.ndarray) -> np.ndarray:
        """pinocchio configuration vector from a base configuration and arm angles."""
        q = pin.neutral(self.model)
        q[: self.base_nq] = base_q
        for k, jid in enumerate(self.arm_joints):
            q[self.model.joints[jid].idx_q] = q_arm[k]
        return q


def _urdf_root_joint(root: ET.Element) -> tuple[str, str] | None:
    """(joint name, URDF type) of the joint from a link named 'world', if the URDF has one."""
    for joint in root.findall("joint"):
        parent = joint.find("parent")
        if parent is not None and parent.get("link") == "world":
            return joint.get("name", "?"), joint.get("type", "?")
    return None


def load_robot(urdf: str | Path, ee_frame: str, camera_frame: str, base_type: str | None = None,
               name: str | None = None) -> RobotModel:
    """Read a URDF into a RobotModel, with clear errors for what the controller cannot handle.

    The base joint comes from the URDF when its root link is 'world' (joint type floating or
    planar), otherwise from base_type ("free-flyer" or "planar").
    """
    urdf = Path(urdf)
    try:
        xml_root = ET.parse(urdf).getroot()
    except (OSError, ET.ParseError) as exc:
        raise RobotModelError(f"{urdf}: the URDF does not parse: {exc}") from exc
    if xml_root.tag != "robot":
        raise RobotModelError(f"{urdf}: the root element is <{xml_root.tag}>, not <robot>")
    declared = _urdf_root_joint(xml_root)
    try:
        if declared is not None:
            joint_name, urdf_type = declared
            if urdf_type not in URDF_BASE_TYPES:
                raise RobotModelError(
                    f"{urdf}: base joint '{joint_name}' is of type '{urdf_type}'; the base must be a "
                    "free-flyer ('floating') or 'planar' joint")
            model = pin.buildModelFromUrdf(str(urdf))
        else:
            if base_type not in BASE_JOINTS:
                raise RobotModelError(
                    f"{urdf}: base joint type {base_type!r} is neither 'free-flyer' nor 'planar'")
            model = pin.buildModelFromUrdf(str(urdf), BASE_JOINTS[base_type]())
    except RobotModelError:
        raise
    except Exception as exc:  # pinocchio raises plain RuntimeError/ValueError on bad URDFs
        raise RobotModelError(f"{urdf}: pinocchio could not build a model: {exc}") from exc
    if model.njoints < 2 or model.joints[1].shortname() not in BASE_SHORTNAMES:
        kind = model.joints[1].shortname() if model.njoints > 1 else "none"
        raise RobotModelError(f"{urdf}: base joint is {kind}; need a free-flyer or planar base")
    base = BASE_SHORTNAMES[model.joints[1].shortname()]
    for frame in (ee_frame, camera_frame):
        if not model.existFrame(frame):
            raise RobotModelError(f"{urdf}: frame '{frame}' not found (links: "
                                  f"{', '.join(f.name for f in model.frames if f.type == pin.BODY)})")

    def ancestors(frame: str) -> list[int]:
        chain, jid = [], model.frames[model.getFrameId(frame)].parentJoint
        while jid > 1:
            chain.append(jid)
            jid = model.parents[jid]
        return chain[::-1]

    arm = ancestors(ee_frame)
    if not arm:
        raise RobotModelError(f"{urdf}: EE frame '{ee_frame}' is on the base itself: it must be beyond at least one "
                              "arm joint (--ee-frame)")
    if any(j not in arm for j in ancestors(camera_frame)):
        raise RobotModelError(f"{urdf}: camera frame '{camera_frame}' must be rigidly attached to the arm "
                              f"up to '{ee_frame}'")
    urdf_types = {j.get("name"): j.get("type", "?") for j in xml_root.findall("joint")}
    for jid in arm:
        name = model.names[jid]
        if model.joints[jid].shortname() not in REVOLUTE_SHORTNAMES or urdf_types.get(name) == "continuous":
            raise RobotModelError(f"{urdf}: joint '{name}' is {urdf_types.get(name, 'of an unknown type')}; the "
                                  "controller handles revolute arm joints (with limits) only")
        velocity = model.velocityLimit[model.joints[jid].idx_v]
        if not velocity > 0:
            raise RobotModelError(f"{urdf}: joint '{name}' has velocity limit {velocity:g}: give it "
                                  "<limit velocity=...> above 0 (the planner's rate limit)")
    locked = [j for j in range(2, model.njoints) if j not in arm]
    if locked:
        model = pin.buildReducedModel(model, locked, pin.neutral(model))
        arm = [model.getJointId(name) for name in (model.names[j] for j in range(2, model.njoints))]
    idx = [model.joints[j].idx_q for j in arm]
    return RobotModel(
        name=name or model.name, model=model, base_type=base, ee_frame=ee_frame, camera_frame=camera_frame,
        arm_joints=tuple(arm), q_lower=np.array(model.lowerPositionLimit[idx]),
        q_upper=np.array(model.upperPositionLimit[idx]),
        qd_limit=np.array(model.velocityLimit[[model.joints[j].idx_v for j in arm]]))
