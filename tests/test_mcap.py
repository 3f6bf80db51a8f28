"""run.mcap: every message decodes with mcap-ros2-support (no Grapple code) to the run's own values."""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from grapple.cosim.master import CoSimulation
from grapple.records.mcap_record import variable_slices
from grapple.records.run_folder import write_run
from grapple.records.run_record import JOINTS_AT
from grapple.spec.scenario import load_scenario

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
    from grapple.records.run_record import PHASES

    io = record.fmu_io
    given = dict(variable_slices(io.inputs))
    measured = io.input_rows[:, given["q"]], io.input_rows[:, given["qd"]]  # the joint states as the FMU was given them
    for k, row in enumerate(steps):  # every decoded value is the recorded one, bit for bit
        _, log_time, joints = topics["/joint_states"][k]
        assert log_time == round(row[0] * 1e9) == joints.header.stamp.sec * 10**9 + joints.header.stamp.nanosec
        assert list(joints.name) == record.joint_names and len(joints.effort) == 0
        assert np.array_equal(joints.position, measured[0][k]) and np.array_equal(joints.velocity, measured[1][k])
        command = topics["/joint_commands"][k][2]
        assert np.array_equal(command.velocity, row[JOINTS_AT + 2 * n:]) and len(command.position) == 0
        status = topics["/planner/status"][k][2]
        assert (status.phase, status.phase_name, status.fault, status.attempt, status.abort_reason) == (
            row[1], PHASES[int(row[1])], row[2], row[8], row[9])
        assert (status.offset, status.capture_error, status.close_gripper, status.captured) == (
            row[6], row[10], bool(row[7]), bool(row[5]))
    fmu_blocks = topics["/fmu/steps"]  # blocks of 50 steps, the last one shorter
    assert len(fmu_blocks) == -(-len(steps) // 50) and all(len(m[2].times) == 50 for m in fmu_blocks[:-1])
    assert all(log_time == round(m.times[0] * 1e9) for _, log_time, m in fmu_blocks)
    assert np.array_equal(np.concatenate([m[2].times for m in fmu_blocks]), steps[:, 0])
    assert np.array_equal(np.concatenate([m[2].inputs for m in fmu_blocks]), io.input_rows.ravel())
    assert np.array_equal(np.concatenate([m[2].outputs for m in fmu_blocks]), io.output_rows.ravel())
    for (_, log_time, pose), (t, position, quat) in zip(topics["/hand_eye/marker_pose"], record.samples, strict=True):
        assert log_time == round(t * 1e9) and pose.header.frame_id == "hand_eye_camera"
        p, q = pose.pose.position, pose.pose.orientation
        assert [p.x, p.y, p.z, q.x, q.y, q.z, q.w] == [*map(float, position), *map(float, quat)]
    phases = [s[2].phase_name for s in topics["/planner/status"]]
    assert phases[-1] == "HOLD" and "ENTER" in phases
    assert len(topics["/hand_eye/marker_pose"]) == len(record.samples) > 0
    tf = topics["/tf"]
    assert len(tf) == len(record.series["t"])
    series = record.series
    for k, (_, _, message) in enumerate(tf):
        assert [t.child_frame_id for t in message.transforms] == ["ee", "capture_interface", "target", "base_link",
                                                                  "urdf/base_link", "urdf/target_body"]
        for transform, frame in zip(message.transforms, ("ee", "interface", "target", "base", "base", "target"), strict=True):
            v, r = transform.transform.translation, transform.transform.rotation
            assert transform.header.frame_id == "world"
            assert [v.x, v.y, v.z, r.x, r.y, r.z, r.w] == [float(series[f"{frame}_{c}"][k])
                                                            for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    (camera,) = topics["/tf_static"][0][2].transforms
    assert (camera.header.frame_id, camera.child_frame_id) == ("ee", "hand_eye_camera")
    assert np.allclose([camera.transform.translation.x, camera.transform.rotation.w], record.geometry["camera_in_ee"][::6])
    for topic, file in zip(("/robot_description", "/target_description"), record.robot_files, strict=True):
        assert topics[topic][0][2].data == Path(file).read_text() and "<robot" in topics[topic][0][2].data


def test_the_foxglove_layout_names_only_topics_and_fields_a_run_mcap_has(fmus, tmp_path):
    """docs/foxglove_layout.json: every topic its panels and layers read is in a co-simulation's run.mcap,
    and every message path names a field of that topic's messages."""
    import json
    import re

    layout = json.loads((ROOT / "docs" / "foxglove_layout.json").read_text())
    scenario = load_scenario(ROOT / "hil_scenarios" / "paper_exp3_capture_static.toml").with_overrides(plant="kinematic")
    with CoSimulation(scenario, fmus[("rig", 3)]) as cosim:
        record = cosim.run()
    write_run(record, tmp_path / "run", figures=False)
    first = {}
    with open(tmp_path / "run" / "run.mcap", "rb") as f:
        for _, channel, _, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            first.setdefault(channel.topic, decoded)
    wanted: set[str] = set()
    paths = []
    for config in layout["configById"].values():
        wanted |= set(config.get("topics", {}))
        for layer in config.get("layers", {}).values():
            wanted |= {layer[k] for k in ("topic", "jointStatesTopic") if layer.get(k)}
        paths += [p["value"] for p in config.get("paths", [])] + ([config["topicPath"]] if "topicPath" in config else [])
    for path in paths:
        topic, _, field = path.partition(".")
        wanted.add(topic)
        if field:
            name, index = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", field).groups()
            value = getattr(first[topic], name)  # AttributeError: a field the message does not have
            assert index is None or int(index) < 6 or len(value) > int(index)
    assert wanted and wanted <= set(first), wanted - set(first)
    prefixes = {layer["framePrefix"] for config in layout["configById"].values()
                for layer in config.get("layers", {}).values() if layer["layerId"] == "foxglove.Urdf"}
    tf_children = {t.child_frame_id for t in first["/tf"].transforms}
    assert {f"{p}{root}" for p in prefixes for root in ("base_link", "target_body")} <= tf_children  # models placed
