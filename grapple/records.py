"""Run records: what the master keeps during a run, and the run folder it writes.

A run folder holds summary.json (the keys of DESIGN.md plus more), timeseries.csv at the
scenario's record rate, the figures (grapple.figures) and report.md.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from grapple.scenario import Scenario
from plants.base import Plant, Truth
from plants.sensors import Readings

PHASES = ("SEARCH", "APPROACH", "TRACK", "ENTER", "CAPTURE", "HOLD", "SAFE_STOP")
ENTER = 3
TRACK_REACHED_M = 0.02  # the EE origin this close to the true tracking point counts as reached
WALL_CLOCK_KEYS = ("wall_time_s", "realtime_factor")  # the only summary keys that differ between identical runs


def heading(v: np.ndarray) -> float:
    """Angle of a vector in the world X-Y plane (deg)."""
    return math.degrees(math.atan2(v[1], v[0]))


def entry_geometry(truth: Truth, capture_T: np.ndarray, tracking_T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True capture and tracking points in world coordinates."""
    R, p = truth.interface.rotation, truth.interface.position
    return p + R @ capture_T, p + R @ tracking_T


def line_offset(point: np.ndarray, capture: np.ndarray, tracking: np.ndarray) -> float:
    d = capture - tracking
    d = d / np.linalg.norm(d)
    rel = point - capture
    return float(np.linalg.norm(rel - (rel @ d) * d))


@dataclass
class RunRecord:
    summary: dict
    series: dict[str, np.ndarray]
    geometry: dict = field(default_factory=dict)  # capture_radius, corridor_L, ... for the figures


