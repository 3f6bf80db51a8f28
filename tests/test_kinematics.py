"""Symbolic kinematics, EE Jacobian, momentum matrices and J* against pinocchio's numeric algorithms."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from controller.kinematics import arm_kinematics, ee_jacobians, momentum_matrices

ROBOTS = ("rig", "space")


def _pinocchio_reference(robot, q_arm):
    """M, the local EE Jacobian and the EE pose in the base frame, at a random base pose."""
    model, data = robot.model, robot.model.createData()
    base_q = pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))[: robot.base_nq]
    qf = robot.full_configuration(base_q, q_arm)
    pin.computeJointJacobians(model, data, qf)
    pin.framesForwardKinematics(model, data, qf)
    M = pin.crba(model, data, qf)
    M = np.triu(M) + np.triu(M, 1).T
    fid = model.getFrameId(robot.ee_frame)
    J_local = pin.getFrameJacobian(model, data, fid, pin.LOCAL)  # [v; w]
    base_placement = data.oMi[1]
    return M, J_local, base_placement.actInv(data.oMf[fid])


def _swap(J):  # pinocchio [v; w] -> paper [w; v]
    return np.vstack([J[3:], J[:3]])


@pytest.mark.parametrize("name", ROBOTS)
def test_kinematics_and_jacobians_match_pinocchio(robots, name):
    robot = robots[name]
    q = ca.SX.sym("q", robot.n)
    jac = ee_jacobians(robot, q)
    kin = arm_kinematics(robot, q)
    mom = momentum_matrices(kin)
    f = ca.Function("f", [q], [jac.J_m, jac.J_star, jac.ee.R, jac.ee.p, mom.H_b, mom.H_bm])
    rng = np.random.default_rng(7)
    nb = robot.base_nv
    for _ in range(25):
        q_arm = rng.uniform(robot.q_lower, robot.q_upper)
        J_m, J_star, R, p, H_b, H_bm = (np.array(x) for x in f(q_arm))
        M, J_local, ee_in_base = _pinocchio_reference(robot, q_arm)
        assert np.allclose(R, ee_in_base.rotation, atol=1e-9)
        assert np.allclose(p.ravel(), ee_in_base.translation, atol=1e-9)
        assert np.allclose(J_m, _swap(J_local[:, nb:]), atol=1e-9)
        S = np.eye(6) if robot.base_type == "free-flyer" else np.eye(6)[:, [0, 1, 5]]
        assert np.allclose(S.T @ H_b @ S, M[:nb, :nb], atol=1e-9)
        assert np.allclose(S.T @ H_bm, M[:nb, nb:], atol=1e-9)
        J_star_ref = J_local[:, nb:] - J_local[:, :nb] @ np.linalg.solve(M[:nb, :nb], M[:nb, nb:])
        assert np.allclose(J_star, _swap(J_star_ref), atol=1e-9)


@pytest.mark.parametrize("name", ROBOTS)
def test_generalized_jacobian_conserves_momentum(robots, name):
    """Arm rates through J* move the base so that the total momentum stays zero."""
    robot = robots[name]
    model, data = robot.model, robot.model.createData()
    rng = np.random.default_rng(3)
    q_arm = rng.uniform(robot.q_lower, robot.q_upper)
    qd_arm = rng.normal(size=robot.n)
    qf = robot.full_configuration(pin.neutral(model)[: robot.base_nq], q_arm)
    M = pin.crba(model, data, qf)
    M = np.triu(M) + np.triu(M, 1).T
    nb = robot.base_nv
    base_rate = -np.linalg.solve(M[:nb, :nb], M[:nb, nb:] @ qd_arm)
    v = np.concatenate([base_rate, qd_arm])
    momentum = (M @ v)[:nb]
    assert np.allclose(momentum, 0, atol=1e-9)
    assert np.linalg.norm(base_rate) > 1e-3  # the base reacts to the arm
