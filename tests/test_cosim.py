"""The planner FMU against the plants: the paper's experiments, agreement between plants,
determinism, scenario validation and sensor faults (each run is a real FMU through fmpy)."""

from __future__ import annotations

import copy
import csv
import json
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from grapple.cosim.master import CoSimulation
from grapple.records.run_folder import write_run
from grapple.records.run_record import WALL_CLOCK_KEYS
from grapple.spec.scenario import ScenarioError, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "hil_scenarios"
SUMMARY_KEYS = ("scenario", "plant", "mode", "captured", "contact_before_capture", "time_to_capture_s",
                "max_offset_in_entry_m", "max_joint_rate_ratio", "max_joint_accel_ratio", "safe_stop", "sim_time_s",
                "wall_time_s", "realtime_factor")


def raw(name: str) -> dict:
    with open(SCENARIOS / f"{name}.toml", "rb") as f:
        return tomllib.load(f)


def run(fmus, scenario, version: int | None = None):
    with CoSimulation(scenario, fmus[(scenario.robot, version or scenario.fmi_version)]) as cosim:
        return cosim.run()


@pytest.mark.parametrize("name", ["paper_exp1_direct", "paper_exp2_tracking_point", "paper_exp3_capture_static",
                                  "paper_exp4_moving_target", "space_tumbling_target"])
def test_paper_experiments_meet_their_expectations(fmus, name):
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    record = run(fmus, scenario)
    s = record.summary
    failed = {k: e for k, e in s["expectations"].items() if not e["ok"]}
    assert scenario.expect and not failed, failed
    if s["captured"]:  # a capture is the whole sequence, never a shortcut
        assert s["phases"][-3:] == ["ENTER", "CAPTURE", "HOLD"] and s["max_offset_in_entry_m"] < 0.025
        assert s["min_joint_limit_margin_rad"] > 0 and s["max_joint_rate_ratio"] <= 1.0 + 1e-6
    if name == "paper_exp2_tracking_point":
        assert s["phases"][:2] == ["SEARCH", "APPROACH"] and s["time_marker_first_seen_s"] > 0.5
    if name == "paper_exp1_direct":
        assert "ENTER" not in s["phases"]


def test_kinematic_and_rig_plants_agree_on_a_contact_free_run(fmus):
    """exp. 3 (contact-free) on both plants: EE paths within 3 mm at every recorded instant up to the
    capture (after it the rig carries the target's inertia, the kinematic plant does not)."""
    rig = load_scenario(SCENARIOS / "paper_exp3_capture_static.toml")
    records = [run(fmus, rig), run(fmus, rig.with_overrides(plant="kinematic"))]
    t = np.arange(0.0, min(r.summary["time_to_capture_s"] for r in records), 0.1)
    paths = [np.stack([np.interp(t, r.series["t"], r.series[f"ee_{c}"]) for c in "xy"], axis=1) for r in records]
    gap = np.linalg.norm(paths[0] - paths[1], axis=1).max()
    assert gap < 0.003, f"EE paths differ by up to {gap * 1000:.1f} mm"
    assert all(r.summary["captured"] and not r.summary["contact_before_capture"] for r in records)


def _comparable(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in WALL_CLOCK_KEYS}


def test_same_seed_same_summary_and_noise_is_the_only_seed_effect(fmus, tmp_path):
    base = raw("paper_exp4_moving_target")
    base["scenario"]["plant"] = "kinematic"
    base["scenario"]["duration_s"] = 12.0
    scenario = parse_scenario(base)
    first, second = run(fmus, scenario), run(fmus, scenario)
    assert _comparable(first.summary) == _comparable(second.summary)
    write_run(first, tmp_path / "a", figures=False)
    write_run(second, tmp_path / "b", figures=False)
    a, b = (json.loads((tmp_path / d / "summary.json").read_text()) for d in "ab")
    assert _comparable(a) == _comparable(b)
    other = run(fmus, scenario.with_overrides(seed=scenario.seed + 1))
    assert _comparable(other.summary) != _comparable(first.summary)  # noise enters ...
    quiet = copy.deepcopy(base)
    quiet["sensors"] = {name: {k: 0.0 for k in keys} for name, keys in {
        "hand_eye": ("position_noise_m", "angle_noise_rad", "velocity_noise_m_s", "omega_noise_rad_s"),
        "global_camera": ("position_noise_m", "angle_noise_rad")}.items()}
    quiet["sensors"]["hand_eye"]["measures_twist"] = True
    q1, q2 = (run(fmus, parse_scenario(quiet).with_overrides(seed=seed)).summary for seed in (1, 2))
    assert _comparable(q1) | {"seed": 0} == _comparable(q2) | {"seed": 0}  # ... and only through the noise


