"""Small rotation and vector helpers shared by the plants and sensors (pinocchio does the work)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (numpy's cross costs tens of microseconds in a hot loop)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of an xyzw quaternion."""
    return pin.Quaternion(np.asarray(q, dtype=float)).normalized().toRotationMatrix()


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """xyzw quaternion (w >= 0) of a rotation matrix."""
    q = pin.Quaternion(np.asarray(R, dtype=float)).normalized().coeffs().copy()
    return q if q[3] >= 0 else -q


def rpy_to_quat(rpy) -> np.ndarray:
    return matrix_to_quat(pin.rpy.rpyToMatrix(*[float(a) for a in rpy]))
