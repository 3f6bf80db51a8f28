"""The compiled pair loop (planner and plant FMU stepped by grapple/fmi/pair_loop.c, records made in bulk)
against the step-by-step loop on the same scenario, and the clearance bound that lets a kinematic
plant skip pybullet queries, against a query at every step."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as pb
import pytest

from grapple.cosim.master import CoSimulation
from grapple.fmi.fmu import FmuCallError
from grapple.records.run_record import WALL_CLOCK_KEYS
from grapple.spec.scenario import load_scenario
from plants import make_plant
from plants.base import CLEARANCE_CAP_M
from plants.clearance import Clearance
from plants.config import PlantConfig

ROOT = Path(__file__).resolve().parents[1]


def _both_loops(scenario, planner: Path):
    """The same run through the compiled loop and through the step-by-step one (an on_step callback
    keeps a run in Python). The compiled run's clearance series used the EE frame's bound (the plant
    FMU's EE poses are pybullet's)."""
    with CoSimulation(scenario, planner) as cosim:
        compiled = cosim.run()
        assert cosim.plant.clearances.ee_disagreements == 0
    with CoSimulation(scenario, planner) as cosim:
        stepped = cosim.run(on_step=lambda t, values: None)
    return compiled, stepped


@pytest.mark.parametrize(("name", "robot", "version"), [
    ("paper_exp4_moving_target", "rig", 3), ("paper_exp1_direct", "rig", 2), ("space_tumbling_target", "space", 3)])
def test_the_compiled_pair_loop_records_what_the_step_by_step_loop_records(fmus, plant_fmus, name, robot, version):
    """Summary equal key for key; step table, camera samples and time series equal to rounding
    (paper_exp1_direct hits the target: the contact count is compared too)."""
    scenario = load_scenario(ROOT / "hil_scenarios" / f"{name}.toml").with_overrides(
        plant=f"fmu:{plant_fmus[(robot, version)]}", fmi_version=version)
    compiled, stepped = _both_loops(scenario, fmus[(robot, version)])
    a = {k: v for k, v in compiled.summary.items() if k not in WALL_CLOCK_KEYS}
    b = {k: v for k, v in stepped.summary.items() if k not in WALL_CLOCK_KEYS}
    assert a == b
    if name == "paper_exp1_direct":
        assert a["contact_steps"] > 0 and not a["captured"]
    else:
        assert a["captured"] and not a["contact_before_capture"]
    assert compiled.steps.shape == stepped.steps.shape
    np.testing.assert_allclose(compiled.steps, stepped.steps, rtol=0, atol=1e-12)
    assert len(compiled.samples) == len(stepped.samples) > 0
    for (t1, p1, q1), (t2, p2, q2) in zip(compiled.samples, stepped.samples, strict=True):
        assert t1 == t2 and np.array_equal(p1, p2) and np.array_equal(q1, q2)
    assert list(compiled.series) == list(stepped.series)
    for key in stepped.series:
        np.testing.assert_allclose(compiled.series[key], stepped.series[key], rtol=0, atol=1e-12, err_msg=key)
    np.testing.assert_array_equal(compiled.commands, stepped.commands)


def test_a_failing_fmu_call_in_the_compiled_loop_raises_and_names_the_call(fmus, plant_fmus):
    from grapple.fmi.pair_loop import PairLoop
    from grapple.spec.plant_names import TRUTH

    scenario = load_scenario(ROOT / "hil_scenarios" / "paper_exp3_capture_static.toml").with_overrides(
        plant=f"fmu:{plant_fmus[('rig', 3)]}")
    with CoSimulation(scenario, fmus[("rig", 3)]) as cosim:
        loop = PairLoop((cosim.fmu, cosim.plant.fmu), (["qd_cmd", "close_gripper"], ["q", *TRUTH[:1]]),
                        ({"q": "q"}, {"qd_cmd": "qd_cmd", "close_gripper": "close_gripper"}))
        rows, terminated = loop.run(0.02, 3)
        assert rows.shape == (3, loop.width) and not terminated
        assert np.array_equal(rows[-1, loop.slots[(1, "q")]], cosim.plant.fmu.get(["q"])["q"])
        loop._structs[1].time += 1.0  # the plant FMU is asked to step from the wrong time
        with pytest.raises(FmuCallError, match=r"GrapplePlant_rig_fmi3\.fmu: doStep at t = 1\.06"):
            loop.run(0.02, 2)
        with pytest.raises(KeyError, match="not among the outputs"):
            PairLoop((cosim.fmu, cosim.plant.fmu), (["qd_cmd"], []), ({"q": "q"}, {}))


def test_the_compiled_kinematic_plant_is_found_beside_the_planner_fmu(fmus, plant_fmus, tmp_path):
    import shutil

    from grapple.spec.scenario import ScenarioError

    scenario = load_scenario(ROOT / "hil_scenarios" / "paper_exp3_capture_static.toml").with_overrides(
        plant="kinematic-fmu")
    alone = tmp_path / "alone"
    alone.mkdir()
    planner = Path(shutil.copy(fmus[("rig", 3)], alone))
    with pytest.raises(ScenarioError, match=r"GrapplePlant_rig_fmi3\.fmu, which is not in .*grapple build --kind plant"):
        CoSimulation(scenario, planner)
    shutil.copy(plant_fmus[("rig", 3)], alone)
    with CoSimulation(scenario, planner) as cosim:
        record = cosim.run()
    assert record.summary["plant"] == "kinematic-fmu" and record.summary["captured"]
    assert not record.summary["contact_before_capture"]


def _sweep_states(plant, clearance: Clearance, n: int, rng) -> np.ndarray:
    """Configurations that carry the target from 30 cm in front of the gripper through it and out,
    with the arm and fingers moving and the target turning: far, near and overlapping rows."""
    truth = plant.truth()
    robot = plant.robot
    q0 = np.concatenate([truth.q, np.zeros(len(robot.finger_joints))])
    axis = truth.ee.rotation[:, 0]
    s0 = clearance.state(truth, q0)
    nj = len(clearance.joints)
    states = np.repeat(s0[None], n, axis=0)
    u = np.linspace(0, 1, n)
    start = truth.ee.position + axis * (0.3 + robot.capture_offset) - (truth.interface.position - truth.target.position)
    states[:, 7 + nj:10 + nj] = start - np.outer(u, axis) * 0.45 + rng.normal(0, 1e-3, (n, 3)).cumsum(axis=0) * 0.1
    states[:, 7:7 + len(robot.arm_joints)] += np.outer(np.sin(6 * u), rng.normal(0, 0.05, len(robot.arm_joints)))
    states[:, 7 + len(robot.arm_joints):7 + nj] = robot.finger_travel * (0.5 + 0.5 * np.sin(9 * u))[:, None]
    yaw = 0.3 * np.sin(4 * u)
    turn = np.column_stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)])
    q = s0[10 + nj:14 + nj]
    x1, y1, z1, w1 = turn.T  # turn * q (xyzw)
    x2, y2, z2, w2 = q
    states[:, 10 + nj:14 + nj] = np.column_stack([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                                                  w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2])
    return states


@pytest.mark.parametrize("robot", ["rig", "space"])
def test_skipping_clearance_queries_changes_no_answer(robot):
    """Over configurations that come from far through contact and back out: touching at every row and
    the clearance at every third row equal a whole-body query at every row, with far fewer queries;
    knowing the EE frame's poses skips more, and EE poses that are not the model's are caught (the
    series falls back to the chain's bound and still answers exactly)."""
    rng = np.random.default_rng(5)
    plant = make_plant("kinematic")
    try:
        plant.reset(PlantConfig(robot=robot))
        clearance = Clearance(plant.scene, plant.robot)
        states = _sweep_states(plant, clearance, 600, rng)
        values_at = np.arange(0, 600, 3)
        touch_at = np.ones(600, dtype=bool)
        expected, ee_poses = [], []
        for state in states:
            clearance._pose(state)
            ee_poses.append(plant.scene.poses(plant.scene.robot, (plant.robot.ee_link,)))
            full = pb.getClosestPoints(plant.scene.robot.uid, plant.scene.target.uid, CLEARANCE_CAP_M,
                                       physicsClientId=plant.scene.client)
            expected.append(max(0.0, min((p[8] for p in full), default=CLEARANCE_CAP_M)))
        expected, ee_poses = np.array(expected), np.array(ee_poses)
        assert (expected <= 0).sum() >= 20 and (expected >= CLEARANCE_CAP_M).sum() >= 100  # it did touch, and was far
        queries = {}
        for case, poses in (("chain", None), ("ee", ee_poses), ("wrong ee", ee_poses + [0.01, 0, 0, 0, 0, 0, 0])):
            clearance.reset()
            before = clearance.queries
            touching, values = clearance.series(states, values_at, touch_at, poses)
            queries[case] = clearance.queries - before
            assert np.array_equal(touching, expected <= 0.0), case
            np.testing.assert_allclose(values, expected[values_at], rtol=0, atol=1e-12, err_msg=case)
        assert queries["chain"] < 0.5 * 600 * len(clearance.pairs)
        assert queries["ee"] < queries["chain"], queries
        assert queries["wrong ee"] == queries["chain"] and clearance.ee_disagreements == 1, queries
        # the one-state-at-a-time path (the Python plants' per-step use) agrees too
        clearance.reset()
        assert [clearance.touching(s) for s in states] == list(expected <= 0.0)
        clearance.reset()
        online = [clearance.value(states[k]) for k in values_at]
        np.testing.assert_allclose(online, expected[values_at], rtol=0, atol=1e-12)
    finally:
        plant.close()


@pytest.mark.parametrize(("robot", "version", "shadow"), [("rig", 2, False), ("rig", 3, False), ("space", 3, False),
                                                       ("rig", 3, True), ("space", 3, True)])
def test_the_compiled_planner_step_gives_what_fmpy_gives(fmus, robot, version, shadow):
    """PlannerIo steps the planner through pair_loop.c (one call per step): over the canned sequence,
    every output of every step equals that of fmpy's own set, doStep and get on a second instance;
    also with the HIL bridge's ShadowStep (a third instance) stepped before each step, on the inputs
    last given, as the bridge warms the FMU before the rig's tick."""
    from grapple.fmi.fmu import PlannerFmu
    from grapple.fmi.planner_io import SAFE_STOP, PlannerIo, ShadowStep
    from plants.readings import Readings
    from tests.fmu_sequence import H, input_sequence

    compiled, reference = (PlannerFmu(fmus[(robot, version)], name) for name in ("compiled", "reference"))
    warmer = None
    try:
        sequence = input_sequence(compiled.n_joints, 300)
        for fmu in (compiled, reference):
            fmu.initialize()
        io = PlannerIo(compiled, extra_inputs=("stop_request",))
        if shadow:
            warmer = ShadowStep(io, {}, "shadow")
        phases = set()
        for k, inputs in enumerate(sequence):
            readings = Readings(**{name: np.asarray(value) if isinstance(value, list) else value
                                   for name, value in inputs.items() if name != "stop_request"})
            if warmer is not None:
                warmer.step(H)
            io.give(readings, stop_request=inputs["stop_request"])
            got = io.step(k * H, H)
            reference.set(inputs)
            reference.step(H)
            expected = reference.get(list(io.output_names))
            for name in io.output_names:
                np.testing.assert_array_equal(got[name], expected[name], err_msg=f"{name} at step {k}")
            phases.add(int(got["phase"][0]))
        assert len(phases) >= 2 and int(SAFE_STOP) in phases  # the sequence ends in the planner's safe stop
        times, inputs_log, outputs_log = io.take()
        assert len(times) == len(sequence) and inputs_log.shape[0] == outputs_log.shape[0] == len(sequence)
        assert compiled.time == pytest.approx(len(sequence) * H)
        if warmer is not None:  # it stepped each time, on the inputs the real instance was last given
            warmer.step(H)
            assert warmer.failed is None and warmer.fmu.time == pytest.approx((len(sequence) + 1) * H)
            np.testing.assert_array_equal(warmer.loop.row[:warmer.loop.n_inputs], io.loop.row[:io.loop.n_inputs])
    finally:
        compiled.close()
        reference.close()
        if warmer is not None:
            warmer.close()
