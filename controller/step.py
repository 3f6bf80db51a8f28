"""The controller as one pure CasADi function: (state, inputs, parameters, t, h) -> (state', outputs).

Macro layer (at each new camera sample): target EE twist xi_T from the phase and mode; EE layer
(every step): twist interpolated inside the vision period, mapped to joint rates through the
generalized Jacobian by damped least squares; joint layer: the limiter. Branches are if_else, so
the generated C has no control flow that depends on data.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from functools import reduce

import casadi as ca
import numpy as np

from controller import planner as pl
from controller.kinematics import ee_jacobians
from controller.limiter import apply_limiter, brake
from controller.robot_model import RobotModel
from controller.symbolic import cholesky_solve, clamp, is_finite, norm, quat_normalize, quat_to_matrix, rotation_about
from controller.target_filter import STATE_FIELDS as FILTER_STATE
from controller.target_filter import target_filter
from controller.variables import (
    PLAUSIBILITY,
    QUATERNION_INPUTS,
    AbortReason,
    Fault,
    Mode,
    Phase,
    PlannerDefaults,
    Variable,
    by_causality,
    variable_table,
)

# the reach gate flies the rest of an entry ahead in this many steps, and estimates the smallest
# singular value where it ends by this many inverse iterations (_reach_left)
REACH_STEPS, REACH_SIGMA_ITERATIONS = 8, 3
# an entry's path is kept as its last ENTRY_WAYPOINTS joint configurations, one each ENTRY_WAYPOINT_RAD of
# joint travel; a retreat backs out through them and passes one once within WAYPOINT_REACHED_RAD of it
ENTRY_WAYPOINTS, ENTRY_WAYPOINT_RAD, WAYPOINT_REACHED_RAD = 16, 0.04, 0.004
# ... if the target's estimated speed is below this fraction of v_lin_max
STILL_TARGET_FRACTION = 0.15
# a target is taken as standing, so that an arm out of its reach goes home to try again (a moving one may
# come into reach: it is waited for), once its estimated speed has stayed below this fraction of v_lin_max
# for reach_retry_wait
STANDING_TARGET_FRACTION = 0.03
# a retreat to the run's first configuration (after OUT_OF_REACH) passes each leg's end within this joint
# distance; each leg is flown ahead in HOME_STEPS steps first (_way_home_clearance), and a way home is
# taken only if the EE stays HOME_CLEARANCE_FRACTION of the tracking point's distance from the handle
# away from it all along (the fingers reach about a third of that distance ahead of the EE)
HOME_REACHED_RAD, HOME_STEPS, HOME_CLEARANCE_FRACTION = 0.01, 6, 0.6


class Homing(IntEnum):
    """Where a retreat after OUT_OF_REACH is (the `homing` state)."""

    NO = 0
    TO_TRACKING_POINT = 1  # back to the tracking point, as any retreat
    SWINGING = 2  # the first joint back to where it began, the others held
    STRAIGHT = 3  # every joint straight back to where it began


class Layout:
    """Named slices of a flat vector (inputs, parameters, outputs or state)."""

    def __init__(self, fields: list[tuple[str, int]]):
        self.fields = fields
        self.slices: dict[str, slice] = {}
        offset = 0
        for name, size in fields:
            self.slices[name] = slice(offset, offset + size)
            offset += size
        self.size = offset

    def unpack(self, vector: ca.SX) -> dict[str, ca.SX]:
        return {name: vector[s] for name, s in self.slices.items()}

    def pack(self, values: dict[str, ca.SX]) -> ca.SX:
        missing = {n for n, _ in self.fields} - values.keys()
        if missing:
            raise KeyError(f"missing fields: {sorted(missing)}")
        return ca.vertcat(*[values[n] for n, _ in self.fields])


TWIST = 6  # rows of the Jacobian: angular and linear EE velocity


def gram_size(n: int) -> int:
    """Size of the Gram matrix whose smallest eigenvalue is the Jacobian's smallest singular value:
    J^T W J for n <= 6 joints, J W J^T for a redundant arm (J^T W J of 7 joints always has a null space)."""
    return min(n, TWIST)


def state_layout(n: int) -> Layout:
    return Layout([
        ("phase", 1), ("fault", 1), ("started", 1),
        ("vision_seq_last", 1), ("t_vision_seq", 1), ("t_vision_valid", 1),
        ("global_seq_last", 1), ("t_global", 1), ("t_phase", 1),
        ("t_plan", 1), ("xi_start", 6), ("zeta", 6), ("qd_prev", n),
        ("int_ang", 3), ("int_lin", 3),
        # capture decision and entry supervision
        ("aborts", 1), ("abort_reason", 1), ("inside_count", 1), ("best_along", 1), ("t_progress", 1), ("t_seek", 1),
        ("singular_vector", gram_size(n)),
        # the path of the entry under way (joint configurations, oldest first), and how many are kept
        ("entry_path", ENTRY_WAYPOINTS * n), ("entry_path_kept", 1),
        # the arm's configuration at the run's first step, how far a retreat on its way back there is
        # (Homing), and when the target was last seen moving
        ("q_home", n), ("homing", 1), ("t_target_moving", 1),
        *FILTER_STATE,
    ])


def initial_state(n: int) -> np.ndarray:
    """State at t = 0: SEARCH, no samples yet (sequence counters start at 0, as the inputs do)."""
    lay = state_layout(n)
    x = np.zeros(lay.size)
    x[lay.slices["singular_vector"]] = 1 / np.sqrt(gram_size(n))  # the start of the smallest-singular-value iteration
    x[lay.slices["target_rot"]] = np.eye(3).ravel()
    return x


def _plausible(lay_u: Layout, u: ca.SX, p: dict[str, ca.SX]) -> ca.SX:
    """1 per input value that is within its plausibility bound (a quaternion: its norm near 1)."""
    ok = ca.SX.ones(lay_u.size)
    for name, bound in PLAUSIBILITY.items():
        s = lay_u.slices[name]
        ok[s] = ca.fabs(u[s]) <= p[bound]
    for name in QUATERNION_INPUTS:
        s = lay_u.slices[name]
        size = ca.norm_2(u[s])  # an all-zero quaternion is "no attitude yet" and reads as the identity
        ok[s] = ca.repmat(ca.logic_or(ca.fabs(size - 1) <= p["quat_norm_tolerance"], size == 0), s.stop - s.start, 1)
    return ok



# Timing decisions compare elapsed times with a tolerance far above floating-point rounding and far
# below a step: a master that accumulates t += h and one that computes t = t0 + k h must agree on
# the step at which a timeout fires, also when it falls exactly on a communication point.
TIME_TOLERANCE_S = 1e-9


def _newest_waypoint(path: ca.SX, kept: ca.SX, n: int) -> ca.SX:
    """The entry path's newest kept waypoint (`kept` of its columns are kept; zeros when none is)."""
    return sum((ca.if_else(kept == i + 1, 1, 0) * path[:, i] for i in range(ENTRY_WAYPOINTS)), ca.SX.zeros(n, 1))


