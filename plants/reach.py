"""Is a capture physically possible at all? Two judges independent of the planner, in the plants'
own terms: where the target is, how the robot and its base move, what touches.

The witness (`capture_possible`, the envelope's "possible" column) flies captures on the kinematic
plant with perfect knowledge: the true poses (no camera), exact kinematics with the base free (its
momentum stays zero, so it recoils and turns as the arm moves), the plant's own contact and capture
checks. Each try moves the arm in joint space to a via configuration (none on the first try; then
sampled about the start: the base's attitude after a motion depends on the path), then by resolved
rates (damped least squares on the generalized Jacobian) to the tracking pose, down the entry line,
and closes the fingers with the handle half-way inside the capture zone. On every leg the EE keeps
the planner's speed bound and turn rate, and the joints their rate limits: a capture that only an EE
faster than the planner's could make (before a tumbling handle turns out of reach) is no witness.
Before a moving target, two more tries take the direct path and hold at the tracking pose first (it
may drift into reach). A try fails on any contact before the capture, on the zone reached only at a
singularity, on the hand-eye camera losing the handle during the entry, on a stall, or when the
run's duration is over; a capture on any try is the witness that a contact-free capture is possible.
It shares nothing with the planner's reach gate (which flies the rest of its own entry ahead from the
estimated poses, without a contact check) but the robot: "no" means "not by any of these paths".

The inverse-kinematics check (`capture_reachable`, `grapple reach`'s placement advice) is quicker and
stricter: is the capture pose itself (within 2 mm and 2 deg) reachable along a straight joint path
from the start, the base reacting on the way, away from a singularity? Damped least squares with the
generalized Jacobian, from several starts, joint limits respected.

The capture pose is the EE origin at the capture point with the capture attitude (the EE's x axis
against the interface's), for the target where it is at time t (coasting from the scenario's initial
pose and velocities).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from plants.config import PlantConfig
from plants.description import describe
from plants.geometry import quat_to_matrix, rpy_to_quat
from plants.kinematic import free_momentum_rows, momentum_base_velocity

POSITION_TOLERANCE_M = 0.002
ANGLE_TOLERANCE_RAD = np.radians(2.0)
PATH_STEP_RAD = 0.05  # the longest joint step of the base-reaction integration
ITERATIONS = 150
# a pose reached only at a singularity cannot be captured (the arm cannot move one way there): the
# smallest singular value of the Jacobian, angular rows weighted by ANGULAR_WEIGHT_M, must be at least
# SINGULAR_MIN_M (the planner's ang_weight, and half its singularity_min: the check is the lenient one)
ANGULAR_WEIGHT_M = 0.3
SINGULAR_MIN_M = 0.01
STALL_ITERATIONS = 10  # a start is given up after this many iterations without a 1 % improvement


def capture_pose(config: PlantConfig, t: float) -> pin.SE3:
    """Where the EE frame must be to capture, with the target coasted for t seconds."""
    robot = describe(config.robot)
    target = pin.buildModelFromUrdf(str(robot.target_urdf))
    data = target.createData()
    pin.framesForwardKinematics(target, data, pin.neutral(target))
    interface_in_target = data.oMf[target.getFrameId(robot.interface_link)]
    R0 = quat_to_matrix(rpy_to_quat(config.target_rpy))
    pose = pin.SE3(pin.exp3(np.asarray(config.target_angular_velocity) * t) @ R0,
                   np.asarray(config.target_position) + np.asarray(config.target_linear_velocity) * t)
    interface = pose * interface_in_target
    turn = pin.SE3(pin.exp3(np.array([0.0, 0.0, np.pi])), np.array([robot.capture_offset, 0.0, 0.0]))
    return interface * turn


@dataclass
class _Robot:
    """The robot at its initial state, and the index sets the check needs."""

    model: pin.Model
    data: pin.Data
    q0: np.ndarray
    arm_q: list[int]
    arm_v: list[int]
    nb: int
    rows: list[int]  # controlled EE twist components, and the free momentum components (same indices)
    ee: int
    plane_height: float
    base_fixed: bool

    @property
    def planar(self) -> bool:
        return len(self.rows) == 3


def _robot(config: PlantConfig) -> _Robot:
    robot = describe(config.robot)
    planar = robot.base_joint == "planar"
    model = pin.buildModelFromUrdf(str(robot.urdf), pin.JointModelPlanar() if planar else pin.JointModelFreeFlyer())
    q = pin.neutral(model)
    R0 = quat_to_matrix(rpy_to_quat(config.base_rpy))
    if planar:
        yaw = np.arctan2(R0[1, 0], R0[0, 0])
        q[:4] = [config.base_position[0], config.base_position[1], np.cos(yaw), np.sin(yaw)]
    else:
        q[:7] = np.concatenate([config.base_position, rpy_to_quat(config.base_rpy)])
    arm_q = [model.joints[model.getJointId(n)].idx_q for n in robot.arm_joints]
    arm_v = [model.joints[model.getJointId(n)].idx_v for n in robot.arm_joints]
    q[arm_q] = robot.initial_q if config.initial_q is None else np.asarray(config.initial_q, float)
    return _Robot(model, model.createData(), q, arm_q, arm_v, model.joints[1].nv, free_momentum_rows(planar),
                  model.getFrameId(robot.ee_link), config.base_position[2] if planar else 0.0, config.base_fixed)


def _moved_to(r: _Robot, arm: np.ndarray) -> np.ndarray:
    """The configuration after the arm moved straight (in joint space) from its start to `arm`, the
    base reacting on the way (midpoint rule, as the kinematic plant integrates it)."""
    q = r.q0.copy()
    if r.base_fixed:
        q[r.arm_q] = arm
        return q
    delta = arm - r.q0[r.arm_q]
    steps = max(1, int(np.ceil(np.max(np.abs(delta)) / PATH_STEP_RAD)))
    v = np.zeros(r.model.nv)
    v[r.arm_v] = delta / steps
    for _ in range(steps):
        v[: r.nb] = momentum_base_velocity(r.model, r.data, q, v, r.nb, r.rows)
        mid = pin.integrate(r.model, q, v / 2)
        v[: r.nb] = momentum_base_velocity(r.model, r.data, mid, v, r.nb, r.rows)
        q = pin.integrate(r.model, q, v)
    q[r.arm_q] = arm  # exact at the end, whatever the rounding on the way
    return q


def _jacobian(r: _Robot, q: np.ndarray) -> np.ndarray:
    """The EE Jacobian (local frame) of the arm joints, with the base's reaction when it floats (the
    generalized Jacobian)."""
    J = pin.computeFrameJacobian(r.model, r.data, q, r.ee, pin.LOCAL)[r.rows]
    if r.base_fixed:
        return J[:, r.arm_v]
    Ag = pin.computeCentroidalMap(r.model, r.data, q)[r.rows]
    return J[:, r.arm_v] - J[:, : r.nb] @ np.linalg.solve(Ag[:, : r.nb], Ag[:, r.arm_v])


def _smallest_singular_value(r: _Robot, J: np.ndarray) -> float:
    """Of the Jacobian with its angular rows weighted by ANGULAR_WEIGHT_M (a pose where it is below
    SINGULAR_MIN_M counts as singular)."""
    weights = np.where(np.arange(len(r.rows)) < (2 if r.planar else 3), 1.0, ANGULAR_WEIGHT_M)
    return float(np.linalg.svd(weights[:, None] * J, compute_uv=False)[-1])


def _damped_rates(J: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Arm rates for a twist of the controlled components, by damped least squares."""
    return J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(len(J)), twist)


