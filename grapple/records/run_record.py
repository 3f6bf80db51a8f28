"""Run records: what a run keeps and what it makes of it, for the run folder (grapple.records.run_folder).

During a co-simulation the Recorder keeps cheap per-step values and raw rows at the scenario's record
rate (poses, joints, FMU outputs); everything derived from poses (entry-line offsets, line of sight,
attitudes) is computed over the whole series at the end, with the summary (grapple.records.summary) and its
expectations. StepStatistics, the expectations check and strict JSON serve the HIL bridge too.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from controller.enums import AbortReason, Fault, Phase
from grapple.records.summary import RunSummary
from grapple.spec.scenario import Scenario
from plants.base import Plant, Truth
from plants.geometry import quat_rotations
from plants.readings import Readings

PHASES = tuple(p.name for p in Phase)  # by code: the FMU's phase, fault and abort_reason outputs
ABORT_REASONS = tuple(r.name for r in AbortReason)
FAULTS = tuple(f.name for f in Fault)
ENTER = PHASES.index("ENTER")
GRASP_PHASES = (PHASES.index("CAPTURE"), PHASES.index("HOLD"))  # from the gripper's close command on
TRACK_REACHED_M = 0.02  # the EE origin this close to the true tracking point counts as reached
MOMENTUM_PERIOD_S = 1.0  # momentum is a diagnostic, and costs a full pass over the links: sampled at 1 Hz
WALL_CLOCK_KEYS = ("wall_time_s", "realtime_factor")  # the only summary keys that differ between identical runs
_FRAMES = ("ee", "interface", "target", "base")  # frames whose poses every row keeps (Plant.poses order)


@dataclass
class Progress:
    """What a run tells its progress callback, about every simulated second."""

    sim_time: float
    duration: float
    phase: int


class StepStatistics:
    """The summary's joint-motion maxima and phase sequence over a run's communication steps, fed in
    blocks of consecutive steps (a co-simulation's whole step table at once, a HIL bridge's cycles one
    by one; both paths use this one class): the largest joint-rate ratio, the largest joint-acceleration
    ratio before the gripper's close (the limiter's work) and from it on (the grasp's impulse), the
    largest FMU offset in ENTER, the first fault and the phases in order. `qd_start`: the joint rates
    before the first step, if known (else its acceleration is not counted)."""

    def __init__(self, h: float, qd_max: np.ndarray, qdd_max: np.ndarray, qd_start: np.ndarray | None = None):
        self.h, self.qd_max, self.qdd_max = h, np.asarray(qd_max, float), np.asarray(qdd_max, float)
        self._qd_prev = None if qd_start is None else np.asarray(qd_start, float).copy()
        self._grasping = False
        self.phases: list[int] = []
        self.rate_ratio, self.accel_before, self.accel_after = 0.0, 0.0, None
        self.max_offset_entry: float | None = None  # None until the run enters
        self.fault = 0

    def add(self, qd: np.ndarray, phase: np.ndarray, offset: np.ndarray, fault: np.ndarray) -> None:
        """Steps in order: measured joint rates (a row a step), the FMU's phase, offset and fault."""
        qd, phase = np.atleast_2d(np.asarray(qd, float)), np.asarray(phase).astype(int).ravel()
        offset, fault = np.asarray(offset, float).ravel(), np.asarray(fault).astype(int).ravel()
        if not phase.size:
            return
        for p in phase[np.concatenate([[0], np.flatnonzero(np.diff(phase)) + 1])].tolist():
            if not self.phases or self.phases[-1] != p:
                self.phases.append(p)
        self.rate_ratio = max(self.rate_ratio, float((np.abs(qd) / self.qd_max).max()))
        grasping = self._grasping | np.maximum.accumulate(np.isin(phase, GRASP_PHASES))  # a step's, from its phase on
        before = qd[:-1] if self._qd_prev is None else np.vstack([self._qd_prev[None], qd[:-1]])
        if len(before):
            accel = (np.abs(qd[-len(before):] - before) / self.h / self.qdd_max).max(axis=1)
            late = grasping[-len(before):]  # a step's acceleration counts where the step ends
            if (~late).any():
                self.accel_before = max(self.accel_before, float(accel[~late].max()))
            if late.any():
                self.accel_after = max(self.accel_after or 0.0, float(accel[late].max()))
        self._qd_prev, self._grasping = qd[-1].copy(), bool(grasping[-1])
        entering = phase == ENTER
        if entering.any():
            self.max_offset_entry = max(self.max_offset_entry or 0.0, float(offset[entering].max()))
        if not self.fault and fault.any():
            self.fault = int(fault[fault != 0][0])

    @property
    def accel_ratio(self) -> float:
        return max(self.accel_before, self.accel_after or 0.0)


STEP_COLUMNS = ("t", "phase", "fault", "safe_stop", "vision_valid", "captured", "offset_fmu", "close_gripper", "attempt",
                "abort_reason", "capture_error_fmu")  # then q, qd and qd_cmd of every joint
JOINTS_AT = len(STEP_COLUMNS)  # the step table's first joint column


ROW_SCALARS = ("t", "phase", "fault", "vision_valid", "marker_in_view", "offset_fmu_m", "capture_error_fmu_m",
               "reach_left_fmu_m", "in_corridor", "close_gripper", "safe_stop", "captured", "clearance_m", "contact_steps")
# what a loop hands the row builder at each recorded step (record_rows): the scalars above, then
ROW_INPUTS = (*ROW_SCALARS, *[f"{f}_{part}" for f in (*_FRAMES, "camera") for part in ("position", "quat")],
              "q", "qd", "qd_cmd", "interface_pos_est", "marker_pos_cam", "momentum")


def row_columns(n_joints: int) -> list[str]:
    """The columns of the recorded time series (one row at the record rate), before the derived ones."""
    names = list(ROW_SCALARS)
    for frame in _FRAMES:
        names += [f"{frame}_{a}" for a in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    names += [f"q{i + 1}" for i in range(n_joints)] + [f"qd{i + 1}" for i in range(n_joints)]
    names += [f"qd_cmd{i + 1}" for i in range(n_joints)] + ["interface_estimate_error_m", "interface_sample_error_m"]
    return names + ["P_x", "P_y", "P_z", "L_x", "L_y", "L_z"]


def record_rows(inputs: dict[str, np.ndarray]) -> np.ndarray:
    """The time series' rows (row_columns) from what a loop saw at each recorded step (ROW_INPUTS, as
    arrays over the rows): the one builder both loops feed, the stepped loop row by row (collected) and
    the compiled pair loop in bulk, so a column is made in one place. The filter's interface estimate
    (in the EE frame) and the raw camera sample (in the camera frame) are compared with the truth here."""
    iface = inputs["interface_position"]
    estimate = inputs["ee_position"] + np.einsum("kij,kj->ki", quat_rotations(inputs["ee_quat"]), inputs["interface_pos_est"])
    sample = inputs["camera_position"] + np.einsum("kij,kj->ki", quat_rotations(inputs["camera_quat"]),
                                                   inputs["marker_pos_cam"])
    sample[inputs["vision_valid"] < 0.5] = np.nan
    blocks = [np.column_stack([inputs[c] for c in ROW_SCALARS])]
    blocks += [np.hstack([inputs[f"{f}_position"], inputs[f"{f}_quat"]]) for f in _FRAMES]
    blocks += [inputs["q"], inputs["qd"], inputs["qd_cmd"], np.linalg.norm(estimate - iface, axis=1)[:, None],
               np.linalg.norm(sample - iface, axis=1)[:, None], inputs["momentum"]]
    return np.hstack(blocks).astype(float)


def capture_gaps(ee_position: np.ndarray, ee_rotation: np.ndarray, interface_position: np.ndarray,
                 capture_offset: float) -> np.ndarray:
    """Distance of the handle from the capture point at each row (Plant.capture_gap, over a series)."""
    return np.linalg.norm(ee_position + capture_offset * ee_rotation[:, :, 0] - interface_position, axis=1)


def closing_steps(close_gripper: np.ndarray) -> np.ndarray:
    """The steps at which a close command starts (the gripper output rises; never the first step)."""
    closed = np.asarray(close_gripper) > 0.5
    return np.flatnonzero(closed[1:] & ~closed[:-1]) + 1


def _headings(vectors: np.ndarray) -> np.ndarray:
    """Angles of k x 3 vectors in the world X-Y plane (deg), unwrapped over time."""
    return np.degrees(np.unwrap(np.arctan2(vectors[:, 1], vectors[:, 0])))


@dataclass
class FmuIo:
    """What the planner FMU was given and gave back at every communication step: enough to replay
    the run on a fresh instance of the same FMU (grapple replay)."""

    fmu_file: str  # the FMU's path when the run was made
    fmu_sha256: str  # its content's hash: a replay looks for this file
    step_s: float
    parameters: dict  # as set before initialisation
    inputs: list[tuple[str, int]]  # (name, size), in the column order of input_rows
    outputs: list[tuple[str, int]]
    input_rows: np.ndarray  # one row per step: the inputs as set before the step
    output_rows: np.ndarray  # the outputs after the step

    @classmethod
    def of(cls, fmu, step_s: float, parameters: dict, inputs: list[tuple[str, int]], outputs: list[tuple[str, int]],
           input_rows, output_rows) -> FmuIo:
        """The record of an FMU (a grapple.fmi.fmu.PlannerFmu) run with these inputs and outputs, (name, size)
        each (grapple.fmi.planner_io.PlannerIo's input_variables and output_variables)."""
        from grapple.fmi.fmu import file_sha256

        def table(rows, variables) -> np.ndarray:  # (steps, values), also for a run of no steps
            return np.asarray(rows, float).reshape(-1, sum(size for _, size in variables))

        return cls(str(fmu.path), file_sha256(fmu.path), step_s, parameters, inputs, outputs, table(input_rows, inputs),
                   table(output_rows, outputs))


@dataclass
class RunRecord:
    summary: dict
    series: dict[str, np.ndarray]
    geometry: dict = field(default_factory=dict)  # capture_radius, corridor_L, ... for the figures
    commands: np.ndarray | None = None  # per communication step: qd_cmd..., close_gripper (for replays)
    steps: np.ndarray | None = None  # one row per communication step: STEP_COLUMNS, q, qd, qd_cmd
    samples: list = field(default_factory=list)  # (t, marker_pos_cam, marker_quat_cam) of each valid camera sample
    joint_names: list = field(default_factory=list)
    scenario_raw: dict = field(default_factory=dict)
    fmu_io: FmuIo | None = None
    robot_files: tuple = ()  # the robot's and the target's URDF (run.mcap's robot descriptions, for viewers)
    bus_frames: list = field(default_factory=list)  # a run on FMI-LS-BUS: (t, id, extended, sent by the planner, data)


class Recorder:
    """Collects per-step maxima and a time series of raw rows at the record rate."""

    def __init__(self, scenario: Scenario, plant: Plant, parameters: dict, h: float):
        self.sc, self.plant, self.h = scenario, plant, h
        self.qd_max, self.qdd_max = parameters["qd_max"], parameters["qdd_max"]
        self.q_min, self.q_max = parameters["q_min"], parameters["q_max"]
        self.capture_T, self.tracking_T = parameters["capture_point_T"], parameters["tracking_point_T"]
        self.geometry = {"corridor_L": float(parameters["corridor_L"][0]),
                         "capture_radius": float(parameters["capture_radius"][0]),
                         "camera_in_ee": [*map(float, parameters["cam_pos_ee"]), *map(float, parameters["cam_quat_ee"])]}
        self.every = max(1, int(round(1.0 / (scenario.timing["record_rate_hz"] * h))))
        self.momentum_every = max(1, int(round(MOMENTUM_PERIOD_S / h)))
        self.n = len(plant.truth().q)
        self.rows: list[tuple] = []
        self.steps: list[tuple] = []  # every step: STEP_COLUMNS, then q, qd and qd_cmd (whole arrays)
        # the true handle-to-capture-point gap where each close command starts (asked of the plant then
        # only: the frames it needs cost more than the rest of a step's record)
        self.gaps_at_close: list[float] = []
        self._closing = False
        self.samples: list[tuple] = []  # camera samples as the FMU received them
        self._steps: np.ndarray | None = None  # the whole run at once (load), instead of steps and rows
        self._row_inputs: dict[str, np.ndarray] | None = None
        self._seen_seq = None
        self.k = 0
        self.marker_initially_visible = plant.sensors.marker_visible(plant.truth())
        self.P0, self.L0 = plant.momentum()
        self.planar = plant.robot.base_joint == "planar"

    def step(self, t: float, readings: Readings, out: dict[str, np.ndarray]) -> None:
        """Called at every communication step: a tuple append; the analysis waits for finish()."""
        truth = self.plant.truth()
        close = out["close_gripper"][0]
        # scalars and whole arrays, no unpacking: the plant's arrays are new every step, the FMU's are reused
        self.steps.append((t, out["phase"][0], out["fault"][0], out["safe_stop"][0], readings.vision_valid,
                           truth.captured, out["offset"][0], close, out["attempt"][0], out["abort_reason"][0],
                           out["capture_error"][0], truth.q, truth.qd, out["qd_cmd"].copy()))
        if close > 0.5 and not self._closing and self.k > 0:  # as closing_steps counts them
            self.gaps_at_close.append(self.plant.capture_gap(truth))
        self._closing = close > 0.5
        if readings.vision_seq != self._seen_seq:
            self._seen_seq = readings.vision_seq
            if readings.vision_valid:
                self.samples.append((t, readings.marker_pos_cam.copy(), readings.marker_quat_cam.copy()))
        if self.k % self.every == 0:
            self._row(t, truth, readings, out, int(out["phase"][0]))
        self.k += 1

    def load(self, steps: np.ndarray, row_inputs: dict[str, np.ndarray], samples: list[tuple],
             gaps_at_close: list[float]) -> None:
        """The whole run at once, for a loop that does not call step(): the step table (step_table's
        layout), what record_rows takes at each recorded step (ROW_INPUTS, as arrays), the camera
        samples received and the capture gaps at the close commands (closing_steps)."""
        self._steps, self._row_inputs, self.samples, self.gaps_at_close = steps, row_inputs, samples, gaps_at_close

    def step_table(self) -> np.ndarray:
        """One row per communication step: STEP_COLUMNS, then q, qd and qd_cmd."""
        if self._steps is None:
            self._steps = np.array([(*row[:JOINTS_AT], *row[JOINTS_AT], *row[JOINTS_AT + 1], *row[JOINTS_AT + 2])
                                    for row in self.steps], dtype=float)
        return self._steps

    def _row(self, t: float, truth: Truth, readings: Readings, out: dict, phase: int) -> None:
        """What record_rows takes at this step, in ROW_INPUTS order."""
        plant = self.plant
        momentum = (math.nan,) * 6
        if self.k % self.momentum_every == 0:
            P, L = plant.momentum()
            momentum = (*P, *L)
        poses = plant.poses()  # the plant's own record of its frames (pybullet's, on the physics plants)
        frames = [part for i in range(len(_FRAMES)) for part in (poses[7 * i:7 * i + 3], poses[7 * i + 3:7 * i + 7])]
        self.rows.append((t, phase, out["fault"][0], readings.vision_valid, readings.marker_in_view, out["offset"][0],
                          out["capture_error"][0], out["reach_left"][0], out["in_corridor"][0], out["close_gripper"][0],
                          out["safe_stop"][0], plant.captured, plant.clearance(), plant.contact_count, *frames,
                          truth.camera.position, truth.camera.quat, truth.q, truth.qd, out["qd_cmd"].copy(),
                          out["interface_pos_est"].copy(), readings.marker_pos_cam.copy(), momentum))

    def _series(self) -> dict[str, np.ndarray]:
        names = row_columns(self.n)
        inputs = self._row_inputs
        if inputs is None:
            inputs = {name: np.array([row[i] for row in self.rows], dtype=float) for i, name in enumerate(ROW_INPUTS)}
        a = record_rows(inputs)
        series = {name: a[:, i] for i, name in enumerate(names)}
        pos = {f: a[:, [names.index(f"{f}_{c}") for c in "xyz"]] for f in _FRAMES}
        rot = {f: quat_rotations(a[:, [names.index(f"{f}_{c}") for c in ("qx", "qy", "qz", "qw")]]) for f in _FRAMES}
        capture = pos["interface"] + rot["interface"] @ self.capture_T
        tracking = pos["interface"] + rot["interface"] @ self.tracking_T
        d = capture - tracking
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        rel = pos["ee"] - capture
        offset = np.linalg.norm(rel - np.sum(rel * d, axis=1, keepdims=True) * d, axis=1)
        ee_axis = rot["ee"][:, :, 0]
        series.update({f"capture_point_{c}": capture[:, i] for i, c in enumerate("xyz")})
        series.update({f"tracking_point_{c}": tracking[:, i] for i, c in enumerate("xyz")})
        series.update({
            "offset_m": offset, "tracking_point_distance_m": np.linalg.norm(pos["ee"] - tracking, axis=1),
            "capture_error_m": capture_gaps(pos["ee"], rot["ee"], pos["interface"], self.plant.robot.capture_offset),
            "ee_attitude_deg": _headings(ee_axis), "line_of_sight_deg": _headings(pos["interface"] - pos["ee"]),
            "interface_attitude_deg": _headings(-rot["interface"][:, :, 0]),
        })
        P, L = a[:, -6:-3], a[:, -3:]
        if self.planar:  # the table takes the out-of-plane components
            dP, dL = np.linalg.norm((P - self.P0)[:, :2], axis=1), np.abs((L - self.L0)[:, 2])
        else:
            dP, dL = np.linalg.norm(P - self.P0, axis=1), np.linalg.norm(L - self.L0, axis=1)
        series["momentum_drift_linear"], series["momentum_drift_angular"] = dP, dL
        return series

    def _step_statistics(self) -> dict:
        """Maxima, first times and phase sequence over every communication step."""
        n = self.n
        a = self.step_table()
        t, phase, fault, safe_stop, vision, captured, offset, close, attempt, abort = (a[:, i] for i in range(10))
        q, qd = a[:, JOINTS_AT:JOINTS_AT + n], a[:, JOINTS_AT + n:JOINTS_AT + 2 * n]
        phase = phase.astype(int)
        motion = StepStatistics(self.h, self.qd_max, self.qdd_max)
        motion.add(qd, phase, offset, fault)
        aborted = np.flatnonzero(np.diff(attempt) > 0) + 1

        def first(mask: np.ndarray) -> float | None:
            hits = np.flatnonzero(mask)
            return round(float(t[hits[0]]), 6) if hits.size else None

        return {
            "phases": motion.phases, "rate_ratio": motion.rate_ratio, "accel_ratio": motion.accel_ratio,
            "accel_ratio_before": motion.accel_before, "accel_ratio_after": motion.accel_after,
            "limit_margin": float(min((q - self.q_min).min(), (self.q_max - q).min())),
            "max_offset_entry_fmu": motion.max_offset_entry,
            "t_first_view": first(vision > 0.5), "t_capture": first(captured > 0.5),
            "safe_stop": bool(safe_stop.any()), "fault": motion.fault,
            "commands": a[:, JOINTS_AT + 2 * n:JOINTS_AT + 3 * n], "close_gripper": close,
            "attempts": int(attempt.max()), "aborts": [ABORT_REASONS[int(abort[k])] for k in aborted]
            + ([ABORT_REASONS[int(abort[-1])]] if FAULTS[int(fault[-1])] == "ATTEMPTS_EXHAUSTED" else []),
            "gap_at_close": [round(float(gap), 6) for gap in self.gaps_at_close],
        }

    def finish(self, sim_time: float, wall_time: float, stop_reason: str | None = None) -> RunRecord:
        """The run's record; `stop_reason` says why a run ended before its finish rule (an operator's Ctrl-C)."""
        sc, plant = self.sc, self.plant
        s = self._series()
        st = self._step_statistics()
        entering = s["phase"] == ENTER
        untouched = (s["captured"] == 0) & (s["contact_steps"] == 0) & np.isfinite(s["momentum_drift_linear"])
        reached = np.flatnonzero(s["tracking_point_distance_m"] < TRACK_REACHED_M)
        before_capture = s["captured"] == 0

        def largest(values: np.ndarray, where: np.ndarray) -> float | None:
            return float(values[where].max()) if where.any() else None

        summary = RunSummary(
            scenario=sc.name, plant=sc.plant, robot=sc.robot_name, mode=sc.mode,
            limiter=sc.controller["limiter"], seed=sc.seed, fmi_version=sc.fmi_version,
            captured=bool(plant.captured), contact_before_capture=plant.contact_count > 0,
            time_to_capture_s=st["t_capture"],
            max_offset_in_entry_m=largest(s["offset_m"], entering),
            max_offset_in_entry_fmu_m=st["max_offset_entry_fmu"],
            max_joint_rate_ratio=st["rate_ratio"], max_joint_accel_ratio=st["accel_ratio"],
            max_joint_accel_ratio_before_capture=st["accel_ratio_before"],
            max_joint_accel_ratio_after_capture=st["accel_ratio_after"],
            min_joint_limit_margin_rad=st["limit_margin"],
            safe_stop=st["safe_stop"], fault=st["fault"], final_phase=PHASES[st["phases"][-1]],
            hold_without_capture=PHASES[st["phases"][-1]] == "HOLD" and not plant.captured,
            attempts=st["attempts"], aborts=st["aborts"],
            capture_gap_at_close_m=st["gap_at_close"],
            phases=[PHASES[p] for p in st["phases"]],
            reached_tracking_point=bool(reached.size),
            time_to_tracking_point_s=float(s["t"][reached[0]]) if reached.size else None,
            min_tracking_point_distance_m=float(s["tracking_point_distance_m"].min()),
            marker_initially_visible=bool(self.marker_initially_visible),
            time_marker_first_seen_s=st["t_first_view"],
            min_clearance_before_capture_m=-largest(-s["clearance_m"], before_capture) if before_capture.any() else None,
            contact_steps=plant.contact_count,
            momentum_drift_linear=largest(s["momentum_drift_linear"], untouched),
            momentum_drift_angular=largest(s["momentum_drift_angular"], untouched),
            camera={k: int(v) for k, v in vars(plant.sensors.counters).items()},
            sim_time_s=round(sim_time, 9), wall_time_s=wall_time,
            realtime_factor=sim_time / wall_time if wall_time > 0 else None,
            stop_reason=stop_reason,
        ).to_dict()
        summary["expectations"] = check_expectations(sc.expect, summary)
        commands = np.column_stack([st["commands"], st["close_gripper"]])
        return RunRecord(summary, s, self.geometry, commands, self.step_table(), self.samples, list(plant.robot.arm_joints),
                         sc.raw, robot_files=(plant.robot.urdf, plant.robot.target_urdf))


def check_expectations(expect: dict, summary: dict) -> dict:
    """Each [expect] key with the value found and whether it holds; a key this kind of run does not
    measure (a HIL bridge has no ground-truth path) is listed with ok = None and does not fail."""
    results = {}
    for key, wanted in expect.items():
        if summary.get(key) is None:  # a key this path does not measure (docs/run_summary.md)
            results[key] = {"expected": wanted, "found": None, "ok": None}
            continue
        found = summary[key]
        ok = found <= wanted if key in UPPER_BOUND_EXPECTATIONS else found == wanted
        results[key] = {"expected": wanted, "found": found, "ok": bool(ok)}
    return results


UPPER_BOUND_EXPECTATIONS = ("max_offset_in_entry_m",)  # [expect] keys that hold when found <= expected


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {value!r}")


def _strict(value):
    """The value with every non-finite float as None: JSON has no NaN."""
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_strict(v) for v in value]
    if isinstance(value, np.generic | np.ndarray):
        return _strict(_json_default(value))
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def dump_json(value, indent: int = 2) -> str:
    """Strict JSON (null for NaN and infinities), one trailing newline."""
    return json.dumps(_strict(value), indent=indent, allow_nan=False) + "\n"
