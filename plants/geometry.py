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


# R = I + 2 * (sum of quaternion products): row m of _PRODUCTS_TO_R maps the 16 products q_i q_j
# (i, j over x, y, z, w) to the 9 entries of R - I
_PRODUCTS_TO_R = np.zeros((16, 9))
for (i, j), entries in {(0, 0): ((4, -2), (8, -2)), (1, 1): ((0, -2), (8, -2)), (2, 2): ((0, -2), (4, -2)),
                        (0, 1): ((1, 2), (3, 2)), (0, 2): ((2, 2), (6, 2)), (1, 2): ((5, 2), (7, 2)),
                        (2, 3): ((1, -2), (3, 2)), (1, 3): ((2, 2), (6, -2)), (0, 3): ((5, -2), (7, 2))}.items():
    for entry, coefficient in entries:
        _PRODUCTS_TO_R[4 * i + j, entry] = coefficient


def quat_rotations(quat: np.ndarray) -> np.ndarray:
    """k x 3 x 3 rotation matrices of k x 4 unit xyzw quaternions, in three array operations."""
    products = (quat[:, :, None] * quat[:, None, :]).reshape(len(quat), 16)
    return (products @ _PRODUCTS_TO_R + np.eye(3).ravel()).reshape(-1, 3, 3)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """xyzw quaternion (w >= 0) of a rotation matrix."""
    q = pin.Quaternion(np.asarray(R, dtype=float)).normalized().coeffs().copy()
    return q if q[3] >= 0 else -q


def rpy_to_quat(rpy) -> np.ndarray:
    return matrix_to_quat(pin.rpy.rpyToMatrix(*[float(a) for a in rpy]))