def _reaches(r: _Robot, goal: pin.SE3, starts: int, rng: np.random.Generator) -> bool:
    low, high = r.model.lowerPositionLimit[r.arm_q], r.model.upperPositionLimit[r.arm_q]
    goal = pin.SE3(goal.rotation, goal.translation - np.array([0.0, 0.0, r.plane_height]))  # the model's plane is z = 0
    n_pos = 2 if r.planar else 3
    for k in range(starts):
        arm = r.q0[r.arm_q].copy() if k == 0 else rng.uniform(low, high)
        best, best_at = np.inf, 0
        for i in range(ITERATIONS):
            q = _moved_to(r, arm)
            pin.framesForwardKinematics(r.model, r.data, q)
            error = pin.log6(r.data.oMf[r.ee].actInv(goal)).vector[r.rows]
            J = _jacobian(r, q)
            if np.linalg.norm(error[:n_pos]) < POSITION_TOLERANCE_M and np.linalg.norm(error[n_pos:]) < ANGLE_TOLERANCE_RAD:
                if _smallest_singular_value(r, J) >= SINGULAR_MIN_M:
                    return True
                break  # reached, but at a singularity: another start may find another branch
            size = float(np.linalg.norm(error))
            if size < 0.99 * best:
                best, best_at = size, i
            elif i - best_at >= STALL_ITERATIONS:  # stuck (at a joint limit, or at a local minimum)
                break
            step = _damped_rates(J, error)
            arm = np.clip(arm + np.clip(step, -0.3, 0.3), low, high)
    return False


