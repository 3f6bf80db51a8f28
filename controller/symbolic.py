"""Small CasADi building blocks: skew matrices, Cholesky solves, quaternions (x, y, z, w), clamps.

Written for SX so that the generated C stays branch-free and self-contained.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

EPS = 1e-12


def skew(v):
    """Cross-product matrix of a 3-vector (numpy in, numpy out; SX in, SX out)."""
    if isinstance(v, np.ndarray | list | tuple):
        x, y, z = (float(c) for c in np.asarray(v).ravel())
        return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return ca.vertcat(ca.horzcat(0, -v[2], v[1]), ca.horzcat(v[2], 0, -v[0]), ca.horzcat(-v[1], v[0], 0))


def cholesky_solve(A: ca.SX, B: ca.SX) -> ca.SX:
    """X with A X = B for symmetric positive definite A, by an unrolled Cholesky factorization."""
    n = A.shape[0]
    L = [[ca.SX(0)] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0))
            L[i][j] = ca.sqrt(s) if i == j else s / L[j][j]
    cols = []
    for c in range(B.shape[1]):
        y = []
        for i in range(n):
            y.append((B[i, c] - sum((L[i][k] * y[k] for k in range(i)), ca.SX(0))) / L[i][i])
        x = [ca.SX(0)] * n
        for i in reversed(range(n)):
            x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), ca.SX(0))) / L[i][i]
        cols.append(ca.vertcat(*x))
    return ca.horzcat(*cols)


def clamp(x, lo, hi):
    return ca.fmin(ca.fmax(x, lo), hi)


def norm(v: ca.SX) -> ca.SX:
    """Euclidean norm, with a floor so that its derivative and v/norm(v) stay finite."""
    return ca.sqrt(ca.sumsqr(v) + EPS * EPS)


def is_finite(x: ca.SX) -> ca.SX:
    """1 where x is finite, 0 for NaN and +-Inf (every comparison with NaN is false)."""
    return ca.fabs(x) <= 1e300


def quat_normalize(q: ca.SX) -> ca.SX:
    """Unit quaternion; a zero quaternion becomes the identity."""
    n = ca.norm_2(q)
    return ca.if_else(n > 1e-9, q / ca.fmax(n, 1e-9), ca.vertcat(0, 0, 0, 1))


def quat_to_matrix(q: ca.SX) -> ca.SX:
    x, y, z, w = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        ca.horzcat(2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        ca.horzcat(2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)))


def quat_from_two_vectors(a: ca.SX, b: ca.SX) -> ca.SX:
    """Shortest rotation taking unit vector a to unit vector b (undefined only when b = -a)."""
    return quat_normalize(ca.vertcat(ca.cross(a, b), 1 + ca.dot(a, b)))


def rotation_about(omega: ca.SX, dt) -> ca.SX:
    """Rotation matrix exp([omega dt]x) by Rodrigues, with the small-angle series near zero."""
    theta = norm(omega) * dt
    K = skew(omega * dt)
    small = theta < 1e-6
    a = ca.if_else(small, 1 - theta**2 / 6, ca.sin(theta) / theta)
    b = ca.if_else(small, 0.5 - theta**2 / 24, (1 - ca.cos(theta)) / (theta**2))
    return ca.SX.eye(3) + a * K + b * (K @ K)
