"""Plants and sensors on their own (no FMU): momentum, base reaction, camera model, faults."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from plants import make_plant
from plants.config import HandEyeCameraModel, PlantConfig, SensorFault

ROOT = Path(__file__).resolve().parents[1]

FAR_TARGET = {"rig": (3.0, 0.0, 0.2), "space": (4.0, 0.0, 0.3)}
# Momentum tolerances (kg m/s, kg m^2/s). pybullet's semi-implicit integrator drifts first-order in the
# step: at 5 ms this motion drifts 2.6e-3 (space), 0.13 % of the links' summed |m v| (2.1 kg m/s), and
# half that at 2.5 ms. The kinematic plant conserves momentum by construction, to rounding.
MOMENTUM_TOL = {"kinematic": 1e-9, "rig": 4e-3, "space": 4e-3}


def _arm_motion(plant, seconds: float, h: float = 0.02) -> None:
    n = len(plant.robot.arm_joints)
    for k in range(int(seconds / h)):
        t = k * h
        plant.command(0.2 * np.sin(1.3 * t + np.arange(n)), False)
        plant.advance(h)


@pytest.mark.parametrize("plant_name,robot", [("kinematic", "rig"), ("kinematic", "space"), ("rig", "rig"),
                                              ("space", "space")])
def test_free_floating_momentum_is_conserved_and_the_base_reacts(plant_name, robot):
    plant = make_plant(plant_name)
    try:
        plant.reset(PlantConfig(robot=robot, target_position=FAR_TARGET[robot], physics_step_s=0.005))
        P0, L0 = plant.momentum()
        base0 = plant.truth().base.position.copy()
        _arm_motion(plant, 4.0)
        P, L = plant.momentum()
        planar = plant.robot.base_joint == "planar"
        dP = np.linalg.norm((P - P0)[:2] if planar else P - P0)
        dL = abs((L - L0)[2]) if planar else np.linalg.norm(L - L0)
        assert dP < MOMENTUM_TOL[plant_name] and dL < MOMENTUM_TOL[plant_name], (dP, dL)
        moved = np.linalg.norm(plant.truth().base.position - base0)
        assert moved > 1e-3, f"the base did not react to the arm ({moved} m)"
        assert plant.contact_count == 0
    finally:
        plant.close()


def test_fixed_base_stays_put():
    plant = make_plant("rig")
    try:
        plant.reset(PlantConfig(robot="rig", base_fixed=True, target_position=FAR_TARGET["rig"]))
        base0 = plant.truth().base.position.copy()
        _arm_motion(plant, 2.0)
        assert np.linalg.norm(plant.truth().base.position - base0) < 1e-9
    finally:
        plant.close()


def _readings_over(plant, seconds: float, h: float = 0.01) -> list:
    out = []
    for _ in range(int(round(seconds / h))):
        r = plant.readings()
        out.append((plant.time, r.vision_seq, r.vision_valid, r.marker_pos_cam.copy(), r.global_seq))
        plant.command(np.zeros(len(plant.robot.arm_joints)), False)
        plant.advance(h)
    return out


VISIBLE_Q = (0.5324, -2.1694, 2.0734)  # the rig EE heading 25 deg toward the target below
HIDDEN_Q = (0.9081, -2.1847, 0.4039)  # heading -50 deg: the marker is out of view
TARGET = (1.47, 0.15, 0.2)


def _kinematic(q, camera: HandEyeCameraModel | None = None, faults=()) -> object:
    plant = make_plant("kinematic")
    plant.reset(PlantConfig(robot="rig", initial_q=q, target_position=TARGET, hand_eye=camera or HandEyeCameraModel(),
                            faults=tuple(faults)))
    return plant


def test_camera_rate_latency_and_field_of_view():
    plant = _kinematic(VISIBLE_Q, HandEyeCameraModel(rate_hz=10, latency_s=0.05, position_noise_m=0))
    rows = _readings_over(plant, 1.0)
    first = next(t for t, seq, *_ in rows if seq == 1)
    assert first == pytest.approx(0.05, abs=1e-9)  # the frame taken at t = 0 arrives after the latency
    assert rows[-1][1] == 10  # 10 Hz for 1 s
    assert all(valid for _, seq, valid, *_ in rows if seq > 0)
    truth = plant.truth()
    cam = truth.camera
    expected = cam.rotation.T @ (truth.interface.position - cam.position)
    assert np.allclose(rows[-1][3], expected, atol=1e-9)  # static scene, no noise: exact
    plant.close()
    hidden = _kinematic(HIDDEN_Q)
    rows = _readings_over(hidden, 1.0)
    assert rows[-1][1] > 0 and not any(valid for _, _, valid, *_ in rows)
    assert rows[-1][4] > 0  # the global camera still sees the target
    hidden.close()


@pytest.mark.parametrize("kind", ["camera_dropout", "stale_samples", "marker_out_of_view", "non_finite"])
def test_sensor_faults(kind):
    plant = _kinematic(VISIBLE_Q, faults=[SensorFault(kind, 0.3, 0.7)])
    rows = _readings_over(plant, 1.0)
    in_window = [r for r in rows if 0.35 <= r[0] < 0.7]
    seqs = {r[1] for r in in_window}
    if kind in ("camera_dropout", "stale_samples"):
        assert len(seqs) == 1  # no new sample reaches the FMU
        counter = "frames_dropped" if kind == "camera_dropout" else "frames_stale"
        assert getattr(plant.sensors.counters, counter) == 4
    elif kind == "marker_out_of_view":
        assert len(seqs) > 1 and not any(r[2] for r in in_window)
        assert plant.sensors.counters.frames_marker_unseen == 4
    else:
        assert any(np.isnan(r[3]).any() for r in in_window)
        assert plant.sensors.counters.frames_non_finite == 4
    assert rows[-1][2] and np.isfinite(rows[-1][3]).all()  # after the window: back to normal
    c = plant.sensors.counters  # they add up: a frame taken is delivered, lost, repeated, or still in flight
    assert c.frames_taken == c.frames_delivered + c.frames_dropped + c.frames_stale + c.frames_in_flight
    assert c.frames_in_flight <= 1  # the camera's latency holds back at most the frame of the last tick
    plant.close()


def test_same_seed_same_noise_different_seed_different_noise():
    def samples(seed):
        plant = make_plant("kinematic")
        plant.reset(PlantConfig(robot="rig", initial_q=VISIBLE_Q, target_position=TARGET, seed=seed))
        out = np.array([r[3] for r in _readings_over(plant, 0.5)])
        plant.close()
        return out

    assert np.array_equal(samples(1), samples(1))
    assert not np.array_equal(samples(1), samples(2))


def test_unknown_plant_and_robot_mismatch_are_rejected():
    with pytest.raises(KeyError, match="unknown plant"):
        make_plant("mujoco")
    plant = make_plant("space")
    with pytest.raises(ValueError, match="models the 'space' robot"):
        plant.reset(PlantConfig(robot="rig"))
    plant.close()


@pytest.mark.parametrize("robot", ["rig", "space"])
def test_clearance_matches_the_full_closest_points_query(robot):
    """The bounding-box prefilter of Scene.clearance changes no answer, far from the target or near it."""
    import pybullet as pb

    plant = make_plant(robot)
    try:
        plant.reset(PlantConfig(robot=robot, target_position=FAR_TARGET[robot]))
        scene, truth = plant.scene, plant.truth()
        ee = truth.ee.position
        seen_near = 0
        for gap in np.linspace(0.5, -0.05, 23):  # from far away to overlapping
            position = ee + np.array([gap + 0.25, 0.0, 0.0])
            scene.set_pose(scene.target, position, truth.target.quat, {})
            full = pb.getClosestPoints(scene.robot.uid, scene.target.uid, 0.1, physicsClientId=scene.client)
            expected = max(0.0, min((p[8] for p in full), default=0.1))
            assert scene.clearance(0.1) == pytest.approx(expected, abs=1e-12), gap
            seen_near += expected < 0.1
        assert seen_near >= 5  # the sweep did come close
    finally:
        plant.close()


def test_the_reach_check_tells_a_reachable_capture_pose_from_an_unreachable_one():
    """Independent of the planner: inverse kinematics with the base held (plants/reach.py)."""
    import dataclasses
    import math

    from plants.config import PlantConfig
    from plants.reach import capture_reachable

    nominal = PlantConfig(robot="rig", target_position=(1.47, 0.15, 0.2), target_rpy=(0.0, 0.0, math.pi),
                          base_position=(0.0, 0.0, 0.0), initial_q=(0.5324, -2.1694, 2.0734))
    assert capture_reachable(nominal)
    assert not capture_reachable(dataclasses.replace(nominal, target_position=(2.2, 0.15, 0.2)))  # 1.7 m out
    turned = dataclasses.replace(nominal, target_rpy=(0.0, 0.0, math.radians(150.0)))
    assert not capture_reachable(turned)  # facing 30 degrees away: the wrist cannot turn to it


def test_the_witness_flies_contact_free_captures_and_finds_none_where_there_is_none():
    """plants/reach.py's witness: captures on the kinematic plant with true poses and exact kinematics;
    a placement out of reach, or a handle turned from the arm, has no witness on any of its tries."""
    import dataclasses
    import math

    from plants.config import PlantConfig
    from plants.reach import capture_witness

    nominal = PlantConfig(robot="rig", target_position=(1.47, 0.15, 0.2), target_rpy=(0.0, 0.0, math.pi),
                          base_position=(0.0, 0.0, 0.0), initial_q=(0.5324, -2.1694, 2.0734))
    witness = capture_witness(nominal, duration_s=60.0, ee_speed_max=0.05)
    assert witness.captured and witness.path == 0 and 5.0 < witness.time_s < 30.0, witness
    for far in (dataclasses.replace(nominal, target_position=(1.67, 0.15, 0.2)),  # 20 cm further out
                dataclasses.replace(nominal, target_rpy=(0.0, 0.0, math.radians(150.0)))):  # facing 30 deg away
        none = capture_witness(far, duration_s=60.0, ee_speed_max=0.05, tries=3)
        assert not none.captured and none.tries == 3 and none.time_s is None, none


def test_the_reach_check_counts_the_base_recoil_and_a_target_drifting_into_reach():
    import dataclasses

    from grapple.spec.scenario import load_scenario
    from plants.reach import capture_possible, capture_reachable, capture_witness

    exp4 = Path(__file__).resolve().parents[1] / "hil_scenarios" / "paper_exp4_moving_target.toml"
    config = dataclasses.replace(load_scenario(exp4).plant_config,
                                 target_position=(1.57, 0.15, 0.2))  # 10 cm further out, drifting in at 3.6 mm/s
    assert capture_reachable(dataclasses.replace(config, base_fixed=True))
    assert not capture_reachable(config)  # the floating base recoils as the arm reaches out
    assert not capture_reachable(config, t=30.0) and capture_reachable(config, t=60.0)
    # the witness: the direct path does not capture, a sampled via configuration does (it leaves the base
    # turned otherwise: the reach depends on the path), long before the capture pose itself is in reach
    witness = capture_witness(config, duration_s=90.0, ee_speed_max=0.05)
    assert witness.captured and witness.path > 0 and witness.time_s < 30.0, witness
    assert not capture_possible(config, duration_s=90.0, ee_speed_max=0.001)  # the EE could not get there in time


def test_the_witness_holds_at_the_tracking_pose_for_a_target_drifting_into_reach(monkeypatch):
    """Experiment 4's target 15 cm further out, drifting in at 3.6 mm/s: an entry flown at once reaches
    the zone only at the arm's stretch (singular), one that waits at the tracking pose for the target
    captures. Without the hold tries the witness would call it impossible (the planner, which waits
    there, captured it: a "!" on the reach map)."""
    import dataclasses

    import plants.reach
    from grapple.spec.scenario import load_scenario

    exp4 = Path(__file__).resolve().parents[1] / "hil_scenarios" / "paper_exp4_moving_target.toml"
    config = dataclasses.replace(load_scenario(exp4).plant_config, target_position=(1.62, 0.0, 0.2))
    witness = plants.reach.capture_witness(config, duration_s=90.0, ee_speed_max=0.05, tries=1)
    assert witness.captured and witness.path >= 1 and witness.time_s > 30.0, witness  # a hold try, after its hold
    monkeypatch.setattr(plants.reach, "WITNESS_HOLDS_S", ())
    assert not plants.reach.capture_possible(config, duration_s=90.0, ee_speed_max=0.05, tries=1)


def test_the_witness_keeps_the_ee_within_its_speed_bound_on_every_leg(monkeypatch):
    """The space robot's tumbling target pitched -30 deg: its handle turns out of the arm's reach after
    about 20 s. A via configuration flown at the joints' rate limits alone got the EE there first, at
    six times the EE speed bound (0.3 m/s for 2.6 s), and the witness called the capture possible, which
    no planner within the bound can make. Every leg keeps the bound now: no capture at 0.05 m/s, one
    at 0.1 m/s (the planner, too, captures it at that bound)."""
    import dataclasses
    import math

    from grapple.spec.scenario import load_scenario
    from plants.kinematic import KinematicPlant
    from plants.reach import capture_witness

    space = Path(__file__).resolve().parents[1] / "hil_scenarios" / "space_tumbling_target.toml"
    config = dataclasses.replace(load_scenario(space).plant_config, target_rpy=(0.0, math.radians(-30.0), math.pi))
    ee: list[tuple[float, np.ndarray]] = []
    advance = KinematicPlant.advance

    def recorded(plant, h):
        ee.append((plant.time, plant.truth().ee.position.copy()))
        advance(plant, h)

    monkeypatch.setattr(KinematicPlant, "advance", recorded)
    bounded = capture_witness(config, duration_s=90.0, ee_speed_max=0.05, tries=5)
    assert not bounded.captured, bounded
    times, positions = np.array([t for t, _ in ee]), np.array([p for _, p in ee])
    steps = np.diff(times) > 0  # a try's first step follows the last of the one before
    speeds = np.linalg.norm(np.diff(positions, axis=0), axis=1)[steps] / np.diff(times)[steps]
    assert speeds.max() <= 0.05 * 1.02, speeds.max()
    assert capture_witness(config, duration_s=90.0, ee_speed_max=0.1, tries=1).captured


def test_a_third_party_plant_registers_by_entry_point_and_every_command_can_name_it(tmp_path):
    """The plants are a registry (plants.PLANTS, python-can style): an installed package's entry point in
    `grapple.plants` adds a plant that the scenario schema, the CLI's choices and make_plant all know,
    with the robot it models."""
    import subprocess
    import sys

    (tmp_path / "toy_plant.py").write_text(
        "from plants.kinematic import KinematicPlant\n\n\nclass ToyPlant(KinematicPlant):\n    models_robot = 'rig'\n")
    info = tmp_path / "toy_plant-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-plant\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[grapple.plants]\ntoy = toy_plant:ToyPlant\n")
    scenario = tmp_path / "toy.toml"
    scenario.write_text((ROOT / "hil_scenarios" / "paper_exp3_capture_static.toml").read_text()
                        .replace('plant = "rig"', 'plant = "toy"'))
    env = {**__import__("os").environ, "PYTHONPATH": str(tmp_path)}
    probe = ("from plants import make_plant, plant_robots\nfrom grapple.spec.plant_names import plant_choices\n"
             "print(type(make_plant('toy')).__name__, plant_robots()['toy'], 'toy' in plant_choices())")
    said = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    assert said.stdout.split() == ["ToyPlant", "rig", "True"], said.stderr
    checked = subprocess.run([sys.executable, "-m", "grapple.cli", "validate", str(scenario)], cwd=ROOT, env=env,
                             capture_output=True, text=True, timeout=120)
    assert checked.returncode == 0 and "toy plant" in checked.stderr + checked.stdout, checked.stderr