class Recorder:
    """Collects per-step maxima and a decimated time series."""

    def __init__(self, scenario: Scenario, plant: Plant, parameters: dict, h: float):
        self.sc, self.plant, self.h = scenario, plant, h
        self.qd_max, self.qdd_max = parameters["qd_max"], parameters["qdd_max"]
        self.q_min, self.q_max = parameters["q_min"], parameters["q_max"]
        self.capture_T, self.tracking_T = parameters["capture_point_T"], parameters["tracking_point_T"]
        self.geometry = {"corridor_L": float(parameters["corridor_L"][0]),
                         "capture_radius": float(parameters["capture_radius"][0])}
        self.every = max(1, int(round(1.0 / (scenario.timing["record_rate_hz"] * h))))
        self.rows: list[dict] = []
        self.k = 0
        self.qd_prev: np.ndarray | None = None
        self.rate_ratio = self.accel_ratio = 0.0
        self.limit_margin = math.inf
        self.max_offset_entry = self.max_offset_entry_fmu = 0.0
        self.t_capture = self.t_track = self.t_first_view = None
        self.min_track_distance = math.inf
        self.safe_stop, self.fault = False, 0
        self.phases_seen: list[int] = []
        self.min_clearance = math.inf
        truth = plant.truth()
        self.marker_initially_visible = plant.sensors.marker_visible(truth)
        self.P0, self.L0 = plant.momentum()
        self.dP = self.dL = 0.0
        self.planar = plant.robot.base_joint == "planar"
        self.contact_steps_at_first = None

    def step(self, t: float, readings: Readings, out: dict[str, np.ndarray]) -> None:
        plant = self.plant
        truth = plant.truth()
        phase = int(out["phase"][0])
        if not self.phases_seen or self.phases_seen[-1] != phase:
            self.phases_seen.append(phase)
        qd = truth.qd
        self.rate_ratio = max(self.rate_ratio, float(np.max(np.abs(qd) / self.qd_max)))
        if self.qd_prev is not None:
            self.accel_ratio = max(self.accel_ratio, float(np.max(np.abs(qd - self.qd_prev) / self.h / self.qdd_max)))
        self.qd_prev = qd.copy()
        self.limit_margin = min(self.limit_margin, float(np.min(np.minimum(truth.q - self.q_min, self.q_max - truth.q))))
        capture, tracking = entry_geometry(truth, self.capture_T, self.tracking_T)
        offset = line_offset(truth.ee.position, capture, tracking)
        track_distance = float(np.linalg.norm(truth.ee.position - tracking))
        if phase == ENTER:
            self.max_offset_entry = max(self.max_offset_entry, offset)
            self.max_offset_entry_fmu = max(self.max_offset_entry_fmu, float(out["offset"][0]))
        if phase < ENTER or self.t_track is None:
            self.min_track_distance = min(self.min_track_distance, track_distance)
        if self.t_track is None and track_distance < TRACK_REACHED_M:
            self.t_track = t
        if self.t_first_view is None and readings.vision_valid:
            self.t_first_view = t
        if self.t_capture is None and plant.captured:
            self.t_capture = t
        if bool(out["safe_stop"][0]):
            self.safe_stop = True
        self.fault = max(self.fault, int(out["fault"][0])) if self.fault == 0 else self.fault
        if self.k % self.every == 0:
            self._row(t, truth, readings, out, phase, offset, capture, tracking)
        self.k += 1

    def _row(self, t, truth: Truth, readings: Readings, out, phase, offset, capture, tracking) -> None:
        plant = self.plant
        P, L = plant.momentum()
        if self.planar:
            dP, dL = float(np.linalg.norm((P - self.P0)[:2])), float(abs((L - self.L0)[2]))
        else:
            dP, dL = float(np.linalg.norm(P - self.P0)), float(np.linalg.norm(L - self.L0))
        if not plant.captured and plant.contact_count == 0:
            self.dP, self.dL = max(self.dP, dP), max(self.dL, dL)
        clearance = plant.clearance()
        if not plant.captured:
            self.min_clearance = min(self.min_clearance, clearance)
        ee, iface = truth.ee, truth.interface
        row = {"t": t, "phase": phase, "fault": int(out["fault"][0]), "vision_valid": int(readings.vision_valid),
               "marker_in_view": int(readings.marker_in_view), "vision_seq": readings.vision_seq}
        for name, vec in (("ee", ee.position), ("interface", iface.position), ("target", truth.target.position),
                          ("base", truth.base.position), ("capture_point", capture), ("tracking_point", tracking)):
            row.update({f"{name}_{a}": float(v) for a, v in zip("xyz", vec, strict=True)})
        row.update({f"q{i + 1}": float(v) for i, v in enumerate(truth.q)})
        row.update({f"qd{i + 1}": float(v) for i, v in enumerate(truth.qd)})
        row.update({f"qd_cmd{i + 1}": float(v) for i, v in enumerate(out["qd_cmd"])})
        los = iface.position - ee.position
        row.update({
            "ee_attitude_deg": heading(ee.rotation[:, 0]), "line_of_sight_deg": heading(los),
            "interface_attitude_deg": heading(-iface.rotation[:, 0]),
            "offset_m": offset, "offset_fmu_m": float(out["offset"][0]), "capture_error_m": float(out["capture_error"][0]),
            "capture_error_true_m": float(np.linalg.norm(ee.position + plant.robot.capture_offset * ee.rotation[:, 0]
                                                         - iface.position)),
            "in_corridor": int(out["in_corridor"][0]), "close_gripper": int(out["close_gripper"][0]),
            "safe_stop": int(out["safe_stop"][0]), "captured": int(plant.captured), "clearance_m": clearance,
            "contact_steps": plant.contact_count, "momentum_drift_linear": dP, "momentum_drift_angular": dL,
        })
        row.update({f"P_{a}": float(v) for a, v in zip("xyz", P, strict=True)})
        row.update({f"L_{a}": float(v) for a, v in zip("xyz", L, strict=True)})
        self.rows.append(row)

    def finish(self, sim_time: float, wall_time: float) -> RunRecord:
        sc, plant = self.sc, self.plant
        counters = plant.sensors.counters
        summary = {
            "scenario": sc.name, "plant": sc.plant, "robot": sc.robot, "mode": sc.mode,
            "limiter": sc.controller["limiter"], "seed": sc.seed, "fmi_version": sc.fmi_version,
            "captured": bool(plant.captured), "contact_before_capture": plant.contact_count > 0,
            "time_to_capture_s": None if self.t_capture is None else round(self.t_capture, 6),
            "max_offset_in_entry_m": self.max_offset_entry, "max_offset_in_entry_fmu_m": self.max_offset_entry_fmu,
            "max_joint_rate_ratio": self.rate_ratio, "max_joint_accel_ratio": self.accel_ratio,
            "min_joint_limit_margin_rad": self.limit_margin,
            "safe_stop": self.safe_stop, "fault": self.fault, "final_phase": PHASES[self.phases_seen[-1]],
            "phases": [PHASES[p] for p in self.phases_seen],
            "reached_tracking_point": self.t_track is not None,
            "time_to_tracking_point_s": None if self.t_track is None else round(self.t_track, 6),
            "min_tracking_point_distance_m": self.min_track_distance,
            "marker_initially_visible": bool(self.marker_initially_visible),
            "time_marker_first_seen_s": None if self.t_first_view is None else round(self.t_first_view, 6),
            "min_clearance_before_capture_m": self.min_clearance,
            "contact_steps": plant.contact_count,
            "momentum_drift_linear": self.dP, "momentum_drift_angular": self.dL,
            "camera": {k: int(v) for k, v in vars(counters).items()},
            "sim_time_s": round(sim_time, 9), "wall_time_s": wall_time,
            "realtime_factor": sim_time / wall_time if wall_time > 0 else None,
        }
        summary["expectations"] = check_expectations(sc.expect, summary)
        series = {k: np.array([r[k] for r in self.rows]) for k in self.rows[0]} if self.rows else {}
        return RunRecord(summary, series, self.geometry)


def check_expectations(expect: dict, summary: dict) -> dict:
    """Each [expect] key with the value found and whether it holds."""
    results = {}
    for key, wanted in expect.items():
        found = summary[key]
        ok = found <= wanted if key == "max_offset_in_entry_m" else found == wanted
        results[key] = {"expected": wanted, "found": found, "ok": bool(ok)}
    return results


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {value!r}")


def write_run(record: RunRecord, out_dir: Path, figures: bool = True) -> list[Path]:
    """Write the run folder; returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    summary_path = out_dir / "summary.json"
    summary_path.write_text(json.dumps(record.summary, indent=2, default=_json_default, allow_nan=True) + "\n")
    written.append(summary_path)
    if record.series:
        csv_path = out_dir / "timeseries.csv"
        names = list(record.series)
        with open(csv_path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(names)
            writer.writerows(zip(*(record.series[n] for n in names), strict=True))
        written.append(csv_path)
    if figures and record.series:
        from grapple.figures import write_figures

        written += write_figures(record, out_dir)
    from grapple.report import write_report

    written.append(write_report(record, out_dir, [p.name for p in written]))
    return written
