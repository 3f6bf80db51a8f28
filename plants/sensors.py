"""Sensor models: joint encoders, base gyros, the hand-eye camera and the coarse global camera.

Each sensor samples ground truth at its own rate; cameras deliver a sample `latency_s` after taking
it and bump their sequence counter on delivery, which is how the FMU recognises a new sample. The
hand-eye camera sees the capture interface only inside its field of view and range, facing it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from plants.config import PlantConfig
from plants.geometry import cross, matrix_to_quat
from plants.readings import CameraCounters, Readings

if TYPE_CHECKING:
    from plants.base import Truth
    from plants.description import RobotDescription


GRASP_CLOSED_FRACTION = 0.3  # the gripper reports a grasp once its fingers are this far closed on a held handle


@dataclass
class _Sample:
    deliver_at: float
    values: dict


class _Periodic:
    """Sample times k / rate; due(t) is true once per period."""

    def __init__(self, rate_hz: float):
        self.period = 1.0 / rate_hz
        self.next = 0.0

    def due(self, t: float) -> bool:
        if t + 1e-9 < self.next:
            return False
        self.next += self.period * max(1, int((t + 1e-9 - self.next) / self.period) + 1)
        return True


class SensorSuite:
    """All sensors of one plant, with their own random stream (the scenario's seed)."""

    def __init__(self, config: PlantConfig, robot: RobotDescription, rng: np.random.Generator):
        self.config, self.rng = config, rng
        self.eye, self.glob = config.hand_eye, config.global_camera
        self.half_fov = np.radians(self.eye.fov_deg if self.eye.fov_deg is not None else robot.fov_deg) / 2
        self._enc, self._gyro = _Periodic(config.encoders.rate_hz), _Periodic(config.gyro.rate_hz)
        self._eye_clock, self._glob_clock = _Periodic(self.eye.rate_hz), _Periodic(self.glob.rate_hz)
        self._eye_queue: deque[_Sample] = deque()
        self._glob_queue: deque[_Sample] = deque()
        self.counters = CameraCounters()
        self._global_sigmas = np.repeat([self.glob.position_noise_m, self.glob.angle_noise_rad], 3)
        self._eye_sigmas = np.repeat([self.eye.position_noise_m, self.eye.angle_noise_rad, self.eye.velocity_noise_m_s,
                                      self.eye.omega_noise_rad_s], 3)
        self.out: Readings | None = None

    def read(self, truth: Truth) -> Readings:
        t = truth.time
        if self.out is None:
            self.out = Readings(q=truth.q.copy(), qd=truth.qd.copy())
        out = self.out
        if self._enc.due(t):  # truth arrays are fresh at every plant step: no copies needed
            enc = self.config.encoders
            out.q = np.round(truth.q / enc.resolution_rad) * enc.resolution_rad if enc.resolution_rad > 0 else truth.q
            out.qd = truth.qd + self.rng.normal(0, enc.rate_noise_rad_s, truth.qd.shape) if enc.rate_noise_rad_s > 0 else truth.qd
        if self._gyro.due(t):
            base = truth.base
            out.base_quat = base.quat
            out.base_omega = base.rotation.T @ base.angular_velocity
            if self.config.gyro.rate_noise_rad_s > 0:
                out.base_omega = out.base_omega + self.rng.normal(0, self.config.gyro.rate_noise_rad_s, 3)
        if self._eye_clock.due(t):
            self._take_hand_eye_frame(truth)
        if self._glob_clock.due(t):
            self._take_global_frame(truth)
        out.grasp_confirmed = truth.captured and truth.gripper_closed >= GRASP_CLOSED_FRACTION
        while self._eye_queue and self._eye_queue[0].deliver_at <= t + 1e-9:
            values = self._eye_queue.popleft().values
            if self._fault("stale_samples", t):
                self.counters.frames_stale += 1
                continue
            for key, value in values.items():
                setattr(out, key, value)
            out.vision_seq += 1
            self.counters.frames_delivered += 1
        self.counters.frames_in_flight = len(self._eye_queue)
        while self._glob_queue and self._glob_queue[0].deliver_at <= t + 1e-9:
            for key, value in self._glob_queue.popleft().values.items():
                setattr(out, key, value)
            out.global_seq += 1
        return out

    def _fault(self, kind: str, t: float) -> bool:
        return any(f.kind == kind and f.active(t) for f in self.config.faults)

    def marker_visible(self, truth: Truth) -> bool:
        """The capture interface is in the hand-eye camera's field of view and range, facing it."""
        cam, iface = truth.camera, truth.interface
        return self._visible(cam.rotation.T @ (iface.position - cam.position), cam.position, iface)

    def _visible(self, rel: np.ndarray, camera_position: np.ndarray, iface) -> bool:
        x, y, z = rel
        distance = math.sqrt(x * x + y * y + z * z)
        in_cone = z > 0 and math.atan2(math.hypot(x, y), z) < self.half_fov
        facing = float(iface.rotation[:, 0] @ (camera_position - iface.position)) > 0
        return in_cone and facing and self.eye.min_range_m <= distance <= self.eye.max_range_m

    def _take_hand_eye_frame(self, truth: Truth) -> None:
        t, eye, rng = truth.time, self.eye, self.rng
        self.counters.frames_taken += 1
        if self._fault("camera_dropout", t) or (eye.dropout > 0 and rng.random() < eye.dropout):
            self.counters.frames_dropped += 1
            return
        cam, iface = truth.camera, truth.interface
        Rc_T = cam.rotation.T
        offset = iface.position - cam.position
        rel = Rc_T @ offset
        visible = self._visible(rel, cam.position, iface) and not self._fault("marker_out_of_view", t)
        values = {"marker_in_view": visible, "vision_valid": visible}
        if visible:
            noise = rng.standard_normal(12) * self._eye_sigmas
            rel_v = Rc_T @ (iface.linear_velocity - cam.linear_velocity - cross(cam.angular_velocity, offset))
            rel_w = Rc_T @ (iface.angular_velocity - cam.angular_velocity)
            values.update(
                marker_pos_cam=rel + noise[:3],
                marker_quat_cam=matrix_to_quat(pin.exp3(noise[3:6]) @ Rc_T @ iface.rotation),
                marker_vel_cam=rel_v + noise[6:9], marker_omega_cam=rel_w + noise[9:],
                twist_valid=eye.measures_twist,
            )
        else:
            self.counters.frames_marker_unseen += 1
            values["twist_valid"] = False
        if self._fault("non_finite", t):
            self.counters.frames_non_finite += 1
            values.update(marker_pos_cam=np.full(3, np.nan), vision_valid=True)
        self._eye_queue.append(_Sample(t + eye.latency_s, values))

    def _take_global_frame(self, truth: Truth) -> None:
        t, glob, rng = truth.time, self.glob, self.rng
        if glob.dropout > 0 and rng.random() < glob.dropout:
            return
        Rb_T = truth.base.rotation.T
        noise = rng.standard_normal(6) * self._global_sigmas
        values = {
            "global_pos_base": Rb_T @ (truth.interface.position - truth.base.position) + noise[:3],
            "global_quat_base": matrix_to_quat(pin.exp3(noise[3:]) @ Rb_T @ truth.interface.rotation),
            "global_valid": True,
        }
        self._glob_queue.append(_Sample(t + glob.latency_s, values))