def capture_reachable(config: PlantConfig, t: float = 0.0, starts: int = 8, seed: int = 0) -> bool:
    """True if some arm configuration within the joint limits, reached directly from the start (the
    base recoiling unless it is fixed), puts the EE at the capture pose of time t."""
    return _reaches(_robot(config), capture_pose(config, t), starts, np.random.default_rng(seed))


@dataclass(frozen=True)
class Placement:
    """Where the target of a scenario may go for a capture from the robot's initial configuration."""

    reachable: bool  # the capture pose, as placed, is reachable (at t = 0)
    position: tuple[float, float, float]  # the proposed target position: the given one when it is reachable
    moved_m: float  # how far toward the base the proposal moves the target (0 when reachable; NaN: none found)
    room_m: float  # reachable as placed: how much further out, along the same line, it still is


def placement_advice(config: PlantConfig, max_move_m: float = 0.5, step_m: float = 0.02) -> Placement:
    """Whether the target is in reach as placed, and if not the nearest placement that is, moving it
    horizontally toward the base in `step_m` steps (its attitude kept); if so, how much room there is
    further out. The inverse-kinematics check (capture_reachable): quicker than the envelope's witness,
    and stricter (the capture pose itself, on a straight joint path)."""
    target = np.asarray(config.target_position, dtype=float)
    inward = np.asarray(config.base_position, dtype=float) - target
    inward[2] = 0.0
    inward /= max(np.linalg.norm(inward), 1e-9)

    def reachable(d: float) -> bool:
        return capture_reachable(dataclasses.replace(config, target_position=tuple(target + d * inward)))

    steps = np.arange(step_m, max_move_m + 1e-9, step_m)
    if reachable(0.0):
        room = next((d for d in steps if not reachable(-d)), max_move_m + step_m) - step_m
        return Placement(True, _point(target), 0.0, round(float(room), 3))
    found = next((d for d in steps if reachable(float(d))), None)
    if found is None:
        return Placement(False, _point(target), float("nan"), 0.0)
    return Placement(False, _point(target + found * inward), round(float(found), 3), 0.0)


def _point(p: np.ndarray) -> tuple[float, float, float]:
    return tuple(round(float(x), 4) for x in p)


# ---------------------------------------------------------------- the witness: a capture flown on the kinematic plant
WITNESS_STEP_S = 0.02
WITNESS_GAIN = 1.0  # 1/s: the EE's pose error closed by resolved rates (exact kinematics, true poses)
WITNESS_TURN_RATE = 0.2  # rad/s: the EE's largest turn rate
WITNESS_SETTLE_M, WITNESS_SETTLE_RAD = 0.003, np.radians(2.0)  # at the tracking pose: the entry may begin
WITNESS_VIA_SPREAD_RAD = 0.8  # the sampled via configurations: this far from the start, per joint
WITNESS_STALL_S = 5.0  # a try is given up after this long without getting 1 mm closer to its waypoint
WITNESS_CLOSE_FRACTION = 0.5  # the fingers close with the handle this deep inside the capture zone
# before a moving target, further tries hold at the tracking pose this long before the entry (the
# target may drift into reach), after the tries without a hold
WITNESS_HOLDS_S = (15.0, 30.0)


