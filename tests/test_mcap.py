"""run.mcap: every message decodes with mcap-ros2-support (no Grapple code) to the run's own values."""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from grapple.cosim import CoSimulation
from grapple.records import write_run
from grapple.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def test_a_cosimulation_run_writes_an_mcap_that_ros2_readers_decode(fmus, tmp_path):
    scenario = load_scenario(ROOT / "hil_scenarios" / "paper_exp4_moving_target.toml").with_overrides(plant="kinematic")
    with CoSimulation(scenario, fmus[("rig", 3)]) as cosim:
        record = cosim.run()
    write_run(record, tmp_path / "run", figures=False)
    topics = collections.defaultdict(list)
    with open(tmp_path / "run" / "run.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            topics[channel.topic].append((schema.name, message.log_time, decoded))
        f.seek(0)
        reader = make_reader(f)
        assert {m.name for m in reader.iter_metadata()} == {"scenario", "summary", "fmu"}
        assert {a.name for a in reader.iter_attachments()} == {"scenario.json", "summary.json"}
    steps, n = record.steps, len(record.joint_names)
    assert len(topics["/joint_states"]) == len(topics["/joint_commands"]) == len(topics["/planner/status"]) == len(steps)
    assert topics["/joint_states"][0][0] == "sensor_msgs/msg/JointState"
    for k in (0, len(steps) // 2, len(steps) - 1):  # the decoded values are the recorded ones
        _, log_time, joints = topics["/joint_states"][k]
        assert log_time == round(steps[k][0] * 1e9)
        assert list(joints.name) == record.joint_names and np.allclose(joints.position, steps[k][12:12 + n])
        assert np.allclose(topics["/joint_commands"][k][2].velocity, steps[k][12 + 2 * n:])
        status = topics["/planner/status"][k][2]
        assert status.phase == steps[k][1] and status.attempt == steps[k][8]
    phases = [s[2].phase_name for s in topics["/planner/status"]]
    assert phases[-1] == "HOLD" and "ENTER" in phases
    assert len(topics["/hand_eye/marker_pose"]) == len(record.samples) > 0
    tf = topics["/tf"]
    assert len(tf) == len(record.series["t"])
    k = len(tf) // 2
    ee = next(t for t in tf[k][2].transforms if t.child_frame_id == "ee")
    assert np.isclose(ee.transform.translation.x, record.series["ee_x"][k])
    assert np.isclose(ee.transform.rotation.w, record.series["ee_qw"][k])