def test_fmi2_and_fmi3_runs_are_identical(fmus):
    base = raw("paper_exp3_capture_static")
    base["scenario"]["plant"] = "kinematic"
    scenario = parse_scenario(base)
    s2, s3 = (run(fmus, scenario, version).summary for version in (2, 3))
    assert _comparable(s2) | {"fmi_version": 0} == _comparable(s3) | {"fmi_version": 0}


@pytest.mark.parametrize("edit,message", [
    (lambda r: r["timing"].__setitem__("comunication_step_s", 0.01), "timing.comunication_step_s: unknown key; did you mean 'communication_step_s'"),
    (lambda r: r["sensors"]["hand_eye"].__setitem__("rate_hz", -10.0), "sensors.hand_eye.rate_hz: must be > 0, got -10.0"),
    (lambda r: r["scenario"].pop("plant"), "scenario.plant: required key is missing"),
    (lambda r: r["scenario"].__setitem__("plant", "mujoco"), "scenario.plant: must be one of"),
    (lambda r: r["target"].__setitem__("position", [1.0, 2.0]), "target.position: must have 3 elements"),
    (lambda r: r.__setitem__("fault", []), "[fault]: unknown table; did you mean [faults]?"),
    (lambda r: r.__setitem__("faults", [{"kind": "camera_dropout", "start_s": 5.0, "end_s": 2.0}]), "faults[0].end_s: must be after start_s"),
    (lambda r: r["controller"].__setitem__("mode", "fast"), "controller.mode: must be one of"),
    (lambda r: r["scenario"].update(plant="space", robot="rig"), "scenario.robot: plant 'space' models the 'space' robot"),
    (lambda r: r["scenario"].__setitem__("plant", "space"), "robot.initial_q: the 'space' robot has 6 arm joints, got 3"),
    (lambda r: r["robot"].__setitem__("base_fixed", "yes"), "robot.base_fixed: must be a boolean, got 'yes'"),
])
def test_bad_scenarios_are_rejected_naming_the_key(edit, message):
    doc = raw("paper_exp3_capture_static")
    edit(doc)
    with pytest.raises(ScenarioError) as err:
        parse_scenario(doc, Path("bad.toml"))
    assert message in str(err.value)
    assert str(err.value).startswith("bad.toml: ")


