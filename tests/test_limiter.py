"""Joint limiter: every cell of Table 1, the strict policy's bounds, the direction policy's direction."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from controller.limiter import apply_limiter, table1_acceleration

AMAX, VMAX = 1.0, 0.5


def _table1(a0, v0):
    return float(table1_acceleration(ca.DM(a0), ca.DM(v0), AMAX, VMAX))


@pytest.mark.parametrize(
    ("a0", "v0", "expected", "cell"),
    [
        (0.5, 0.3, 0.5, "accel within, rate within, +: ideal"),
        (-0.5, 0.3, -0.5, "accel within, rate within, -: ideal"),
        (0.5, 0.7, 0.0, "accel within, rate over, speeding up: 0"),
        (-0.5, -0.7, 0.0, "accel within, rate over (negative), speeding up: 0"),
        (-0.5, 0.7, -0.5, "accel within, rate over, slowing down: ideal"),
        (2.0, 0.3, AMAX, "accel over +, rate within: +max"),
        (-2.0, 0.3, -AMAX, "accel over -, rate within: -max"),
        (2.0, 0.7, 0.0, "accel over, rate over, speeding up: 0"),
        (-2.0, 0.7, -AMAX, "accel over, rate over, slowing down: decelerate at the limit"),
        (2.0, -0.7, AMAX, "accel over, rate over negative, slowing down: decelerate at the limit"),
    ],
)
def test_table1_cells(a0, v0, expected, cell):
    assert _table1(a0, v0) == pytest.approx(expected), cell


def _limiter_function(policy, n):
    v0, v, q = ca.SX.sym("v0", n), ca.SX.sym("v", n), ca.SX.sym("q", n)
    h = 0.01
    vn, a = apply_limiter(policy, v0, v, h, q, -3 * np.ones(n), 3 * np.ones(n), VMAX * np.ones(n), AMAX * np.ones(n))
    return ca.Function("lim", [v0, v, q], [vn, a]), h


def test_strict_never_exceeds_either_limit():
    f, h = _limiter_function(1, 4)
    rng = np.random.default_rng(0)
    v = np.zeros(4)
    for _ in range(3000):
        v0 = rng.normal(scale=1.5, size=4) if rng.random() < 0.3 else v + rng.normal(scale=0.05, size=4)
        vn, a = (np.array(x).ravel() for x in f(v0, v, np.zeros(4)))
        assert np.all(np.abs(vn) <= VMAX + 1e-12)
        assert np.all(np.abs(a) <= AMAX + 1e-12)
        assert np.allclose(vn, v + a * h)
        v = vn


def test_table1_may_overshoot_rate_by_one_step_only():
    f, h = _limiter_function(0, 3)
    rng = np.random.default_rng(4)
    v = np.zeros(3)
    for _ in range(3000):
        v0 = rng.normal(scale=1.5, size=3)
        vn, a = (np.array(x).ravel() for x in f(v0, v, np.zeros(3)))
        assert np.all(np.abs(a) <= AMAX + 1e-12)
        assert np.all(np.abs(vn) <= VMAX + AMAX * h + 1e-12)
        v = vn


def test_direction_policy_keeps_direction():
    n = 6
    f, h = _limiter_function(2, n)
    rng = np.random.default_rng(9)
    J = rng.normal(size=(6, n))
    v = np.zeros(n)
    kept = 0
    for _ in range(500):
        v0 = v + rng.normal(scale=0.3, size=n) * (rng.random() < 0.5) + rng.normal(scale=0.002, size=n)
        vn, _ = (np.array(x).ravel() for x in f(v0, v, np.zeros(n)))
        assert np.all(np.abs(vn) <= VMAX + 1e-12)
        if np.linalg.norm(vn) > 1e-9 and np.all(np.abs(vn - v) <= AMAX * h + 1e-12):
            twist, ideal = J @ vn, J @ v0
            cosine = twist @ ideal / (np.linalg.norm(twist) * np.linalg.norm(ideal))
            if np.allclose(vn, (vn @ v0) / (v0 @ v0) * v0, atol=1e-12):
                assert cosine == pytest.approx(1.0, abs=1e-9)
                kept += 1
        v = vn
    assert kept > 200  # most points are feasible and keep the EE direction


def test_direction_policy_scales_all_joints_together():
    f, _ = _limiter_function(2, 3)
    v0 = np.array([0.1, 2.0, -0.4])  # joint 2 is four times over its limit
    v = v0 * 0.25  # already moving that way, at the limit
    vn, _ = (np.array(x).ravel() for x in f(v0, v, np.zeros(3)))
    assert np.allclose(vn, v0 * 0.25)  # a per-joint clamp would give [0.1, 0.5, -0.4]


def test_position_limits_brake_in_time():
    """Every policy slows a joint so it stops at its position limit, to within amax h^2 (the last braking
    step is a fraction of amax h)."""
    for policy in (0, 1, 2):
        slack = AMAX * 0.01**2
        f, h = _limiter_function(policy, 1)
        q, v = 2.7, 0.5
        for _ in range(400):
            vn, _ = (np.array(x).ravel() for x in f([0.5], [v], [q]))
            v = float(vn[0])
            q += v * h
        assert q <= 3.0 + slack, policy
        assert q > 2.99, policy  # and it does get there