@dataclass(frozen=True)
class Witness:
    """What the search found: whether some try captured without contact, when, on which try (0: the
    direct path; 0 < k < tries: the k-th sampled via configuration first; then, before a moving
    target, the direct path with each hold of WITNESS_HOLDS_S in turn), and how many tries it took."""

    captured: bool
    time_s: float | None
    path: int | None
    tries: int


def capture_possible(config: PlantConfig, duration_s: float, ee_speed_max: float, tries: int = 6,
                     seed: int = 0) -> bool:
    """Whether some try of the witness captures without contact within duration_s (capture_witness)."""
    return capture_witness(config, duration_s, ee_speed_max, tries, seed).captured


def capture_witness(config: PlantConfig, duration_s: float, ee_speed_max: float, tries: int = 6,
                    seed: int = 0) -> Witness:
    """Fly captures on the kinematic plant with perfect knowledge: the true poses (the camera only has
    to see the handle), exact kinematics with the base free (zero momentum). Each try moves the arm
    in joint space to a via configuration (none on the first: straight from the start; then sampled
    about it), then by resolved rates to the tracking pose, down the entry line into the capture
    zone, and closes the fingers there, the EE within `ee_speed_max` on every leg. Before a moving
    target, further tries take the direct path and hold at the tracking pose first (WITNESS_HOLDS_S: it
    may drift into reach). A try fails as the module says (a contact, a singular pose in the zone, the handle out of view, a stall, duration_s
    over); the first try that captures is the witness."""
    from plants.kinematic import KinematicPlant

    robot = describe(config.robot)
    plant = KinematicPlant()
    rng = np.random.default_rng(seed)
    holds = [0.0] * tries + (list(WITNESS_HOLDS_S) if _target_moves(config) else [])
    try:
        for k, hold_s in enumerate(holds):
            plant.reset(config)
            r = _plant_robot(plant, robot)
            via = None
            if 0 < k < tries:
                start = plant.q[r.arm_q]
                low, high = r.model.lowerPositionLimit[r.arm_q], r.model.upperPositionLimit[r.arm_q]
                via = np.clip(start + rng.uniform(-WITNESS_VIA_SPREAD_RAD, WITNESS_VIA_SPREAD_RAD, start.size), low, high)
            time_s = _fly(plant, r, robot, via, duration_s, ee_speed_max, hold_s)
            if time_s is not None:
                return Witness(True, time_s, k, k + 1)
        return Witness(False, None, None, len(holds))
    finally:
        plant.close()


def _target_moves(config: PlantConfig) -> bool:
    return bool(np.any(config.target_linear_velocity) or np.any(config.target_angular_velocity))


def _plant_robot(plant, robot) -> _Robot:
    """The index sets of the kinematic plant's own model (rebuilt at each reset), for _jacobian."""
    model = plant.model

    def indices(kind: str) -> list[int]:
        return [getattr(model.joints[model.getJointId(n)], kind) for n in robot.arm_joints]

    return _Robot(model, plant.data, plant.q.copy(), indices("idx_q"), indices("idx_v"), model.joints[1].nv,
                  free_momentum_rows(robot.base_joint == "planar"), model.getFrameId(robot.ee_link), 0.0,
                  plant.config.base_fixed)