def test_cli_rejects_a_bad_scenario_and_writes_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((SCENARIOS / "paper_exp3_capture_static.toml").read_text().replace(
        "[sensors.hand_eye]\nrate_hz = 10.0", "[sensors.hand_eye]\nrate_hz = -1.0"))
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "grapple.cli", "run", str(bad), "--out", str(out)], capture_output=True,
                          text=True, cwd=ROOT)
    assert proc.returncode == 2
    assert "sensors.hand_eye.rate_hz: must be > 0" in proc.stderr
    assert not out.exists()
    unknown = tmp_path / "unknown_param.toml"
    unknown.write_text((SCENARIOS / "paper_exp3_capture_static.toml").read_text().replace(
        'limiter = "table1"', 'limiter = "table1"\nparameters = { kp_linn = 1.0 }'))
    proc = subprocess.run([sys.executable, "-m", "grapple.cli", "run", str(unknown), "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2 and "controller.parameters.kp_linn" in proc.stderr and not out.exists()


@pytest.mark.parametrize("arguments,problem", [
    (["run", "paper_exp3_capture_static", "--out", "{file}"], "exists and is not a folder"),
    (["campaign", "paper_exp3_capture_static", "--seeds", "0"], "--seeds: must be at least 1"),
    (["campaign", "paper_exp3_capture_static", "--seeds", "many"], "--seeds: not a whole number"),
])
def test_cli_refuses_bad_options_before_running(tmp_path, arguments, problem):
    a_file = tmp_path / "a_file"
    a_file.write_text("keep me")
    proc = subprocess.run([sys.executable, "-m", "grapple.cli"] + [a.format(file=a_file) for a in arguments],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.returncode == 2 and problem in proc.stderr, proc.stderr
    assert a_file.read_text() == "keep me"


FAULT_CODES = {"camera_dropout": 2, "stale_samples": 2, "marker_out_of_view": 4, "non_finite": 1}


@pytest.mark.parametrize("kind", sorted(FAULT_CODES))
def test_sensor_faults_end_in_a_safe_stop_without_contact(fmus, kind):
    doc = raw("paper_exp3_capture_static")
    doc["faults"] = [{"kind": kind, "start_s": 11.0, "end_s": 60.0}]  # during ENTER
    doc["expect"] = {"safe_stop": True, "contact_before_capture": False, "captured": False}
    record = run(fmus, parse_scenario(doc))
    s = record.summary
    assert all(e["ok"] for e in s["expectations"].values()), s["expectations"]
    assert s["fault"] == FAULT_CODES[kind] and s["final_phase"] == "SAFE_STOP"
    # measured on the plant's joints: the velocity servos track the limited commands to within 2 %
    assert s["min_joint_limit_margin_rad"] > 0 and s["max_joint_accel_ratio"] <= 1.02
    qd_final = np.array([record.series[f"qd{i}"][-1] for i in (1, 2, 3)])
    assert np.abs(qd_final).max() < 1e-6  # stopped, and stayed stopped
    assert np.isfinite(np.array([record.series[f"qd_cmd{i}"] for i in (1, 2, 3)])).all()


def test_run_folder_has_the_contract(fmus, tmp_path):
    base = raw("paper_exp3_capture_static")
    base["scenario"]["plant"] = "kinematic"
    record = run(fmus, parse_scenario(base))
    files = {p.name for p in write_run(record, tmp_path)}
    assert {"summary.json", "timeseries.csv", "path_xy.png", "attitudes.png", "overview.png", "report.md"} <= files
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(SUMMARY_KEYS) <= summary.keys()
    assert summary["realtime_factor"] > 1
    header = (tmp_path / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert {"t", "phase", "ee_x", "offset_m", "line_of_sight_deg", "clearance_m"} <= set(header)
    assert "captured" in (tmp_path / "report.md").read_text()


def test_scenario_docs_are_current():
    from grapple.spec.scenario import schema_markdown

    assert (ROOT / "docs" / "scenarios.md").read_text() == schema_markdown() + "\n", "run: python -m grapple.spec.scenario > docs/scenarios.md"


def test_realtime_pacing_follows_the_wall_clock(fmus):
    """--realtime: the run may not get ahead of the wall clock (it may fall behind only on a slow machine)."""
    doc = raw("paper_exp3_capture_static")
    doc["scenario"].update(plant="kinematic", duration_s=1.5)
    doc["timing"]["realtime"] = True
    summary = run(fmus, parse_scenario(doc)).summary
    assert summary["wall_time_s"] >= 0.97 * summary["sim_time_s"] and summary["realtime_factor"] <= 1.03


def test_campaign_of_a_scenario_runs_every_seed_and_tabulates(tmp_path):
    from grapple.spec.sweep import run_seed

    out = tmp_path / "campaign"
    proc = subprocess.run([sys.executable, "-m", "grapple.cli", "campaign", "paper_exp3_capture_static", "--plant",
                           "kinematic", "--seeds", "3", "--first-seed", "5", "--out", str(out), "--workers", "2"],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(open(out / "campaign.csv")))
    assert [int(r["seed"]) for r in rows] == [run_seed(5, i) for i in range(3)]  # the campaign seed and the index
    assert all(r["captured"] == "True" for r in rows)
    assert json.loads((out / "campaign.json").read_text())["captured"] == 3
    assert "3 / 3" in proc.stdout


def test_cli_says_that_bus_faults_do_not_act_in_a_cosimulation(tmp_path):
    scenario = tmp_path / "with_bus_fault.toml"
    scenario.write_text((SCENARIOS / "paper_exp3_capture_static.toml").read_text()
                        + '\n[[faults]]\nkind = "can_loss"\nprobability = 0.1\nstart_s = 5.0\nend_s = 8.0\n')
    proc = subprocess.run([sys.executable, "-m", "grapple.cli", "run", str(scenario), "--plant", "kinematic",
                           "--no-figures", "--out", str(tmp_path / "run")], capture_output=True, text=True, cwd=ROOT,
                          timeout=300)
    said = proc.stdout + proc.stderr
    assert proc.returncode == 0 and "faults can_loss act on the rig's buses" in said, said


def _interrupted_run(out: Path, signals: int) -> tuple[int, str]:
    proc = subprocess.Popen([sys.executable, "-m", "grapple.cli", "run", "paper_exp3_capture_static", "--realtime",
                             "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # once the run holds its folder's lock (its Ctrl-C handler is in place by then: on a busy machine the
    # imports alone can outlast a fixed wait), 2 s into the paced run (~18 s of wall clock)
    deadline = time.monotonic() + 120
    while not (out.parent / f".{out.name}.lock").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(2)
    for _ in range(signals):
        proc.send_signal(signal.SIGINT)
        time.sleep(0.05)
    said, _ = proc.communicate(timeout=60)
    return proc.returncode, said


def test_ctrl_c_keeps_the_record_up_to_the_stop_marked_interrupted(tmp_path):
    out = tmp_path / "run"
    code, said = _interrupted_run(out, signals=1)
    assert code == 130 and "interrupted" in said and "Traceback" not in said, said
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stop_reason"] == "operator stop (SIGINT)"
    assert 0.5 < summary["sim_time_s"] < 10.0  # the run's 90 s were not simulated
    rows = list(csv.DictReader(open(out / "timeseries.csv")))
    assert abs(float(rows[-1]["t"]) - summary["sim_time_s"]) < 0.2
    assert "**Interrupted** (operator stop (SIGINT))" in (out / "report.md").read_text()
    assert (out / "run.mcap").stat().st_size > 0 and (out / "overview.png").is_file()


def test_a_second_ctrl_c_abandons_the_run_and_writes_nothing(tmp_path):
    out = tmp_path / "run"
    code, said = _interrupted_run(out, signals=2)
    assert code == 130 and "Traceback" not in said, said
    assert not out.exists()


def test_summary_json_is_the_run_summary_contract_and_its_page_is_current(fmus, tmp_path):
    from grapple.records.summary import RunSummary, contract_markdown

    scenario = load_scenario(SCENARIOS / "paper_exp3_capture_static.toml").with_overrides(plant="kinematic")
    with CoSimulation(scenario, fmus[("rig", 3)]) as cosim:
        summary = cosim.run().summary
    assert tuple(summary) == RunSummary.keys()  # every key, in order; the HIL bridge's too (tests/test_hil.py)
    assert summary["timing"] is None and summary["can"] is None  # a co-simulation has no buses: null, not absent
    assert (ROOT / "docs" / "run_summary.md").read_text() == contract_markdown() + "\n", \
        "run: python -m grapple.records.summary > docs/run_summary.md"


def test_step_statistics_are_the_same_fed_whole_or_cycle_by_cycle():
    """The co-simulation feeds StepStatistics its whole step table, a HIL bridge one cycle at a time:
    every figure agrees, the acceleration at the close counts after it, and a rate before the first
    step counts only when given."""
    from grapple.records.run_record import GRASP_PHASES, PHASES, StepStatistics

    rng = np.random.default_rng(3)
    n, h = 3, 0.02
    qd_max, qdd_max = np.full(n, 0.5), np.full(n, 2.0)
    phase = np.repeat([PHASES.index("TRACK"), PHASES.index("ENTER"), GRASP_PHASES[0], GRASP_PHASES[1]], 25)
    qd = np.cumsum(rng.normal(0, 0.01, (100, n)), axis=0)
    qd[50:] += 0.2  # a jump as the gripper closes: the grasp's, not the limiter's
    offset, fault = rng.uniform(0, 0.01, 100), np.zeros(100, dtype=int)
    fault[80:] = 7
    whole = StepStatistics(h, qd_max, qdd_max)
    whole.add(qd, phase, offset, fault)
    by_cycle = StepStatistics(h, qd_max, qdd_max)
    for k in range(100):
        by_cycle.add(qd[k], phase[k:k + 1], offset[k:k + 1], fault[k:k + 1])
    figures = ("phases", "rate_ratio", "accel_before", "accel_after", "accel_ratio", "max_offset_entry", "fault")
    assert [getattr(whole, f) for f in figures] == [getattr(by_cycle, f) for f in figures]
    jump = np.abs(qd[50] - qd[49]).max() / h / 2.0
    assert whole.accel_after == pytest.approx(jump) and whole.accel_before < jump / 2
    assert whole.phases == [PHASES.index("TRACK"), PHASES.index("ENTER"), *GRASP_PHASES] and whole.fault == 7
    assert whole.max_offset_entry == offset[25:50].max()
    started = StepStatistics(h, qd_max, qdd_max, qd_start=qd[0] - 1.0)  # the rates before the run began
    started.add(qd, phase, offset, fault)
    assert started.accel_before == pytest.approx(1.0 / h / 2.0)