def _over(elapsed, limit):
    """elapsed > limit, robust to the host's rounding of time."""
    return elapsed > limit + TIME_TOLERANCE_S


def _reached(elapsed, limit):
    """elapsed >= limit, robust to the host's rounding of time."""
    return elapsed >= limit - TIME_TOLERANCE_S


def _smallest_singular_value(J: ca.SX, ang_weight, v: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Smallest singular value of the weighted Jacobian W^1/2 J = diag(ang_weight I3, I3) J, by one step of
    inverse iteration on its Gram matrix (gram_size) from the previous step's vector v (the arm moves
    little per step, so the warm start converges within a few steps). Returns (sigma_min, the new vector)."""
    n = J.shape[1]
    WJ = J * ca.repmat(ca.vertcat(*([ang_weight] * 3 + [1] * 3)), 1, n)
    M = WJ.T @ WJ if n <= TWIST else WJ @ WJ.T
    M = M + 1e-12 * ca.SX.eye(gram_size(n))
    y = cholesky_solve(M, v)
    v_next = y / norm(y)
    return ca.sqrt(ca.fmax(ca.dot(v_next, M @ v_next), 0)), v_next


@dataclass(frozen=True)
class StepFunction:
    """The step function and the layouts of its vectors."""

    function: ca.Function
    table: list[Variable]
    inputs: Layout
    params: Layout
    outputs: Layout
    state: Layout
    x0: np.ndarray


def _reach_left(robot: RobotModel, jac, q: ca.SX, v: ca.SX, displacement: ca.SX, p: dict[str, ca.SX]) -> ca.SX:
    """How far the end of the rest of the entry is from the reach gate's edge, reach_sigma_min (m).

    The EE's `displacement` (EE coordinates) is flown ahead, its attitude held, in REACH_STEPS steps
    of the planner's own damped least squares, each aimed at what is left of it from where the last
    one ended, with a floating base moving at each step as zero momentum makes it (its recoil, and its
    rotation, which on the rig's planar base swings the shoulder toward the target by more than the
    recoil takes it away, and grows as the arm straightens). At the configuration reached, the
    smallest singular value of the weighted Jacobian (from the warm start `v`) less reach_sigma_min,
    less what the flight fell short of its goal: an arm at the edge of its reach is singular there,
    and its least squares stops short of a goal beyond it."""
    goal_p = jac.ee.p + jac.ee.R @ displacement  # where the EE must end, in the first base frame
    goal_R = jac.ee.R
    base_R, base_p = ca.SX.eye(3), ca.SX.zeros(3, 1)  # the base's pose in its first frame
    for k in range(REACH_STEPS + 1):
        if k:
            jac = ee_jacobians(robot, q)
        J = ca.if_else(p["base_fixed"] > 0.5, jac.J_m, jac.J_star)
        ee_R, ee_p = base_R @ jac.ee.R, base_p + base_R @ jac.ee.p
        miss = ee_R.T @ (goal_p - ee_p)  # EE coordinates
        turn = ee_R.T @ goal_R
        tilt = 0.5 * ca.vertcat(turn[2, 1] - turn[1, 2], turn[0, 2] - turn[2, 0], turn[1, 0] - turn[0, 1])
        if k == REACH_STEPS:
            break
        dq = pl.damped_least_squares(J, ca.vertcat(tilt, miss) / (REACH_STEPS - k), p["ang_weight"], p["dls_damping"])
        base = ca.if_else(p["base_fixed"] > 0.5, ca.SX.zeros(6, 1), jac.base_twist @ dq)  # [v; omega], base frame
        base_p = base_p + base_R @ base[:3]
        base_R = base_R @ rotation_about(base[3:], 1)
        q = q + dq
    for _ in range(REACH_SIGMA_ITERATIONS):
        sigma, v = _smallest_singular_value(J, p["ang_weight"], v)
    return sigma - p["reach_sigma_min"] - norm(ca.vertcat(p["ang_weight"] * tilt, miss))


def _way_home_clearance(robot: RobotModel, jac, q: ca.SX, legs: list[ca.SX], handle: ca.SX, p: dict[str, ca.SX]) -> ca.SX:
    """The EE's least distance from the handle on a joint path from q through the configurations `legs`,
    straight in joint space between them (m). Each leg is flown ahead in HOME_STEPS steps with the
    floating base's reaction (its rotation swings the whole arm); `handle` in EE coordinates."""
    handle = jac.ee.p + jac.ee.R @ handle  # in the first base frame
    base_R, base_p = ca.SX.eye(3), ca.SX.zeros(3, 1)
    ee, closest = jac.ee.p, norm(handle - jac.ee.p)
    for end in legs:
        dq = (end - q) / HOME_STEPS
        for _ in range(HOME_STEPS):
            base = ca.if_else(p["base_fixed"] > 0.5, ca.SX.zeros(6, 1), jac.base_twist @ dq)  # [v; omega], base frame
            base_p = base_p + base_R @ base[:3]
            base_R = base_R @ rotation_about(base[3:], 1)
            q = q + dq
            jac = ee_jacobians(robot, q)
            # the EE's way between two steps as a straight segment (the handle may pass between them)
            ee_next = base_p + base_R @ jac.ee.p
            chord = ee_next - ee
            along = clamp(ca.dot(handle - ee, chord) / ca.fmax(ca.dot(chord, chord), 1e-12), 0, 1)
            closest = ca.fmin(closest, norm(handle - ee - along * chord))
            ee = ee_next
    return closest