def _fly(plant, r: _Robot, robot, via: np.ndarray | None, duration_s: float, ee_speed_max: float,
         hold_s: float = 0.0) -> float | None:
    """One try; the capture time, or None. A moving target is followed until the duration is over (it
    may come into reach); before a static one a stall ends the try. At the tracking pose the try holds
    for hold_s before the entry."""
    entry = robot.tracking_offset - robot.capture_offset
    turn = pin.SE3(pin.exp3(np.array([0.0, 0.0, np.pi])), np.array([robot.capture_offset, 0.0, 0.0]))
    stage, best, best_at, closing = ("via" if via is not None else "approach"), np.inf, 0.0, False
    entry_at = np.inf
    moving = _target_moves(plant.config)
    while plant.time < duration_s:
        truth = plant.truth()
        if plant.contact_count > 0:
            return None
        if plant.captured:
            return plant.time
        if stage == "via":
            distance = float(np.max(np.abs(via - truth.q)))
            rates = _within_ee_bounds(r, plant.q, np.clip(2.0 * (via - truth.q), -robot.qd_max, robot.qd_max),
                                      ee_speed_max)
            done = distance < 0.01
        else:
            goal = pin.SE3(truth.interface.rotation, truth.interface.position) * turn
            if stage == "approach" and plant.time >= entry_at:
                stage, best, best_at = "entry", np.inf, plant.time
            if stage == "approach":
                goal = pin.SE3(goal.rotation, goal.translation - goal.rotation[:, 0] * entry)
            error = pin.log6(pin.SE3(truth.ee.rotation, truth.ee.position).actInv(goal)).vector  # [v; w], EE frame
            distance = float(np.linalg.norm(error[:3]))
            done = (stage == "approach" and entry_at == np.inf and distance < WITNESS_SETTLE_M
                    and np.linalg.norm(error[3:]) < WITNESS_SETTLE_RAD)
            # the goal moves with the handle: its velocity, fed forward, in EE coordinates
            to_ee = truth.ee.rotation.T
            follow = np.concatenate([to_ee @ truth.interface.point_velocity(goal.translation),
                                     to_ee @ truth.interface.angular_velocity])
            rates, sigma = _resolved_rates(r, plant.q, robot.qd_max, error, follow, ee_speed_max)
            if stage == "entry" and not plant.sensors.marker_visible(truth):
                return None  # the capture is guided by the hand-eye camera: it must see the handle down the line
            if not closing and stage == "entry" and plant.capture_gap(truth) < WITNESS_CLOSE_FRACTION * robot.capture_radius:
                if sigma < SINGULAR_MIN_M:
                    return None  # in the zone only at a singularity: the arm could not follow the handle there
                closing = True
        if distance < best - 0.001:
            best, best_at = distance, plant.time
        elif plant.time - best_at > WITNESS_STALL_S and not (closing or moving):
            return None  # stuck (at a joint limit, a singularity, out of reach) before a target that stays so
        if done and (stage == "via" or hold_s == 0):
            stage, best, best_at = ("approach" if stage == "via" else "entry"), np.inf, plant.time
        elif done:  # settled at the tracking pose: the entry after the hold (the goal keeps following the handle)
            entry_at = plant.time + hold_s
        plant.command(rates, closing)
        plant.advance(WITNESS_STEP_S)
    return None


def _within_ee_bounds(r: _Robot, q: np.ndarray, rates: np.ndarray, ee_speed_max: float) -> np.ndarray:
    """Joint rates scaled down until the EE they move (the base reacting) keeps its speed bound and turn
    rate, as on the resolved-rate legs: a joint-space leg may not outrun the planner's EE either."""
    twist = _jacobian(r, q) @ rates
    linear = [k for k, row in enumerate(r.rows) if row < 3]
    angular = [k for k, row in enumerate(r.rows) if row >= 3]
    speed, turn = float(np.linalg.norm(twist[linear])), float(np.linalg.norm(twist[angular]))
    return rates * min(1.0, ee_speed_max / max(speed, 1e-12), WITNESS_TURN_RATE / max(turn, 1e-12))


def _resolved_rates(r: _Robot, q: np.ndarray, qd_max: np.ndarray, error: np.ndarray, follow: np.ndarray,
                    ee_speed_max: float) -> tuple[np.ndarray, float]:
    """Arm rates for the goal's own motion (`follow`) and WITNESS_GAIN of the pose error per second,
    within the EE's speed bound and turn rate and the joints' rate limits (damped least squares on the
    generalized Jacobian); and the smallest singular value there."""
    twist = follow + WITNESS_GAIN * error
    twist[:3] *= min(1.0, ee_speed_max / max(float(np.linalg.norm(twist[:3])), 1e-12))
    twist[3:] *= min(1.0, WITNESS_TURN_RATE / max(float(np.linalg.norm(twist[3:])), 1e-12))
    J = _jacobian(r, q)
    rates = _damped_rates(J, twist[r.rows])
    return rates * min(1.0, float(np.min(qd_max / np.maximum(np.abs(rates), 1e-12)))), _smallest_singular_value(r, J)
