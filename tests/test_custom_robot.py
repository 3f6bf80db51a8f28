"""A robot the project does not ship, end to end: a user's robots table with a 7-DOF arm on a
free-flyer (tests/robots/arm7.toml), named by a scenario; its planner and plant FMUs built by
`grapple build`, and captures on the kinematic plant, the plant FMU and pybullet, with figures.
A bad table is refused with the key named, before anything runs."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import fmpy
import numpy as np
import pytest

from grapple.spec.scenario import ScenarioError, load_scenario
from plants.description import describe
from plants.models.catalog import RobotTableError, resolve_robot

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = ROOT / "tests" / "robots"
SCENARIO = ROBOTS / "arm7_capture.toml"


@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory) -> Path:
    """The arm7 FMUs, built by `grapple build` into a folder of their own (not the checkout's dist/)."""
    folder = tmp_path_factory.mktemp("arm7_fmus")
    done = subprocess.run([sys.executable, "-m", "grapple.cli", "build", "--robot", str(ROBOTS / "arm7.toml"),
                           "--fmi", "3", "--out", str(folder)], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return folder


def _grapple(fmu_dir: Path, *args: str) -> subprocess.CompletedProcess:
    env = os.environ | {"GRAPPLE_FMU_DIR": str(fmu_dir)}
    return subprocess.run([sys.executable, "-m", "grapple.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          env=env)


def test_the_build_makes_seven_joint_fmus_that_validate(fmu_dir):
    for kind in ("Planner", "Plant"):
        fmu = fmu_dir / f"Grapple{kind}_arm7_fmi3.fmu"
        assert fmu.is_file()
        assert fmpy.validation.validate_fmu(str(fmu)) == []
        md = fmpy.read_model_description(str(fmu))
        q = next(v for v in md.modelVariables if v.name == ("q" if kind == "Planner" else "qd_cmd"))
        assert [d.start for d in q.dimensions] == [7]


@pytest.mark.parametrize("plant", ["kinematic", "kinematic-fmu", "pybullet"])
def test_the_seven_joint_robot_captures_without_contact(fmu_dir, tmp_path, plant):
    out = tmp_path / plant
    done = _grapple(fmu_dir, "run", str(SCENARIO), "--plant", plant, "--out", str(out))
    assert done.returncode == 0, done.stdout + done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robot"] == "arm7"
    assert summary["captured"] and not summary["contact_before_capture"] and not summary["safe_stop"]
    assert summary["aborts"] == []  # a redundant arm is not singular (J^T W J of 7 joints always is)
    assert all(e["ok"] for e in summary["expectations"].values())
    for figure in ("overview.png", "path_xy.png", "attitudes.png"):
        assert (out / figure).stat().st_size > 10_000


def test_the_robot_description_comes_from_the_users_table():
    robot = describe(resolve_robot(str(ROBOTS / "arm7.toml")))
    assert robot.name == "arm7" and len(robot.arm_joints) == 7
    assert (robot.ee_link, robot.camera_link, robot.interface_link) == ("tool", "wrist_camera", "grapple_fixture")
    assert robot.urdf.is_file() and robot.target_urdf.is_file()
    assert np.allclose(robot.qd_max, [0.3, 0.3, 0.3, 0.3, 0.4, 0.4, 0.4])


def _table_with(tmp_path: Path, old: str, new: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    text = (ROBOTS / "arm7.toml").read_text()
    assert old in text
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.parametrize(("old", "new", "message"), [
    ('velocity = 0.4, acceleration = 0.8, effort = 40.0 },\n  { name = "wrist_pitch"',
     'velocity = 0.0, acceleration = 0.8, effort = 40.0 },\n  { name = "wrist_pitch"',
     "arm7.joints[4].velocity: must be positive, got 0.0"),
    ('mass = 120.0', 'mass = "heavy"', "arm7.target.mass: must be a finite number, got 'heavy'"),
    ('corridor_L = 0.025\n', '', "arm7.planner.corridor_L: missing"),
    ('base_joint = "free-flyer"\nee_frame', 'base_joint = "wheels"\nee_frame', "arm7.base_joint: must be one of"),
    ('initial_q = [0.0, -0.5, 0.0, 1.2, 0.0, -0.7, 0.0]', 'initial_q = [0.0, 0.0]', "arm7.initial_q: must be 7"),
    ('[arm7', '[rig', "rig: a shipped robot has this name"),
    ('toe_in_deg = 30.0 }', 'toe_in_deg = 30.0, zoom = 2 }', "arm7.camera.zoom: unknown key"),
])
def test_a_bad_robot_table_names_the_key(tmp_path, old, new, message):
    with pytest.raises(RobotTableError) as caught:
        resolve_robot(str(_table_with(tmp_path, old, new)))
    assert message in str(caught.value)


def test_every_problem_of_a_robot_entry_comes_at_once(tmp_path):
    """A reused name with an unknown key and a bad joint: one error names all three (they once came one
    at a time, the name first)."""
    path = _table_with(tmp_path, "[arm7", "[rig")
    path.write_text(path.read_text().replace("toe_in_deg = 30.0 }", "toe_in_deg = 30.0, zoom = 2 }")
                    .replace('velocity = 0.4, acceleration = 0.8, effort = 40.0 },\n  { name = "wrist_pitch"',
                             'velocity = 0.0, acceleration = 0.8, effort = 40.0 },\n  { name = "wrist_pitch"'))
    with pytest.raises(RobotTableError) as caught:
        resolve_robot(str(path))
    for problem in ("rig: a shipped robot has this name", "rig.camera.zoom: unknown key", "rig.joints[4].velocity: must be positive"):
        assert problem in str(caught.value), caught.value


def test_a_scenario_with_a_bad_robot_is_refused_before_anything_runs(tmp_path, fmu_dir):
    _table_with(tmp_path, "mass = 120.0", "mass = -1.0", "arm7.toml")
    scenario = tmp_path / "capture.toml"
    shutil.copy(SCENARIO, scenario)
    with pytest.raises(ScenarioError, match=r"scenario.robot: arm7.toml: arm7.target.mass: must be positive"):
        load_scenario(scenario)
    done = _grapple(fmu_dir, "run", str(scenario), "--out", str(tmp_path / "run"))
    assert done.returncode == 2 and "arm7.target.mass" in done.stdout + done.stderr
    assert not (tmp_path / "run").exists()


def test_robot_references_that_do_not_resolve(tmp_path):
    two = tmp_path / "two.toml"
    text = (ROBOTS / "arm7.toml").read_text()
    two.write_text(text + "\n" + text.replace("[arm7", "[arm7b"))
    with pytest.raises(RobotTableError, match="holds 2 robots"):
        resolve_robot(str(two))
    assert resolve_robot(f"{two}#arm7b").endswith("two.toml#arm7b")
    with pytest.raises(RobotTableError, match="has no robot 'arm9'"):
        resolve_robot(f"{two}#arm9")
    with pytest.raises(RobotTableError, match="no robot table at"):
        resolve_robot("missing.toml", tmp_path)
    with pytest.raises(RobotTableError, match="neither a shipped robot"):
        resolve_robot("mars_rover")
