"""The one plant interface: reset from a PlantConfig, take joint-rate and gripper commands, advance,
report sensor readings and ground truth. The master drives every plant through this class only.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from plants.config import PlantConfig
from plants.description import RobotDescription, describe
from plants.geometry import cross, quat_to_matrix
from plants.readings import Readings
from plants.sensors import SensorSuite


@dataclass
class BodyState:
    """Pose and velocity of a frame: position and xyzw quaternion, linear velocity of the frame
    origin and angular velocity, all in world coordinates."""

    position: np.ndarray
    quat: np.ndarray
    linear_velocity: np.ndarray
    angular_velocity: np.ndarray

    @cached_property
    def rotation(self) -> np.ndarray:
        return quat_to_matrix(self.quat)

    def point_velocity(self, point: np.ndarray) -> np.ndarray:
        return self.linear_velocity + cross(self.angular_velocity, point - self.position)


CLEARANCE_CAP_M = 0.1  # clearance queries look this far; anything farther reads as this


class Truth:
    """Ground truth at the plant's current time. Frame states are computed on first use: a step
    usually needs only a few of them, and each costs a physics-engine query."""

    def __init__(self, time: float, q: np.ndarray, qd: np.ndarray, captured: bool, gripper_closed: float,
                 frame: Callable[[str], BodyState]):
        self.time, self.q, self.qd = time, q, qd
        self.captured = captured
        self.gripper_closed = gripper_closed  # 0 open ... 1 closed
        self._frame = frame

    @cached_property
    def base(self) -> BodyState:
        return self._frame("base")

    @cached_property
    def ee(self) -> BodyState:
        return self._frame("ee")

    @cached_property
    def camera(self) -> BodyState:
        return self._frame("camera")

    @cached_property
    def interface(self) -> BodyState:
        """The target's capture interface frame."""
        return self._frame("interface")

    @cached_property
    def target(self) -> BodyState:
        """The target body frame (at its centre of mass)."""
        return self._frame("target")

    def capture_point(self, offset: float) -> np.ndarray:
        return self.ee.position + offset * self.ee.rotation[:, 0]


class Plant(ABC):
    """A robot and its target, with sensors. Subclasses implement the physics."""

    name: str = "plant"

    def __init__(self) -> None:
        self.config: PlantConfig | None = None
        self.robot: RobotDescription | None = None
        self.sensors: SensorSuite | None = None
        self.time = 0.0
        self.captured = False
        self.contact_count = 0  # physics steps with robot-target contact before capture

    def reset(self, config: PlantConfig) -> None:
        """Start over from a configuration (also the first start)."""
        self.config = config
        self.robot = describe(config.robot)
        self.sensors = SensorSuite(config, self.robot, np.random.default_rng(config.seed))
        self.time = 0.0
        self.captured = False
        self.contact_count = 0
        self._reset_physics()

    @abstractmethod
    def _reset_physics(self) -> None: ...

    @abstractmethod
    def command(self, qd_cmd: np.ndarray, close_gripper: bool) -> None:
        """Joint-rate set points for the arm servos and the gripper command, held until the next call."""

    @abstractmethod
    def advance(self, dt: float) -> None:
        """Advance the physics by dt (in the plant's own substeps)."""

    @abstractmethod
    def truth(self) -> Truth: ...

    @abstractmethod
    def momentum(self) -> tuple[np.ndarray, np.ndarray]:
        """Total linear momentum and angular momentum about the world origin of robot and target.

        A planar plant conserves only the in-plane components (x, y linear, z angular): the table
        takes the rest."""

    @abstractmethod
    def clearance(self) -> float:
        """Smallest robot-target distance now (m): 0 when touching, capped at CLEARANCE_CAP_M."""

    def poses(self) -> list[float]:
        """Position and xyzw quaternion of the ee, interface, target and base frames, flat (for records)."""
        truth = self.truth()
        out: list[float] = []
        for name in ("ee", "interface", "target", "base"):
            f = getattr(truth, name)
            out += [*f.position, *f.quat]
        return out

    def readings(self) -> Readings:
        """What the sensors deliver at the current time."""
        return self.sensors.read(self.truth())

    @abstractmethod
    def close(self) -> None:
        """Release resources (physics clients)."""

    def can_latch(self, truth: Truth) -> bool:
        """A closing gripper may catch the handle now: not once its fingers have closed on nothing, nor
        during a grasp_miss fault."""
        missing = any(f.kind == "grasp_miss" and f.active(self.time) for f in self.config.faults)
        return truth.gripper_closed < 0.99 and not missing

    def capture_gap(self, truth: Truth) -> float:
        """Distance of the handle from the capture point (m)."""
        gap = truth.interface.position - truth.capture_point(self.robot.capture_offset)
        return float(np.linalg.norm(gap))

    def in_capture_zone(self, truth: Truth) -> bool:
        """The handle is inside the capture zone (a sphere around the capture point)."""
        return self.capture_gap(truth) < self.robot.capture_radius
