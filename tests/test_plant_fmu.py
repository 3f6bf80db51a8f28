"""The kinematic plant FMU: the same plant as the Python kinematic plant (EE paths, outcomes, capture
times), its sensors (noise, dropout, latency and faults from its own seeded generator), its bad
input, and the master running the planner against it (`plant = "fmu:PATH"`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

from grapple.cosim.master import CoSimulation
from grapple.fmi.fmu import PlannerFmu
from grapple.spec.scenario import ScenarioError, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
QUIET = {"sensors": {"hand_eye": {"position_noise_m": 0.0, "angle_noise_rad": 0.0, "velocity_noise_m_s": 0.0,
                                  "omega_noise_rad_s": 0.0},
                     "global_camera": {"position_noise_m": 0.0, "angle_noise_rad": 0.0}}}
CASES = [("paper_exp3_capture_static", "rig"), ("paper_exp4_moving_target", "rig"),
         ("corridor_switch_entry", "rig"), ("space_tumbling_target", "space")]


def _scenario(name: str, plant: str, changes: dict | None = None):
    shipped = load_scenario(ROOT / "hil_scenarios" / f"{name}.toml")
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in shipped.raw.items()}
    for section, values in (changes or {}).items():
        for key, value in values.items():
            if isinstance(value, dict):
                merged = dict(raw.get(section, {}).get(key, {}))
                merged.update(value)
                raw.setdefault(section, {})[key] = merged
            else:
                raw.setdefault(section, {})[key] = value
    raw["scenario"] = {**raw["scenario"], "plant": plant, "robot": shipped.robot}
    return parse_scenario(raw, shipped.path)


def _run(scenario, planner: Path):
    with CoSimulation(scenario, planner) as cosim:
        return cosim.run()


@pytest.mark.parametrize(("name", "robot"), CASES)
def test_the_plant_fmu_agrees_with_the_python_kinematic_plant(fmus, plant_fmus, name, robot):
    """Noise off: EE paths within 1 mm, the same outcome, capture time within one communication step."""
    planner = fmus[(robot, 3)]
    python = _run(_scenario(name, "kinematic", QUIET), planner)
    fmu = _run(_scenario(name, f"fmu:{plant_fmus[(robot, 3)]}", QUIET), planner)
    a, b = python.summary, fmu.summary
    for key in ("captured", "contact_before_capture", "safe_stop", "final_phase", "attempts"):
        assert a[key] == b[key], key
    h = python.summary["sim_time_s"] / max(1, len(python.commands))
    assert a["captured"] and abs(a["time_to_capture_s"] - b["time_to_capture_s"]) <= h + 1e-9
    n = min(len(python.series["t"]), len(fmu.series["t"]))
    ee = [np.column_stack([r.series[f"ee_{c}"][:n] for c in "xyz"]) for r in (python, fmu)]
    assert np.max(np.linalg.norm(ee[0] - ee[1], axis=1)) < 1e-3
    assert b["momentum_drift_linear"] < 1e-6 and b["momentum_drift_angular"] < 1e-6  # pinocchio's check of the FMU
    assert b["camera"]["frames_taken"] == a["camera"]["frames_taken"]


def test_both_fmi_versions_of_the_plant_give_the_same_run(fmus, plant_fmus):
    runs = [_run(_scenario("paper_exp3_capture_static", f"fmu:{plant_fmus[('rig', v)]}"), fmus[("rig", 3)])
            for v in (2, 3)]
    assert runs[0].summary["time_to_capture_s"] == runs[1].summary["time_to_capture_s"]
    np.testing.assert_array_equal(runs[0].series["ee_x"], runs[1].series["ee_x"])


def test_the_same_seed_gives_the_same_run_and_another_seed_another(fmus, plant_fmus):
    plant = f"fmu:{plant_fmus[('rig', 3)]}"
    noisy = {"sensors": {"hand_eye": {"position_noise_m": 0.002, "dropout": 0.2}}}
    runs = [_run(_scenario("paper_exp3_capture_static", plant, {**noisy, "scenario": {"seed": s}}), fmus[("rig", 3)])
            for s in (7, 7, 8)]
    np.testing.assert_array_equal(runs[0].series["ee_x"], runs[1].series["ee_x"])
    assert runs[0].summary["camera"] == runs[1].summary["camera"]
    assert runs[0].summary["camera"] != runs[2].summary["camera"]


IN_VIEW = {"initial_q": (0.5324, -2.1694, 2.0734), "initial_target_position": (1.47, 0.15, 0.2)}  # exp. 3's poses


def _drive(path: Path, params: dict, steps: int, h: float = 0.02, qd=None, close: bool = False):
    """The plant FMU alone, the arm held still (the rig: facing its marker): outputs after each step."""
    with PlannerFmu(path, instance_name="plant") as fmu:
        fmu.initialize(0.0, {**(IN_VIEW if fmu.variables["qd_cmd"].size == 3 else {}), **params})
        n = fmu.variables["qd_cmd"].size
        rows = [fmu.get()]
        for _ in range(steps):
            fmu.set({"qd_cmd": np.zeros(n) if qd is None else qd, "close_gripper": close})
            fmu.step(h)
            rows.append(fmu.get())
    return rows


def test_camera_noise_dropout_and_latency_follow_the_parameters(plant_fmus):
    """The marker seen from the initial pose: noise with the set sigma, frames lost at the set rate,
    each frame delivered `latency` after it was taken (rate 10 Hz, latency 0.1 s, steps of 0.02 s)."""
    path = plant_fmus[("rig", 3)]
    sigma, dropout, latency = 0.003, 0.25, 0.1
    rows = _drive(path, {"camera_position_noise": sigma, "camera_dropout": dropout, "camera_latency": latency,
                         "seed": 11}, steps=3000)
    seq = np.array([r["vision_seq"][0] for r in rows])
    new = np.flatnonzero(np.diff(seq) > 0) + 1
    positions = np.array([rows[k]["marker_pos_cam"] for k in new])
    assert positions.std(axis=0) == pytest.approx([sigma] * 3, rel=0.15)
    taken, dropped = rows[-1]["frames_taken"][0], rows[-1]["frames_dropped"][0]
    assert dropped / taken == pytest.approx(dropout, abs=0.04)
    quiet = _drive(path, {"camera_position_noise": 0.0, "camera_latency": latency}, steps=40)
    first = next(k for k, r in enumerate(quiet) if r["vision_seq"][0] > 0)
    assert first * 0.02 == pytest.approx(latency)  # the frame taken at t = 0 arrives at t = latency


def test_sensor_fault_windows(plant_fmus):
    path = plant_fmus[("rig", 3)]
    rows = _drive(path, {"fault_camera_dropout": (1.0, 2.0)}, steps=150)
    assert rows[-1]["frames_dropped"][0] == 10  # 1.0 <= t < 2.0 at 10 Hz
    rows = _drive(path, {"fault_non_finite": (0.5, 0.7)}, steps=60)
    assert any(not np.isfinite(r["marker_pos_cam"]).all() for r in rows) and rows[-1]["frames_non_finite"][0] == 2
    assert np.isfinite(rows[-1]["marker_pos_cam"]).all()  # the next frame is finite again


def test_bad_input_to_the_plant_is_refused_or_saturated(plant_fmus):
    path = plant_fmus[("space", 3)]
    messages = []
    with PlannerFmu(path, logger=lambda s, c, m: messages.append((c, m)), logging_on=True) as fmu:
        fmu.initialize(0.0)
        fmu.set({"qd_cmd": [math.nan] + [0.0] * 5})
        with pytest.raises(FMICallException):
            fmu.step(0.02)
        assert any("non-finite input" in m for _, m in messages)
    rows = _drive(path, {}, steps=5, qd=[1e200] * 6)
    qd_max = np.array([0.3, 0.3, 0.3, 0.4, 0.4, 0.4])
    np.testing.assert_allclose(rows[-1]["qd"], qd_max)  # saturated at the URDF's rate limits
    assert np.isfinite(rows[-1]["q_true"]).all()


def test_a_scenario_names_a_plant_fmu_by_path(plant_fmus, tmp_path):
    scenario = _scenario("paper_exp3_capture_static", f"fmu:{plant_fmus[('rig', 3)]}")
    assert scenario.plant == f"fmu:{plant_fmus[('rig', 3)].resolve()}" and scenario.robot == "rig"
    with pytest.raises(ScenarioError, match="scenario.plant: 'fmu:nowhere.fmu' is not an FMU file"):
        _scenario("paper_exp3_capture_static", "fmu:nowhere.fmu")
    with pytest.raises(ScenarioError, match="scenario.plant: must be one of"):
        _scenario("paper_exp3_capture_static", "bullet")


def test_a_plant_fmu_made_by_pythonfmu_runs_the_pybullet_rig_in_the_master(fmus, tmp_path):
    """Another tool's plant FMU (pythonfmu, FMI 2) wrapping the pybullet rig: the same capture as the
    rig plant run natively."""
    pytest.importorskip("pythonfmu")
    from plant_fmu.pybullet_rig import build

    fmu = build(tmp_path)
    planner = fmus[("rig", 3)]
    wrapped = _run(_scenario("paper_exp3_capture_static", f"fmu:{fmu}"), planner).summary
    native = _run(_scenario("paper_exp3_capture_static", "rig"), planner).summary
    assert wrapped["captured"] and not wrapped["contact_before_capture"]
    assert abs(wrapped["time_to_capture_s"] - native["time_to_capture_s"]) <= 0.02 + 1e-9


def test_plant_names_map_an_fmus_own_names_onto_the_contract(fmus, plant_fmus):
    plant = f"fmu:{plant_fmus[('rig', 3)]}"
    mapped = _scenario("paper_exp3_capture_static", plant, {"scenario": {"plant_names": {"q_true": "q"}}})
    assert mapped.plant_names == {"q_true": "q"}
    assert _run(mapped, fmus[("rig", 3)]).summary["captured"]  # the ideal encoders read the true angles
    unknown = _scenario("paper_exp3_capture_static", plant, {"scenario": {"plant_names": {"q": "arm_angles"}}})
    with pytest.raises(ScenarioError, match=r"it lacks q \(as arm_angles\)"):
        _run(unknown, fmus[("rig", 3)])
    with pytest.raises(ScenarioError, match="scenario.plant_names.joint_angles: not a plant-contract name"):
        _scenario("paper_exp3_capture_static", plant, {"scenario": {"plant_names": {"joint_angles": "q"}}})


def _edited_copy(path: Path, out: Path, edit) -> Path:
    """A copy of an FMU with its modelDescription.xml edited (to make bad plant FMUs)."""
    import zipfile

    with zipfile.ZipFile(path) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            dst.writestr(item, edit(data.decode()).encode() if item.filename == "modelDescription.xml" else data)
    return out


def test_a_plant_fmu_that_breaks_the_contract_is_refused_naming_each_problem(fmus, plant_fmus, tmp_path):
    import re

    planner = fmus[("rig", 3)]
    cases = {
        "the planner": (planner, ["it lacks q_true", "q is input, the contract needs an output",
                                  "qd_cmd is output, the contract needs an input"]),
        "the space plant": (plant_fmus[("space", 3)], ["qd_cmd has 6 values, the contract 3", "q has 6 values"]),
        "degrees": (_edited_copy(plant_fmus[("rig", 2)], tmp_path / "deg.fmu", lambda md: re.sub(
            r'(name="q_true\[\d\]"[^>]*>)<Real ([^>]*)unit="rad"', r'\1<Real \2unit="deg"', md).replace(
            "<UnitDefinitions>", '<UnitDefinitions>\n    <Unit name="deg"><BaseUnit rad="1" factor="0.0174532925199433"/></Unit>')),
                    ["q_true is in deg, the contract in rad"]),
        "model exchange": (_edited_copy(plant_fmus[("rig", 2)], tmp_path / "me.fmu", lambda md: re.sub(
            r"<CoSimulation (modelIdentifier=\"\w+\")[^>]*>.*?</CoSimulation>", r"<ModelExchange \1/>", md, flags=re.S)),
                           ["model exchange only"]),
    }
    for what, (fmu, expected) in cases.items():
        with pytest.raises(ScenarioError) as caught:
            _run(_scenario("paper_exp3_capture_static", f"fmu:{fmu}"), planner)
        for text in expected:
            assert text in str(caught.value), (what, str(caught.value))


def test_the_cli_refuses_a_bad_plant_fmu_with_exit_2(fmus):
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "grapple.cli", "run", "paper_exp3_capture_static", "--plant",
                             f"fmu:{fmus[('rig', 3)]}", "--no-figures"], capture_output=True, text=True, cwd=ROOT,
                            timeout=300)
    assert result.returncode == 2 and "is not a plant FMU" in result.stdout + result.stderr


def test_runs_go_to_the_current_folder_named_after_the_plant_fmu(plant_fmus, tmp_path):
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "grapple.cli", "run", str(ROOT / "hil_scenarios" / "paper_exp3_capture_static.toml"),
                             "--plant", f"fmu:{plant_fmus[('rig', 3)]}", "--no-figures"], capture_output=True, text=True,
                            cwd=tmp_path, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert (tmp_path / "runs" / "paper_exp3_capture_static_fmu-GrapplePlant_rig_fmi3_seed3" / "summary.json").is_file()