def build_step_function(robot: RobotModel, defaults: PlannerDefaults, name: str = "grapple_step") -> StepFunction:
    """Assemble the full planner step as a CasADi Function of (x, u, p, t, h)."""
    n = robot.n
    table = variable_table(robot, defaults)
    lay_u = Layout([(v.name, v.size) for v in by_causality(table, "input")])
    lay_p = Layout([(v.name, v.size) for v in by_causality(table, "parameter")])
    lay_y = Layout([(v.name, v.size) for v in by_causality(table, "output")])
    lay_x = state_layout(n)
    x_sym, u_sym = ca.SX.sym("x", lay_x.size), ca.SX.sym("u", lay_u.size)
    p_sym, t, h_in = ca.SX.sym("p", lay_p.size), ca.SX.sym("t"), ca.SX.sym("h")
    h = h_in  # the FMU refuses h <= 0; no floor, so the limiter's bounds hold for any step

    def all_of(flags: ca.SX) -> ca.SX:
        return reduce(ca.logic_and, [flags[i] for i in range(flags.shape[0])], ca.SX(1))

    # --- inputs: non-finite and implausible values are replaced before anything reads them, and flagged
    p = lay_p.unpack(p_sym)
    x = lay_x.unpack(x_sym)
    finite = is_finite(u_sym)
    u_finite = ca.if_else(finite, u_sym, 0)
    plausible = _plausible(lay_u, u_finite, p)
    bad_input = ca.logic_not(all_of(finite))
    implausible_input = ca.logic_not(all_of(plausible))
    u = lay_u.unpack(ca.if_else(plausible, u_finite, 0))
    T = ca.fmax(p["vision_period"], 1e-6)
    mode, phase = p["mode"], x["phase"]

    # --- kinematics at the measured angles
    jac = ee_jacobians(robot, u["q"])
    J = ca.if_else(p["base_fixed"] > 0.5, jac.J_m, jac.J_star)
    xi_meas = J @ u["qd"]
    w_ee, v_ee = xi_meas[:3], xi_meas[3:]

    # --- measurements of the capture interface {T} in EE coordinates
    A = quat_to_matrix(quat_normalize(p["cam_quat_ee"]))
    P = p["cam_pos_ee"]
    R_ET_eye = A @ quat_to_matrix(quat_normalize(u["marker_quat_cam"]))
    p_ET_eye = P + A @ u["marker_pos_cam"]
    R_BE, p_BE = jac.ee.R, jac.ee.p
    R_ET_global = R_BE.T @ quat_to_matrix(quat_normalize(u["global_quat_base"]))
    p_ET_global = R_BE.T @ (u["global_pos_base"] - p_BE)

    # --- sample bookkeeping
    vision_valid = u["vision_valid"] > 0.5
    vision_tick = ca.fabs(u["vision_seq"] - x["vision_seq_last"]) > 0.5
    vision_new = ca.logic_and(vision_tick, vision_valid)
    global_new = ca.logic_and(ca.fabs(u["global_seq"] - x["global_seq_last"]) > 0.5, u["global_valid"] > 0.5)
    t_vision_seq = ca.if_else(vision_tick, t, x["t_vision_seq"])
    t_vision_valid = ca.if_else(vision_new, t, x["t_vision_valid"])
    t_global = ca.if_else(global_new, t, x["t_global"])

    # --- phase machine (transitions at new samples; faults and timers at every step)
    searching = phase == Phase.SEARCH
    use_global = ca.logic_and(searching, ca.logic_not(vision_new))
    # the target-state filter over the hand-eye samples (inertial axes: base attitude times kinematics)
    R_IE = quat_to_matrix(quat_normalize(u["base_quat"])) @ R_BE
    # the interface's inertial twist as the hand-eye sample measures it, EE coordinates
    v_interface_meas = v_ee + ca.cross(w_ee, p_ET_eye) + A @ u["marker_vel_cam"]
    w_interface_meas = w_ee + A @ u["marker_omega_cam"]
    estimate, filter_state = target_filter(
        x, t, vision_new, R_IE @ p_ET_eye, R_IE @ R_ET_eye, u["twist_valid"] > 0.5, R_IE @ v_interface_meas,
        R_IE @ w_interface_meas, R_IE @ v_ee, x["t_vision_valid"], p)
    filtered = ca.logic_and(p["target_filter"] > 0.5, filter_state["filter_ready"])
    R_ET = ca.if_else(use_global, R_ET_global, ca.if_else(filtered, R_IE.T @ estimate.rotation, R_ET_eye))
    p_ET = ca.if_else(use_global, p_ET_global, ca.if_else(filtered, R_IE.T @ estimate.rel_pos, p_ET_eye))
    R_cap = R_ET @ quat_to_matrix(quat_normalize(p["capture_quat_T"]))
    capture = p_ET + R_ET @ p["capture_point_T"]
    tracking = p_ET + R_ET @ p["tracking_point_T"]
    direction = (capture - tracking) / norm(capture - tracking)
    line = pl.entry_line(capture, direction)
    dist_track, dist_capture = norm(tracking), norm(capture)
    in_phase = t - x["t_phase"]
    baseline = mode == Mode.BASELINE
    tol = p["track_tolerance"]
    sampled = ca.if_else(searching, ca.logic_or(vision_new, global_new), vision_new)
    entering_now = phase == Phase.ENTER

    # the target's twist, when measured and wanted (paper 2.2); else the target is taken as still
    use_twist = ca.logic_and(ca.logic_and(mode == Mode.VELOCITY_FEEDBACK, u["twist_valid"] > 0.5),
                             ca.logic_not(use_global))
    # the target's inertial velocity and angular velocity in EE coordinates: the filter's, or the sample's
    # (unfiltered, they are read only with use_twist, where p_ET is the hand-eye sample's)
    w_estimate = ca.if_else(filtered, R_IE.T @ estimate.omega, w_interface_meas)
    v_estimate = ca.if_else(filtered, R_IE.T @ estimate.velocity, v_interface_meas)
    w_target = ca.if_else(use_twist, w_estimate, 0)

    def point_velocity(point):  # inertial velocity of a point fixed to the target, EE coordinates
        return ca.if_else(use_twist, v_estimate + ca.cross(w_target, point - p_ET), 0)

    def estimated_point_velocity(point):  # the same whatever the mode, where the filter has an estimate
        return ca.if_else(ca.logic_or(use_twist, filtered), v_estimate + ca.cross(w_estimate, point - p_ET), 0)

    # capture decision: the capture point now (the filter's estimate is of now; a raw sample is
    # predicted forward by its age), inside the margin and slow relative to the EE, on capture_samples
    # consecutive fresh samples
    capture_rate = estimated_point_velocity(capture) - v_ee - ca.cross(w_ee, capture)  # d/dt of `capture`, EE frame
    age = ca.if_else(filtered, 0, p["vision_latency"]) + (t - t_vision_valid)
    capture_predicted = capture + capture_rate * age
    error_predicted = norm(capture_predicted)
    inside = ca.logic_and(error_predicted < p["capture_margin"] * p["capture_radius"],
                          norm(capture_rate) < p["capture_speed_max"])
    inside_count = ca.if_else(ca.logic_and(vision_new, entering_now), ca.if_else(inside, x["inside_count"] + 1, 0),
                              ca.if_else(entering_now, x["inside_count"], 0))
    close_now = inside_count >= p["capture_samples"]

    # entry supervision: progress along the line, offset, singularity, reach
    sigma_min, singular_vector = _smallest_singular_value(J, p["ang_weight"], x["singular_vector"])
    progressed = line.along < x["best_along"] - p["entry_progress_step"]
    stalled = _over(t - x["t_progress"], p["entry_progress_time"])
    time_to_go = ca.fmax(line.along, 0) / p["v_lin_max"]  # the advance still to go along the entry line
    # the rest of the entry, to the capture point where the target will be. The EE need only come
    # within the close decision's zone of it; an entry starts only if it could go reach_margin further,
    # and aborts once it could not come within reach_abort_margin short of that: a hysteresis along the
    # path (the estimated drift of the target jumps as the EE starts, and it counts for the time to go)
    to_capture = capture + estimated_point_velocity(capture) * time_to_go
    target_speed = norm(estimated_point_velocity(capture))
    still = target_speed < STILL_TARGET_FRACTION * p["v_lin_max"]
    t_target_moving = ca.if_else(target_speed < STANDING_TARGET_FRACTION * p["v_lin_max"], x["t_target_moving"], t)
    standing = _reached(t - t_target_moving, p["reach_retry_wait"])
    aim = norm(to_capture) - p["capture_margin"] * p["capture_radius"] + ca.if_else(entering_now, -p["reach_abort_margin"],
                                                                                   p["reach_margin"])
    reach_left = _reach_left(robot, jac, u["q"], singular_vector,
                             to_capture * ca.fmax(aim, 0) / ca.fmax(norm(to_capture), 1e-9), p)
    out_of_reach = reach_left < 0
    within_reach = reach_left > 0
    abort_reason = ca.if_else(out_of_reach, AbortReason.OUT_OF_REACH,
                              ca.if_else(sigma_min < p["singularity_min"], AbortReason.SINGULAR,
                                         ca.if_else(line.offset > p["offset_abort_factor"] * p["corridor_L"], AbortReason.OFFSET,
                                                    ca.if_else(stalled, AbortReason.NO_PROGRESS, AbortReason.NONE))))
    grasp_timeout = ca.logic_and(phase == Phase.CAPTURE, _reached(in_phase, p["gripper_close_time"]))
    seeking = ca.logic_or(phase == Phase.APPROACH, phase == Phase.RETREAT)
    seek_timeout = ca.logic_and(seeking, _over(t - x["t_seek"], p["seek_timeout"]))
    # a capture point out of reach holds the EE at the tracking point: a moving target may come into
    # reach (for at most seek_timeout per attempt); a standing one will not (reach_retry_wait: the estimate's noise)
    tracking_now = phase == Phase.TRACK
    reach_wait = ca.if_else(standing, p["reach_retry_wait"], p["seek_timeout"])
    reach_wait_over = ca.logic_and(ca.logic_and(tracking_now, ca.logic_not(within_reach)), _over(in_phase, reach_wait))
    abort_reason = ca.if_else(grasp_timeout, AbortReason.GRASP_TIMEOUT,
                              ca.if_else(ca.logic_and(vision_new, entering_now), abort_reason,
                                         ca.if_else(seek_timeout, AbortReason.SEEK_TIMEOUT,
                                                    ca.if_else(reach_wait_over, AbortReason.OUT_OF_REACH, AbortReason.NONE))))
    aborting = abort_reason != AbortReason.NONE
    aborts = x["aborts"] + aborting
    aborts_kept = ca.fmin(aborts, p["max_attempts"])
    last_abort_reason = ca.if_else(aborting, abort_reason, x["abort_reason"])
    exhausted = ca.logic_or(aborts >= p["max_attempts"], baseline)  # the unplanned baseline has one attempt
    # A retry from where the last one stood changes nothing for a standing target out of reach. The base
    # floats: its attitude after a motion depends on the joints' path (zero angular momentum is not
    # integrable), and where it ends decides the arm's reach. So that retreat takes the arm back to
    # the run's first configuration, in joint space; the loop out and back turns the base, and the
    # next approach starts from there (docs/capture.md)
    q_home = ca.if_else(x["started"] > 0.5, x["q_home"], u["q"])
    homing_now = ca.logic_and(phase == Phase.RETREAT, x["homing"] > Homing.NO)

    planned_next = ca.if_else(
        searching, ca.if_else(vision_new, Phase.APPROACH, Phase.SEARCH),
        ca.if_else(phase == Phase.APPROACH,
                   ca.if_else(baseline, ca.if_else(dist_capture < p["capture_radius"], Phase.CAPTURE, Phase.APPROACH),
                              ca.if_else(dist_track < tol, Phase.TRACK, Phase.APPROACH)),
                   ca.if_else(tracking_now,
                              ca.if_else(dist_track > 3 * tol, Phase.APPROACH,
                                         ca.if_else(ca.logic_and(_reached(in_phase, p["track_settle_time"]), within_reach),
                                                    Phase.ENTER, Phase.TRACK)),
                              ca.if_else(entering_now, ca.if_else(close_now, Phase.CAPTURE, Phase.ENTER),
                                         ca.if_else(ca.logic_and(phase == Phase.RETREAT, ca.logic_not(homing_now)),
                                                    ca.if_else(dist_track < tol, Phase.TRACK, Phase.RETREAT), phase)))))
    next_phase = ca.if_else(sampled, planned_next, phase)
    # back where the run began: look for the handle again (the camera may have lost it on the way)
    home_reached = ca.logic_and(x["homing"] == Homing.STRAIGHT, norm(u["q"] - q_home) < HOME_REACHED_RAD)
    next_phase = ca.if_else(home_reached, Phase.SEARCH, next_phase)
    # HOLD only on the gripper's confirmation; an abort retreats, or stops once the attempts are used up
    next_phase = ca.if_else(ca.logic_and(phase == Phase.CAPTURE, u["grasp_confirmed"] > 0.5), Phase.HOLD, next_phase)
    next_phase = ca.if_else(ca.logic_and(aborting, ca.logic_not(exhausted)), Phase.RETREAT, next_phase)
    refold = ca.logic_and(ca.logic_and(aborting, ca.logic_not(exhausted)),
                          ca.logic_and(abort_reason == AbortReason.OUT_OF_REACH, standing))
    # From the tracking point the arm swings back stretched (the first joint home, the others held),
    # then folds: on the way out it swung while it unfolded, so the stretched swing back turns the base
    # further, and the loop leaves it turned toward the target, the shoulder with it (an arm mounted off
    # the base's centre). That way only if the EE keeps its clearance from the handle all along (see
    # HOME_CLEARANCE_FRACTION); else straight home if that does; else the retreat ends at the tracking
    # point as any does
    at_tracking_point = ca.logic_and(ca.logic_and(x["homing"] == Homing.TO_TRACKING_POINT, phase == Phase.RETREAT),
                                     ca.logic_and(x["entry_path_kept"] < 0.5, dist_track < tol))
    swung = ca.vertcat(q_home[0], *(u["q"][i] for i in range(1, n)))  # (not u["q"][1:]: of a one-joint arm that is 1x0, which vertcat adds as a row)
    standoff = HOME_CLEARANCE_FRACTION * norm(tracking - p_ET)
    swing_clear = _way_home_clearance(robot, jac, u["q"], [swung, q_home], p_ET, p) > standoff
    straight_clear = _way_home_clearance(robot, jac, u["q"], [q_home], p_ET, p) > standoff
    set_out = ca.if_else(swing_clear, Homing.SWINGING, ca.if_else(straight_clear, Homing.STRAIGHT, Homing.NO))
    swung_back = ca.logic_and(x["homing"] == Homing.SWINGING, ca.fabs(u["q"][0] - q_home[0]) < HOME_REACHED_RAD)
    homing = ca.if_else(aborting, ca.if_else(refold, Homing.TO_TRACKING_POINT, Homing.NO),
                        ca.if_else(next_phase == Phase.RETREAT,
                                   ca.if_else(at_tracking_point, set_out,
                                              ca.if_else(swung_back, Homing.STRAIGHT, x["homing"])), Homing.NO))
    # on its way back the camera may lose the handle: the approach from there looks for it again
    guided = ca.logic_or(ca.logic_and(next_phase >= Phase.APPROACH, next_phase <= Phase.ENTER),
                         ca.logic_and(next_phase == Phase.RETREAT, homing <= Homing.TO_TRACKING_POINT))
    vision_stale = ca.logic_and(guided, _over(t - t_vision_valid, p["vision_timeout"]))
    seq_stale = _over(t - t_vision_seq, p["vision_timeout"])
    global_stale = ca.logic_and(next_phase == Phase.SEARCH, _over(t - t_global, p["global_timeout"]))
    new_fault = ca.if_else(bad_input, Fault.NON_FINITE_INPUT,
                           ca.if_else(implausible_input, Fault.IMPLAUSIBLE_INPUT,
                                      ca.if_else(u["stop_request"] > 0.5, Fault.STOP_REQUESTED,
                                                 ca.if_else(ca.logic_and(aborting, exhausted), Fault.ATTEMPTS_EXHAUSTED,
                                                            ca.if_else(vision_stale,
                                                                       ca.if_else(seq_stale, Fault.VISION_STALE, Fault.MARKER_LOST),
                                                                       ca.if_else(global_stale, Fault.GLOBAL_CAMERA_STALE,
                                                                                  Fault.NONE))))))
    already_stopped = phase == Phase.SAFE_STOP
    fault = ca.if_else(already_stopped, x["fault"], new_fault)
    next_phase = ca.if_else(ca.logic_or(already_stopped, fault != Fault.NONE), Phase.SAFE_STOP, next_phase)
    phase_changed = next_phase != phase
    t_phase = ca.if_else(phase_changed, t, x["t_phase"])
    # the time to reach the tracking point counts from each attempt's start (a relapse from TRACK does not restart it)
    seek_start = ca.logic_and(phase_changed, ca.logic_or(next_phase == Phase.RETREAT,
                                                         ca.logic_and(next_phase == Phase.APPROACH, phase != Phase.TRACK)))
    # ... and from the start of each leg of a way home (a stretched arm swings slowly at v_lin_max)
    leg_start = ca.logic_and(homing > Homing.TO_TRACKING_POINT, homing != x["homing"])
    t_seek = ca.if_else(ca.logic_or(ca.logic_or(seek_start, aborting), leg_start), t, x["t_seek"])
    # an abort in ENTER or CAPTURE backs out along the entry's own path, in joint space, to where it
    # began: near the arm's stretch (where OUT_OF_REACH and SINGULAR abort) the Jacobian has lost the
    # direction back along the line, and least squares on a Cartesian retreat swings the EE sideways
    # into the handle. Retracing the joint path undoes the base's reaction too (zero momentum)
    path = ca.reshape(x["entry_path"], n, ENTRY_WAYPOINTS)
    kept = x["entry_path_kept"]
    last = _newest_waypoint(path, kept, n)
    entry_start = ca.logic_and(phase_changed, next_phase == Phase.ENTER)
    extend = ca.logic_or(entry_start, ca.logic_and(ca.logic_and(entering_now, next_phase == Phase.ENTER),
                                                   norm(u["q"] - last) > ENTRY_WAYPOINT_RAD))
    full = ca.logic_and(extend, ca.logic_and(ca.logic_not(entry_start), kept >= ENTRY_WAYPOINTS))
    slot = ca.if_else(entry_start, 0, ca.fmin(kept, ENTRY_WAYPOINTS - 1))
    backing_out = ca.logic_and(ca.logic_and(phase == Phase.RETREAT, next_phase == Phase.RETREAT), kept > 0.5)
    passed = ca.logic_and(backing_out, norm(u["q"] - last) < WAYPOINT_REACHED_RAD)
    aborted_entry = ca.logic_and(aborting, ca.logic_or(entering_now, phase == Phase.CAPTURE))
    left_entry = ca.logic_and(phase_changed, ca.logic_not(ca.logic_or(aborted_entry, next_phase == Phase.CAPTURE)))
    # a full path drops its oldest waypoint: the retreat retraces the last of the entry (where the arm is
    # nearest its stretch), then goes on as a Cartesian retreat
    path = ca.horzcat(*(ca.if_else(full, path[:, min(i + 1, ENTRY_WAYPOINTS - 1)], path[:, i])
                        for i in range(ENTRY_WAYPOINTS)))
    path = ca.horzcat(*(ca.if_else(ca.logic_and(extend, slot == i), u["q"], path[:, i]) for i in range(ENTRY_WAYPOINTS)))
    kept = ca.if_else(extend, slot + 1, ca.if_else(passed, kept - 1, ca.if_else(left_entry, 0, kept)))
    opening = ca.logic_not(_reached(t - t_phase, p["retreat_hold_time"]))
    retreating = next_phase == Phase.RETREAT
    going_home = ca.logic_and(ca.logic_and(retreating, homing > Homing.TO_TRACKING_POINT), ca.logic_not(opening))
    back_to = ca.if_else(going_home, ca.if_else(homing == Homing.SWINGING, swung, q_home), _newest_waypoint(path, kept, n))
    # progress bookkeeping restarts with each entry
    progress_mark = ca.logic_or(ca.logic_and(phase_changed, next_phase == Phase.ENTER), ca.logic_and(progressed, vision_new))
    best_along = ca.if_else(progress_mark, line.along, x["best_along"])
    t_progress = ca.if_else(progress_mark, t, x["t_progress"])

    # --- macro layer: the target twist at this sample
    int_ang = ca.if_else(phase_changed, ca.SX.zeros(3), x["int_ang"])
    int_lin = ca.if_else(phase_changed, ca.SX.zeros(3), x["int_lin"])
    e_theta = pl.pointing_error(p_ET, R_cap)

    # eqs. (1)-(3): PI on the tracking-point error of the camera, in camera coordinates
    camera_goal = tracking + R_cap @ P
    e_t = ca.vertcat(A.T @ e_theta, A.T @ (camera_goal - P))
    gain = ca.if_else(next_phase == Phase.SEARCH, p["search_gain"], 1)
    u_cam_ang = gain * (p["kp_ang"] * e_t[:3] + p["ki_ang"] * int_ang)
    u_cam_lin = gain * (p["kp_lin"] * e_t[3:] + p["ki_lin"] * int_lin)
    w_track, v_track = pl.camera_to_ee_twist(A, P, u_cam_ang, u_cam_lin)
    xi_track = ca.vertcat(w_track + w_target, v_track + point_velocity(tracking))
    int_track = (e_t[:3], e_t[3:])

    # eqs. (4)-(6): pose-only entry
    v_enter, in_corridor = pl.corridor_velocity(line, int_lin, p["kp_lin"], p["ki_lin"], p["corridor_L"])
    xi_enter = ca.vertcat(p["kp_ang"] * e_theta + p["ki_ang"] * int_ang, v_enter)
    int_enter = (e_theta, pl.corridor_error(line, in_corridor))

    # eqs. (10)-(16): entry with the target's twist
    R_lever = R_ET @ (p["capture_point_T"] - p["target_com_T"])
    V0 = pl.centre_of_mass_velocity(point_velocity(capture), w_target, R_lever)
    capture_2T = pl.predict_capture_error(capture, V0, w_target, R_lever, T)
    line_2T = pl.entry_line(capture_2T, rotation_about(w_target, T) @ direction)
    e_theta_2T = pl.predict_attitude_error(e_theta, w_target, T)
    int_along_2T = ca.dot(int_lin, line_2T.direction)
    v_2T = pl.predicted_linear_velocity(line_2T, line.offset, v_ee, int_along_2T, p["kp_lin"], p["ki_lin"],
                                        p["corridor_L"], T)
    # feed-forward of the capture point's motion along the line (not in eq. 14, whose P term alone
    # leaves a target moving along the line kp-limited: 2 cm/s left the EE 1.6 cm behind for good)
    v_2T = v_2T + p["entry_feedforward"] * pl.along_line_velocity(line_2T, point_velocity(capture))
    xi_predict = ca.vertcat(p["k_predict"] * e_theta_2T / T, pl.blend_with_current(v_2T, v_ee))
    int_predict = (e_theta_2T, ca.if_else(line.offset < p["corridor_L"], line_2T.along, 0) * line_2T.direction)

    # experiment 1, unplanned: straight for the capture interface itself, the camera kept on the marker
    xi_baseline = ca.vertcat(p["kp_ang"] * e_theta, p["kp_lin"] * p_ET)

    # an aborted entry: hold against the target while the fingers open, then back straight out to the
    # tracking point (from on the entry line, that is back along it), the camera kept on the marker
    xi_retreat = ca.vertcat(p["kp_ang"] * e_theta,
                            ca.if_else(opening, 0, p["kp_lin"] * tracking) + point_velocity(ca.if_else(opening, capture, tracking)))

    entering = ca.logic_or(next_phase == Phase.ENTER, next_phase == Phase.CAPTURE)
    predicting = ca.logic_and(entering, use_twist)
    xi_entry = ca.if_else(predicting, xi_predict, xi_enter)
    xi_T = ca.if_else(baseline, xi_baseline, ca.if_else(entering, xi_entry, ca.if_else(retreating, xi_retreat, xi_track)))
    # blind (no valid sample for 1.5 periods: dropouts): hold still relative to the predicted target
    # instead of flying on the last plan until vision_timeout; the next sample re-plans
    blind = ca.logic_and(ca.logic_and(next_phase >= Phase.APPROACH, next_phase != Phase.HOLD),
                         ca.logic_and(ca.logic_not(vision_new), _over(t - t_vision_valid, 1.5 * T)))
    xi_T = ca.if_else(blind, ca.vertcat(w_estimate, estimated_point_velocity(ca.SX.zeros(3))), xi_T)
    # conditional integration (anti-windup): an integrator only runs while its twist is not bounded;
    # else a long approach winds it up and it later holds the EE a steady kp/ki-sized error away
    ang_free = norm(xi_T[:3]) <= p["w_ang_max"]
    lin_free = norm(xi_T[3:]) <= p["v_lin_max"]
    xi_T = ca.vertcat(pl.bound_norm(xi_T[:3], p["w_ang_max"]), pl.bound_norm(xi_T[3:], p["v_lin_max"]))
    stopping = ca.logic_or(next_phase == Phase.HOLD, next_phase == Phase.SAFE_STOP)
    # a retreat re-plans at every step while the fingers open and as it starts: it must not wait for a sample
    plan_now = ca.logic_and(ca.logic_or(ca.logic_or(sampled, blind),
                                        ca.logic_and(retreating, ca.logic_or(opening, phase_changed))),
                            ca.logic_not(stopping))

    # integrators: sum of the errors of the active law, over vision periods (eqs. 2, 4, 5, 14)
    e_ang = ca.if_else(entering, ca.if_else(predicting, int_predict[0], int_enter[0]), int_track[0])
    e_lin = ca.if_else(entering, ca.if_else(predicting, int_predict[1], int_enter[1]), int_track[1])
    grow = ca.logic_and(ca.logic_and(plan_now, ca.logic_not(ca.logic_or(retreating, blind))),
                        ca.logic_and(ca.logic_not(baseline), next_phase != Phase.SEARCH))
    int_ang = ca.if_else(ca.logic_and(grow, ang_free), clamp(int_ang + e_ang * T, -p["integral_limit_angular"], p["integral_limit_angular"]), int_ang)
    int_lin = ca.if_else(ca.logic_and(grow, lin_free), clamp(int_lin + e_lin * T, -p["integral_limit_linear"], p["integral_limit_linear"]), int_lin)

    xi_start = ca.if_else(plan_now, xi_meas, x["xi_start"])
    zeta = ca.if_else(plan_now, (xi_T - xi_meas) / T, x["zeta"])  # eq. (7)
    t_plan = ca.if_else(plan_now, t, x["t_plan"])

    # --- EE layer: interpolate inside the vision period, then least squares onto the joints
    tau = clamp(t + h - t_plan, 0, T)
    xi_cmd = ca.if_else(stopping, ca.SX.zeros(6), xi_start + zeta * tau)
    qd_ideal = pl.damped_least_squares(J, xi_cmd, p["ang_weight"], p["dls_damping"])
    # backing out of an aborted entry once the fingers have opened: toward the path's last waypoint
    # kept (going home: the leg's end), the EE at v_lin_max, no joint over its rate limit (the
    # direction kept: Table 1 would hold a joint over it and bend the path) and not past it within the step
    to_waypoint = back_to - u["q"]
    ee_speed = norm((J @ to_waypoint)[3:])
    # each joint's speed toward the waypoint: its rate limit, and no faster than it can brake to rest there
    # (at full speed the limiter's braking ran it past the waypoint's small window, back and forth, and
    # the retreat never left)
    to_go = ca.fmax(ca.fabs(to_waypoint), 1e-9)
    joint_room = ca.mmin(ca.fmin(p["qd_max"], ca.sqrt(2 * p["qdd_max"] * to_go)) / to_go)
    qd_back = to_waypoint * ca.fmin(ca.fmin(p["v_lin_max"] / ca.fmax(ee_speed, 1e-9), joint_room), 1 / h)
    # the path was flown against where the target was: retraced only from a target the filter finds
    # nearly still (a faster one would sweep into the arm on the way back; the Cartesian retreat
    # follows it)
    backing = ca.logic_or(ca.logic_and(ca.logic_and(ca.logic_and(retreating, kept > 0.5), ca.logic_not(opening)), still),
                          going_home)
    qd_ideal = ca.if_else(backing, qd_back, qd_ideal)
    xi_cmd = ca.if_else(backing, J @ qd_ideal, xi_cmd)

    # --- joint layer: limiter (eqs. 8, 9) or braking
    # the first step starts from the measured rates, brought inside the rate limits: from there on the
    # commands never exceed qd_max and never change by more than qdd_max h, whatever was measured
    qd_prev = ca.if_else(x["started"] > 0.5, x["qd_prev"], clamp(u["qd"], -p["qd_max"], p["qd_max"]))
    qd_lim, qdd_lim = apply_limiter(p["limiter"], qd_ideal, qd_prev, h, u["q"], p["q_min"], p["q_max"],
                                    p["qd_max"], p["qdd_max"])
    qd_stop, qdd_stop = brake(qd_prev, h, p["qdd_max"])
    qd_cmd = ca.if_else(stopping, qd_stop, qd_lim)
    qdd_cmd = ca.if_else(stopping, qdd_stop, qdd_lim)

    x_next = lay_x.pack({
        "phase": next_phase, "fault": fault, "started": 1,
        "vision_seq_last": u["vision_seq"], "t_vision_seq": t_vision_seq, "t_vision_valid": t_vision_valid,
        "global_seq_last": u["global_seq"], "t_global": t_global, "t_phase": t_phase,
        "t_plan": t_plan, "xi_start": xi_start, "zeta": zeta, "qd_prev": qd_cmd,
        "int_ang": int_ang, "int_lin": int_lin,
        "aborts": aborts_kept, "abort_reason": last_abort_reason,
        "inside_count": ca.if_else(next_phase == Phase.ENTER, inside_count, 0), "best_along": best_along,
        "t_progress": t_progress, "t_seek": t_seek, "singular_vector": singular_vector,
        "entry_path": ca.reshape(path, n * ENTRY_WAYPOINTS, 1), "entry_path_kept": kept,
        "q_home": q_home, "homing": homing, "t_target_moving": t_target_moving, **filter_state,
    })
    y = lay_y.pack({
        "qd_cmd": qd_cmd, "qdd_cmd": qdd_cmd, "q_cmd": u["q"] + qd_cmd * h,
        "ee_twist_cmd": xi_cmd, "ee_twist_est": xi_meas, "phase": next_phase,
        "ee_omega_cmd": xi_cmd[:3], "ee_v_cmd": xi_cmd[3:], "ee_omega_est": xi_meas[:3], "ee_v_est": xi_meas[3:],
        "offset": line.offset, "capture_error": dist_capture, "in_corridor": in_corridor,
        "close_gripper": ca.logic_or(next_phase == Phase.CAPTURE, next_phase == Phase.HOLD),
        "safe_stop": next_phase == Phase.SAFE_STOP, "fault": fault,
        # the attempt under way; the last one when they are used up
        "attempt": aborts_kept + ca.if_else(fault == Fault.ATTEMPTS_EXHAUSTED, 0, 1),
        "abort_reason": last_abort_reason,
        "capture_error_predicted": error_predicted, "reach_left": reach_left,
        "interface_pos_est": p_ET, "interface_vel_est": estimated_point_velocity(p_ET),
    })
    function = ca.Function(name, [x_sym, u_sym, p_sym, t, h_in], [x_next, y],
                           ["x", "u", "p", "t", "h"], ["x_next", "y"], {"cse": True})
    return StepFunction(function, table, lay_u, lay_p, lay_y, lay_x, initial_state(n))
