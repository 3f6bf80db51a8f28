"""The capture you can trust: the margin-checked capture decision, grasp confirmation with retreat and
retry, entry supervision (each abort reason), the target-state filter, input plausibility and the
limiters' bounds from the first step. Step-function tests evaluate the CasADi function itself; run
tests go through the real FMU and the kinematic plant."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from controller.kinematics import ee_jacobians
from controller.limiter import apply_limiter
from controller.step import _way_home_clearance
from controller.target_filter import STATE_FIELDS, target_filter
from controller.variables import Fault, Phase
from fmu_build.builder import load_spec_robot, robot_spec
from grapple.cosim.master import CoSimulation
from grapple.fmi.fmu import PlannerFmu
from grapple.spec.scenario import parse_scenario
from plants.config import PlantConfig
from plants.geometry import matrix_to_quat, quat_to_matrix
from plants.reach import _moved_to, _robot

SCENARIOS = Path(__file__).resolve().parents[1] / "hil_scenarios"


def _raw(name: str) -> dict:
    with open(SCENARIOS / f"{name}.toml", "rb") as f:
        return tomllib.load(f)


def _run_kinematic(fmus, name: str, edit) -> dict:
    raw = copy.deepcopy(_raw(name))
    raw["scenario"].update(plant="kinematic", robot="rig")
    edit(raw)
    scenario = parse_scenario(raw)
    with CoSimulation(scenario, fmus[("rig", 3)]) as cosim:
        return cosim.run().summary


def _parameters(raw: dict, **values) -> None:
    raw.setdefault("controller", {}).setdefault("parameters", {}).update(values)


# ---------------------------------------------------------------- step function: the capture decision
class StepDriver:
    """Evaluates the step function of a robot on hand-made inputs (the EE still unless qd says otherwise)."""

    def __init__(self, step, **params):
        self.step = step
        self.u = np.concatenate([np.array(v.start) for v in step.table if v.causality == "input"])
        self.p = np.concatenate([np.array(v.start) for v in step.table if v.causality == "parameter"])
        for name, value in params.items():
            self.p[step.params.slices[name]] = value
        self.x = step.x0.copy()
        self.t = 0.0

    def set(self, **inputs) -> None:
        for name, value in inputs.items():
            self.u[self.step.inputs.slices[name]] = value

    def param(self, name: str) -> np.ndarray:
        return self.p[self.step.params.slices[name]]

    def advance(self, h: float = 0.02) -> dict[str, np.ndarray]:
        x, y = self.step.function(self.x, self.u, self.p, self.t, h)
        self.x = np.array(x).ravel()
        self.t += h
        y = np.array(y).ravel()
        return {name: y[s] for name, s in self.step.outputs.slices.items()}

    def enter(self) -> None:
        """Put the state in ENTER (as if the tracking point had been held)."""
        s = self.step.state.slices
        self.x[s["phase"]] = Phase.ENTER
        self.x[s["t_phase"]] = self.t
        self.x[s["t_progress"]] = self.t
        self.x[s["best_along"]] = 1.0

    def place_capture_point(self, gap: np.ndarray) -> None:
        """Marker inputs that put the capture point at `gap` (EE frame) from the EE origin, the EE in the
        capture attitude."""
        R_cap_T = quat_to_matrix(self.param("capture_quat_T"))
        R_ET = R_cap_T.T  # the EE has the capture attitude
        p_ET = gap - R_ET @ self.param("capture_point_T")
        A = quat_to_matrix(self.param("cam_quat_ee"))
        P = self.param("cam_pos_ee")
        self.set(marker_pos_cam=A.T @ (p_ET - P), marker_quat_cam=matrix_to_quat(A.T @ R_ET))

    def sample(self, seq: int) -> None:
        self.set(vision_valid=1, vision_seq=seq)


def _closes(driver: StepDriver, samples: int = 8) -> bool:
    for k in range(samples * 5):
        if k % 5 == 0:
            driver.sample(k // 5 + 1)
        y = driver.advance()
        if y["close_gripper"][0] > 0.5:
            return True
    return False


@pytest.mark.parametrize(("fraction", "closes"), [(1.03, False), (0.95, True)])
def test_capture_only_inside_the_margin(steps, fraction, closes):
    d = StepDriver(steps["rig"], target_filter=0)
    d.set(q=[0.9, -1.5, 0.4])
    radius, margin = d.param("capture_radius")[0], d.param("capture_margin")[0]
    d.place_capture_point(np.array([fraction * margin * radius, 0, 0]))
    d.enter()
    assert _closes(d) is closes


def test_capture_needs_consecutive_samples(steps):
    d = StepDriver(steps["rig"], target_filter=0)
    d.set(q=[0.9, -1.5, 0.4])
    radius, margin = d.param("capture_radius")[0], d.param("capture_margin")[0]
    d.enter()
    inside, outside = np.array([0.9 * margin * radius, 0, 0]), np.array([1.2 * margin * radius, 0, 0])
    needed = int(d.param("capture_samples")[0])
    seq = 0
    for k in range(40):  # inside on every other sample: never enough in a row
        if k % 5 == 0:
            seq += 1
            d.place_capture_point(inside if seq % 2 else outside)
            d.sample(seq)
        assert d.advance()["close_gripper"][0] == 0
    for _ in range(needed):
        seq += 1
        d.place_capture_point(inside)
        d.sample(seq)
        y = d.advance()
    assert y["close_gripper"][0] == 1


@pytest.mark.parametrize(("filtered", "latency", "fraction", "closes"), [
    (0, 0.0, 1.05, False), (0, 0.15, 1.05, True),  # raw samples
    (1, 0.15, 1.05, True), (1, 0.15, 1.5, False),  # the filter's estimate, predicted to now
])
def test_latency_compensated_decision(steps, filtered, latency, fraction, closes):
    """The EE moves toward the capture point at 8 mm/s; a sample 5 % outside the margin is, after a
    150 ms latency, well inside it: the compensated decision closes, the uncompensated one does not.
    Through the filter too (its estimate is of now: latency plus the time since the sample), and a
    sample beyond what those explain (50 % out) never closes."""
    d = StepDriver(steps["rig"], target_filter=filtered, vision_latency=latency)
    d.set(q=[0.9, -1.5, 0.4], qd=[0.0, 0.0, 0.0])
    probe = StepDriver(steps["rig"])
    probe.set(q=[0.9, -1.5, 0.4], qd=[0.01, 0.0, 0.0])
    v_ee = probe.advance()["ee_twist_est"][3:]
    direction = v_ee / np.linalg.norm(v_ee)
    d.set(qd=[0.01 * 0.008 / np.linalg.norm(v_ee), 0.0, 0.0])
    radius, margin = d.param("capture_radius")[0], d.param("capture_margin")[0]
    d.place_capture_point(fraction * margin * radius * direction)
    d.enter()
    assert _closes(d) is closes


# ---------------------------------------------------------------- the target-state filter
def _filter_function():
    fields = dict(STATE_FIELDS)
    syms = {name: ca.SX.sym(name, size) for name, size in fields.items()}
    t, sample, tw, t_last = ca.SX.sym("t"), ca.SX.sym("sample"), ca.SX.sym("tw"), ca.SX.sym("t_last")
    z_pos, z_rot, z_vel, z_w, v_ee = (ca.SX.sym(n, *s) for n, s in
                                      (("zp", (3, 1)), ("zr", (3, 3)), ("zv", (3, 1)), ("zw", (3, 1)), ("vee", (3, 1))))
    p = {"vision_latency": 0.02, "filter_alpha": 0.2, "filter_twist_weight": 0.3}
    est, new = target_filter(syms, t, sample > 0.5, z_pos, z_rot, tw > 0.5, z_vel, z_w, v_ee, t_last, p)
    x = ca.vertcat(*syms.values())
    x_next = ca.vertcat(*[new[n] for n in fields])
    return ca.Function("f", [x, t, sample, z_pos, z_rot, tw, z_vel, z_w, v_ee, t_last],
                       [x_next, est.rel_pos, est.velocity]), fields


def test_filter_tracks_a_constant_velocity_target_and_coasts_through_dropout():
    f, fields = _filter_function()
    x = np.zeros(sum(fields.values()))
    rng = np.random.default_rng(3)
    velocity = np.array([0.004, -0.003, 0.002])  # m/s, the target relative to a still EE
    start = np.array([0.3, 0.05, -0.02])
    sigma, latency, h = 0.0005, 0.02, 0.02
    t_last, errors, coast_errors = 0.0, [], []
    for k in range(1500):  # 30 s, samples at 10 Hz, a 1 s dropout at 20 s
        t = k * h
        dropout = 20.0 <= t < 21.0
        sample = k % 5 == 0 and not dropout
        z = start + velocity * (t - latency) + rng.normal(0, sigma, 3)  # taken `latency` before delivery
        out = f(x, t, sample, z, np.eye(3), 0, np.zeros(3), np.zeros(3), np.zeros(3), t_last)
        x, rel, vel = (np.array(o).ravel() for o in out)
        if sample:
            t_last = t
        error = np.linalg.norm(rel - (start + velocity * t))
        if t > 10 and not dropout:
            errors.append(error)
        if dropout:
            coast_errors.append(error)
    assert np.sqrt(np.mean(np.square(errors))) < 0.6 * sigma * np.sqrt(3)  # smoother than one sample
    assert np.linalg.norm(vel - velocity) < 0.001
    assert max(coast_errors) < 0.0015  # the prediction carries it through a second without samples


# ---------------------------------------------------------------- grasp confirmation, retreat, retry
def test_no_confirmation_opens_retreats_retries_then_safe_stops(fmus):
    s = _run_kinematic(fmus, "paper_exp3_capture_static",
                       lambda raw: raw.setdefault("faults", []).append({"kind": "grasp_miss", "end_s": 200.0}))
    assert not s["captured"] and s["final_phase"] == "SAFE_STOP" and s["fault"] == Fault.ATTEMPTS_EXHAUSTED
    assert s["aborts"] == ["GRASP_TIMEOUT"] * 3 and s["attempts"] == 3
    assert "HOLD" not in s["phases"] and s["phases"].count("RETREAT") == 2
    assert len(s["capture_gap_at_close_m"]) == 3  # the fingers opened between attempts and closed again


def test_a_missed_grasp_is_retried_and_captures(fmus):
    nominal = _run_kinematic(fmus, "paper_exp3_capture_static", lambda raw: None)["time_to_capture_s"]
    miss = {"kind": "grasp_miss", "end_s": nominal + 1.0}  # the first close finds nothing to hold
    s = _run_kinematic(fmus, "paper_exp3_capture_static", lambda raw: raw.setdefault("faults", []).append(miss))
    assert s["captured"] and s["final_phase"] == "HOLD"
    assert s["aborts"] == ["GRASP_TIMEOUT"] and s["attempts"] == 2
    assert s["phases"][-5:] == ["RETREAT", "TRACK", "ENTER", "CAPTURE", "HOLD"]


# ---------------------------------------------------------------- entry supervision: each abort reason
def _far_target(raw):
    # 13 cm further out: out of reach (plants/reach.py's witness finds no capture there either; at 10 cm it
    # does, and so does the planner since its reach gate flies the entry ahead)
    raw["target"]["position"] = [1.60, 0.05, 0.2]


@pytest.mark.parametrize(("reason", "every_attempt", "edit"), [
    ("OUT_OF_REACH", True, _far_target),
    ("SINGULAR", True, lambda raw: _parameters(raw, singularity_min=0.5)),
    # a 1 mm bound: most entries break it, but one that stays closer to the line may capture
    ("OFFSET", False, lambda raw: _parameters(raw, offset_abort_factor=0.05)),
    ("NO_PROGRESS", True, lambda raw: _parameters(raw, entry_progress_step=0.5)),
])
def test_each_abort_reason_retreats_and_ends_in_its_safe_stop(fmus, reason, every_attempt, edit):
    s = _run_kinematic(fmus, "paper_exp3_capture_static", edit)
    assert s["aborts"] and set(s["aborts"]) == {reason}, s["aborts"]
    assert "RETREAT" in s["phases"] and not s["contact_before_capture"] and not s["hold_without_capture"]
    if every_attempt or not s["captured"]:
        assert len(s["aborts"]) == 3 and not s["captured"]
        assert s["fault"] == Fault.ATTEMPTS_EXHAUSTED and s["final_phase"] == "SAFE_STOP"
    else:
        assert s["final_phase"] == "HOLD"
    assert s["max_joint_accel_ratio"] <= 1.0 + 1e-6  # braked within the limits


def test_a_target_drifting_into_reach_is_waited_for_at_the_tracking_point(fmus):
    """10 cm beyond reach, drifting in at 3.6 mm/s: TRACK holds until the rest of the entry, flown
    ahead with the target's estimated drift, ends inside the reach; then the entry captures, or, where
    the arm straightens short of the close zone (the drift is also sideways, and the estimate is
    first-order), aborts OUT_OF_REACH and a later one captures. (Holding longer than seek_timeout
    aborts OUT_OF_REACH and waits again.)"""
    raw = copy.deepcopy(_raw("paper_exp4_moving_target"))
    raw["scenario"].update(plant="kinematic", robot="rig", duration_s=90.0)
    raw["target"]["position"] = [1.57, 0.15, 0.2]
    with CoSimulation(parse_scenario(raw), fmus[("rig", 3)]) as cosim:
        record = cosim.run()
    s, t, phase = record.summary, np.asarray(record.series["t"]), np.asarray(record.series["phase"])
    assert s["captured"] and s["final_phase"] == "HOLD" and not s["contact_before_capture"], s["aborts"]
    assert set(s["aborts"]) <= {"OUT_OF_REACH"} and len(s["aborts"]) < 3, s["phases"]
    tracking, entering = t[np.argmax(phase == Phase.TRACK)], t[np.argmax(phase == Phase.ENTER)]
    assert entering - tracking > 5.0, (tracking, entering)  # held well past track_settle_time (1 s): a wait


def test_an_entry_aborted_at_the_arms_stretch_backs_out_along_its_own_path(fmus):
    """Experiment 4's target 15 cm further out, drifting in: the first entry straightens the arm short
    of the close zone and aborts OUT_OF_REACH there. The retreat retraces the entry's joint path; the
    Cartesian retreat it replaces swung the EE sideways into the handle from that pose (the Jacobian
    has lost the way back along the line at the stretch: 40 contact steps). A later entry captures."""
    raw = copy.deepcopy(_raw("paper_exp4_moving_target"))
    raw["scenario"].update(plant="kinematic", robot="rig", duration_s=90.0)
    raw["target"]["position"] = [1.62, 0.0, 0.2]
    with CoSimulation(parse_scenario(raw), fmus[("rig", 3)]) as cosim:
        record = cosim.run()
    s, series = record.summary, record.series
    phase, clearance = np.asarray(series["phase"]), np.asarray(series["clearance_m"])
    after_entry = np.cumsum(phase == Phase.ENTER) > 0
    assert s["captured"] and not s["contact_before_capture"], (s["aborts"], s["phases"])
    assert "OUT_OF_REACH" in s["aborts"] and s["phases"].index("RETREAT") > s["phases"].index("ENTER"), s["phases"]
    retreating = (phase == Phase.RETREAT) & after_entry
    assert retreating.any() and clearance[retreating].min() > 0.005, clearance[retreating].min()


def test_a_retreat_backs_out_without_a_limit_cycle_at_a_waypoint(fmus):
    """The space robot's tumbling target with 3x camera noise and the prediction gain at 1 (10x): entries
    abort NO_PROGRESS at the handle. The retreat backed toward its next waypoint at full rate, the
    limiter's braking ran the wrist past the waypoint's window and back, again and again: the EE stayed
    at the handle for 11 s and the tumbling handle ran into the fingers (contacts in 2 of 3 seeds). Each
    joint now approaches a waypoint no faster than it can brake to rest there: no contact, and every
    retreat reaches its tracking point."""
    raw = copy.deepcopy(_raw("space_tumbling_target"))
    raw["scenario"].update(plant="kinematic", robot="space", seed=1)
    _parameters(raw, k_predict=1.0)
    raw["sensors"]["hand_eye"].update(position_noise_m=0.0015, angle_noise_rad=0.006, velocity_noise_m_s=0.0015,
                                      omega_noise_rad_s=0.006)
    with CoSimulation(parse_scenario(raw), fmus[("space", 3)]) as cosim:
        record = cosim.run()
    s = record.summary
    assert not s["contact_before_capture"], s["phases"]
    retreats = s["phases"].count("RETREAT")
    assert retreats >= 2 and s["phases"].count("TRACK") >= retreats + 1, s["phases"]  # each retreat ended at the tracking point


def _placed(position, yaw_deg=180.0):
    def edit(raw):
        raw["target"].update(position=list(position), rpy_deg=[0.0, 0.0, yaw_deg])
    return edit


@pytest.mark.parametrize(("position", "yaw_deg"), [((1.52, 0.22, 0.2), 180.0), ((1.47, 0.15, 0.2), 165.0)])
def test_a_standing_target_out_of_reach_is_tried_again_from_home_and_captured(fmus, position, yaw_deg):
    """Experiment 3's target 7 cm to +y and 5 cm out, or yawed -15 deg: from where the first approach
    leaves the base (turned by the arm's swing), the capture point is out of reach, and a retry from
    the tracking point finds it just as far (the planner used to give up there: ATTEMPTS_EXHAUSTED).
    The retreat goes home instead, the stretched arm swinging back first; the loop turns the base,
    and a later attempt captures, without contact."""
    s = _run_kinematic(fmus, "paper_exp3_capture_static", _placed(position, yaw_deg))
    assert s["captured"] and s["final_phase"] == "HOLD", (s["aborts"], s["phases"])
    assert not s["contact_before_capture"] and not s["hold_without_capture"]
    assert s["aborts"][0] == "OUT_OF_REACH" and set(s["aborts"]) == {"OUT_OF_REACH"}
    first_retreat = s["phases"].index("RETREAT")
    assert s["phases"][first_retreat + 1] == "SEARCH", s["phases"]  # back home, looking for the handle again


def test_the_way_home_is_not_taken_where_the_ee_would_pass_the_handle(fmus):
    """Yawed -20 deg, the handle faces off the robot's side: every way home from the tracking point
    would bring the EE within 0.6 of its standoff from the handle, so the retreat ends at the tracking
    point (as it did before there was a way home), and the attempts run out there without contact."""
    s = _run_kinematic(fmus, "paper_exp3_capture_static", _placed((1.47, 0.15, 0.2), 160.0))
    assert not s["captured"] and s["fault"] == Fault.ATTEMPTS_EXHAUSTED and not s["contact_before_capture"]
    assert s["aborts"] == ["OUT_OF_REACH"] * 3 and "SEARCH" not in s["phases"][1:], s["phases"]


def test_the_way_home_is_flown_ahead_with_the_bases_reaction():
    """_way_home_clearance against pinocchio: the EE's least distance from a point on a joint path
    (the first joint swung, then every joint straight on) with the floating base reacting, as the
    kinematic plant integrates it (plants/reach.py's straight joint moves)."""
    robot = load_spec_robot(robot_spec("rig"))
    q, home, handle = ca.SX.sym("q", 3), ca.SX.sym("home", 3), ca.SX.sym("handle", 3)
    swung = ca.vertcat(home[0], q[1:])
    clearance = _way_home_clearance(robot, ee_jacobians(robot, q), q, [swung, home], handle, {"base_fixed": ca.SX(0)})
    predicted = ca.Function("clearance", [q, home, handle], [clearance])
    rng = np.random.default_rng(7)
    for _ in range(4):
        start, end = rng.uniform(-1.5, 1.5, 3), rng.uniform(-1.5, 1.5, 3)
        arm = _robot(PlantConfig(robot="rig", initial_q=tuple(start)))
        pin.framesForwardKinematics(arm.model, arm.data, arm.q0)
        ee = arm.data.oMf[arm.ee].copy()  # oMf is updated in place by each forward kinematics
        path, here = [], start
        for leg in (np.array([end[0], *start[1:]]), end):
            for k in range(1, 41):  # far finer than HOME_STEPS: the prediction's sampling is under test too
                q_k = _moved_to(arm, here + (leg - here) * k / 40)
                pin.framesForwardKinematics(arm.model, arm.data, q_k)
                path.append(arm.data.oMf[arm.ee].translation.copy())
            arm.q0, here = q_k, leg
        point = path[50] + np.array([0.06, -0.04, 0.0])  # a handle 7 cm off the EE's way, a quarter into the second leg
        closest = min(np.linalg.norm(point - ee.translation), *(np.linalg.norm(point - p) for p in path))
        got = float(predicted(start, end, ee.rotation.T @ (point - ee.translation)))
        assert abs(got - closest) < 0.01, (got, closest)


# ---------------------------------------------------------------- bad input and limiter bounds
@pytest.mark.parametrize("version", [2, 3])
def test_huge_finite_input_is_a_fault_not_an_error(fmus, version):
    with PlannerFmu(fmus[("rig", version)]) as fmu:
        fmu.initialize(0.0, {})
        fmu.set({"vision_valid": True, "vision_seq": 1, "marker_pos_cam": [1e200, 0, 0.3]})
        assert fmu.fast_step(0.01) == 1  # warning, not error
        out = fmu.get(["fault", "phase", "qd_cmd"])
        assert out["fault"][0] == Fault.IMPLAUSIBLE_INPUT and out["phase"][0] == Phase.SAFE_STOP
        assert np.all(np.isfinite(out["qd_cmd"]))


def _limiter(policy, n, h):
    v0, v, q = ca.SX.sym("v0", n), ca.SX.sym("v", n), ca.SX.sym("q", n)
    vn, a = apply_limiter(policy, v0, v, h, q, -np.ones(n), np.ones(n), 0.5 * np.ones(n), np.ones(n))
    return ca.Function("lim", [v0, v, q], [vn, a])


@pytest.mark.parametrize("policy", [1, 2])
@pytest.mark.parametrize("h", [0.01, 1e-12])
def test_strict_and_direction_limiters_hold_from_any_state(policy, h):
    """Random states, including positions past their limits: the command never exceeds qd_max, never
    changes by more than qdd_max h (the previous command within its limits, as the FMU keeps it)."""
    n = 3
    f = _limiter(policy, n, h)
    rng = np.random.default_rng(policy)
    for _ in range(2000):
        v = rng.uniform(-0.5, 0.5, n)
        q = rng.uniform(-1.5, 1.5, n)
        v0 = rng.normal(scale=1.0, size=n)
        vn, _ = (np.array(o).ravel() for o in f(v0, v, q))
        assert np.all(np.abs(vn) <= 0.5 + 1e-12)
        assert np.all(np.abs(vn - v) <= 1.0 * h * (1 + 1e-9) + 1e-15)


def test_first_step_starts_from_the_measured_rate_within_limits(steps):
    d = StepDriver(steps["rig"], limiter=1)
    d.set(q=[0.9, -1.5, 0.4], qd=[3.2, 0.0, -3.2])
    y = d.advance(0.01)
    qd_max, qdd_max = d.param("qd_max"), d.param("qdd_max")
    assert np.all(np.abs(y["qd_cmd"]) <= qd_max + 1e-12)
    assert np.all(np.abs(y["qd_cmd"] - np.clip([3.2, 0, -3.2], -qd_max, qd_max)) <= qdd_max * 0.01 + 1e-12)


def test_the_corridor_switch_holds_the_advance_until_the_ee_is_back_inside(fmus):
    from grapple.spec.scenario import load_scenario

    scenario = load_scenario(SCENARIOS / "corridor_switch_entry.toml")
    with CoSimulation(scenario, fmus[("rig", scenario.fmi_version)]) as cosim:
        record = cosim.run()
    s, series = record.summary, record.series
    assert all(e["ok"] for e in s["expectations"].values()), s["expectations"]
    entering = np.flatnonzero(series["phase"] == Phase.ENTER)
    corridor_L = record.geometry["corridor_L"]
    assert series["offset_fmu_m"][entering[0]] > corridor_L and series["in_corridor"][entering[0]] == 0
    assert s["captured"] and not s["contact_before_capture"]
