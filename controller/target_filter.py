"""The target-state filter: the capture interface's pose and twist relative to the EE, estimated from
the hand-eye samples.

A constant-velocity filter with the steady-state gains of a Kalman filter (alpha-beta form, beta =
alpha^2 / (2 - alpha), critically damped), in inertial axes (the base attitude from the gyros times
the arm's kinematics): the relative position r = p_T - p_E moves with the target's velocity minus
the EE's (known from the joint rates through the generalized Jacobian), so between samples and
through dropouts the filter predicts; each sample is compared with the prediction at the time it
was taken (vision_latency earlier), so the estimate is of now, not of the exposure. A measured
twist (twist_valid) is blended in with weight filter_twist_weight, not taken as is. Attitude the same
way on SO(3): the innovation is a rotation vector, the state a rotation matrix re-orthonormalised
every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from controller.planner import rotation_log
from controller.symbolic import norm, rotation_about


@dataclass(frozen=True)
class TargetEstimate:
    """Filter output at time t, in inertial axes (the caller rotates into EE coordinates)."""

    rel_pos: ca.SX  # p_T - p_E
    velocity: ca.SX  # inertial velocity of the interface origin
    rotation: ca.SX  # R_IT, 3 x 3
    omega: ca.SX  # target angular velocity


STATE_FIELDS = [("filter_ready", 1), ("t_filter", 1), ("rel_pos", 3), ("target_vel", 3), ("target_rot", 9),
                ("target_omega", 3)]


def orthonormalize(R: ca.SX) -> ca.SX:
    """The nearest-by-Gram-Schmidt rotation matrix (keeps a propagated attitude a rotation)."""
    c0 = R[:, 0] / norm(R[:, 0])
    c1 = R[:, 1] - ca.dot(c0, R[:, 1]) * c0
    c1 = c1 / norm(c1)
    return ca.horzcat(c0, c1, ca.cross(c0, c1))


def target_filter(x: dict, t, sample: ca.SX, z_pos: ca.SX, z_rot: ca.SX, twist_valid: ca.SX, z_vel: ca.SX,
                  z_omega: ca.SX, v_ee: ca.SX, t_last_sample, p: dict) -> tuple[TargetEstimate, dict]:
    """One step of the filter.

    x: the filter's state fields; sample: 1 when a new valid hand-eye sample arrived at this step;
    z_pos, z_rot: its relative position and attitude, inertial axes; z_vel, z_omega: the measured
    interface velocity and angular velocity, inertial (used when twist_valid); v_ee: the EE's inertial
    velocity now; t_last_sample: the time of the previous valid sample. Returns the estimate at t and
    the next state fields.
    """
    ready = x["filter_ready"] > 0.5
    dt = t - x["t_filter"]
    v_t, w_t = x["target_vel"], x["target_omega"]
    R0 = ca.reshape(x["target_rot"], 3, 3)
    # predict to now
    r = x["rel_pos"] + (v_t - v_ee) * dt
    R = rotation_about(w_t, dt) @ R0
    # update with a sample, compared with the prediction at its exposure time
    lat = p["vision_latency"]
    alpha = p["filter_alpha"]
    beta = alpha**2 / (2 - alpha)
    interval = ca.fmax(t - t_last_sample, 1e-3)
    e_pos = z_pos - (r - (v_t - v_ee) * lat)
    e_rot = rotation_log(z_rot @ (rotation_about(w_t, -lat) @ R).T)
    r_upd = r + alpha * e_pos
    v_upd = v_t + beta / interval * e_pos
    R_upd = rotation_about(e_rot, alpha) @ R
    w_upd = w_t + beta / interval * e_rot
    gamma = ca.if_else(twist_valid, p["filter_twist_weight"], 0)
    v_upd = v_upd + gamma * (z_vel - v_upd)
    w_upd = w_upd + gamma * (z_omega - w_upd)
    # the first sample initialises (its twist if measured, else at rest); later ones update
    start = ca.logic_and(sample, ca.logic_not(ready))
    r_new = ca.if_else(start, z_pos, ca.if_else(sample, r_upd, r))
    v_new = ca.if_else(start, ca.if_else(twist_valid, z_vel, 0), ca.if_else(sample, v_upd, v_t))
    R_new = orthonormalize(ca.if_else(start, z_rot, ca.if_else(sample, R_upd, R)))
    w_new = ca.if_else(start, ca.if_else(twist_valid, z_omega, 0), ca.if_else(sample, w_upd, w_t))
    estimate = TargetEstimate(r_new, v_new, R_new, w_new)
    state = {"filter_ready": ca.logic_or(ready, sample), "t_filter": t, "rel_pos": r_new, "target_vel": v_new,
             "target_rot": ca.reshape(R_new, 9, 1), "target_omega": w_new}
    return estimate, state
