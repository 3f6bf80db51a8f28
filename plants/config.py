"""What a plant is reset from: the robot, initial poses and motions, sensor models and sensor faults.

The master builds a PlantConfig from a scenario file; plants and sensors read nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class HandEyeCameraModel:
    rate_hz: float = 10.0
    latency_s: float = 0.02
    position_noise_m: float = 0.0005  # per axis, 1 sigma
    angle_noise_rad: float = 0.002  # per axis, 1 sigma
    velocity_noise_m_s: float = 0.0005
    omega_noise_rad_s: float = 0.002
    dropout: float = 0.0  # probability that a frame is lost
    fov_deg: float | None = None  # None: the robot table's value
    min_range_m: float = 0.02
    max_range_m: float = 2.0
    measures_twist: bool = False  # the camera also estimates the marker's velocity (paper 2.2)


@dataclass(frozen=True)
class GlobalCameraModel:
    rate_hz: float = 5.0
    latency_s: float = 0.05
    position_noise_m: float = 0.01
    angle_noise_rad: float = 0.02
    dropout: float = 0.0


@dataclass(frozen=True)
class EncoderModel:
    rate_hz: float = 200.0
    resolution_rad: float = 0.0  # quantisation step, 0 = ideal
    rate_noise_rad_s: float = 0.0


@dataclass(frozen=True)
class GyroModel:
    rate_hz: float = 200.0
    rate_noise_rad_s: float = 0.0


SENSOR_FAULT_KINDS = ("camera_dropout", "marker_out_of_view", "stale_samples", "non_finite", "grasp_miss")


@dataclass(frozen=True)
class SensorFault:
    """A window of time in which the hand-eye camera misbehaves.

    camera_dropout: no frames arrive; marker_out_of_view: frames arrive with the marker not detected;
    stale_samples: the driver repeats its last frame (same sequence number); non_finite: frames carry NaN;
    grasp_miss: the fingers close but the handle slips out of them (no capture, no grasp confirmation).
    """

    kind: str
    start_s: float
    end_s: float

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s


@dataclass(frozen=True)
class PlantConfig:
    robot: str = "rig"  # an entry of plants/models/robots.toml
    base_fixed: bool = False
    initial_q: tuple[float, ...] | None = None  # None: the robot table's value
    base_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    target_position: tuple[float, float, float] = (1.3, 0.0, 0.0)
    target_rpy: tuple[float, float, float] = (0.0, 0.0, 3.141592653589793)
    target_linear_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    target_angular_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hand_eye: HandEyeCameraModel = field(default_factory=HandEyeCameraModel)
    global_camera: GlobalCameraModel = field(default_factory=GlobalCameraModel)
    encoders: EncoderModel = field(default_factory=EncoderModel)
    gyro: GyroModel = field(default_factory=GyroModel)
    faults: tuple[SensorFault, ...] = ()
    physics_step_s: float = 0.0025
    seed: int = 0
