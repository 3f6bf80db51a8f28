"""Small rotation and vector helpers shared by the plants and sensors (pinocchio does the work)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (numpy's cross costs tens of microseconds in a hot loop)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of an xyzw quaternion (normalised first); scalar arithmetic, for the hot loop."""
    x, y, z, w = (float(c) for c in q)
    s = 2.0 / (x * x + y * y + z * z + w * w)
    return np.array([[1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
                     [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
                     [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)]])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """xyzw quaternion (w >= 0) of a rotation matrix."""
    q = pin.Quaternion(np.asarray(R, dtype=float)).normalized().coeffs().copy()
    return q if q[3] >= 0 else -q


def rpy_to_quat(rpy) -> np.ndarray:
    return matrix_to_quat(pin.rpy.rpyToMatrix(*[float(a) for a in rpy]))
