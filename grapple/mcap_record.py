"""run.mcap: a co-simulation run as ROS 2 messages in MCAP, for Foxglove, ROS 2 bag tools and
`mcap` readers, without our code.

Topics (CDR-encoded, ROS 2 message definitions embedded as schemas):
- /joint_states            sensor_msgs/msg/JointState   measured angles and rates, every communication step
- /joint_commands          sensor_msgs/msg/JointState   the FMU's commanded rates (velocity), every step
- /planner/status          grapple_msgs/msg/PlannerStatus  phase, mode, fault, offset, capture error,
                                                        attempt, abort reason, every step
- /hand_eye/marker_pose    geometry_msgs/msg/PoseStamped  each camera sample as the FMU received it
                                                        (frame hand_eye_camera; valid samples only)
- /tf                      tf2_msgs/msg/TFMessage       world -> base, ee, target, capture_interface, at
                                                        the record rate (ground truth)
- /fmu/inputs, /fmu/outputs  grapple_msgs/msg/FmuValues   every input the planner FMU was given and every
                                                        output it gave, each step (the channel's metadata
                                                        `variables` names the columns: [name, size] pairs)
Metadata `scenario` (the scenario file's keys, as JSON), `summary` (summary.json) and `fmu` (the planner
FMU's file, its sha256, the step and the parameters set: what grapple replay needs), the first two also
as attachments. Messages are serialised with rosbags' typestore; the file is written by the mcap package.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

PLANNER_STATUS = "grapple_msgs/msg/PlannerStatus"
PLANNER_STATUS_DEFINITION = """\
std_msgs/Header header
uint8 phase
string phase_name
uint8 mode
uint8 fault
float64 offset
float64 capture_error
uint8 attempt
uint8 abort_reason
bool close_gripper
bool captured
"""
FMU_VALUES = "grapple_msgs/msg/FmuValues"
FMU_VALUES_DEFINITION = """\
std_msgs/Header header
float64[] values
"""
FMU_INPUTS, FMU_OUTPUTS = "/fmu/inputs", "/fmu/outputs"
CHUNK_BYTES = 64 * 1024
FRAMES = ("ee", "interface", "target", "base")  # the Recorder's pose columns
TF_CHILD = {"ee": "ee", "interface": "capture_interface", "target": "target", "base": "base_link"}


@cache
def typestore() -> Typestore:
    """ROS 2 Humble's messages plus the planner's status message (built once per process)."""
    from rosbags.typesys import get_types_from_msg

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(PLANNER_STATUS_DEFINITION, PLANNER_STATUS))
    store.register(get_types_from_msg(FMU_VALUES_DEFINITION, FMU_VALUES))
    return store


@cache
def _definition(typename: str) -> bytes:
    """A message's definition with those it depends on, as an MCAP ros2msg schema holds it."""
    return typestore().generate_msgdef(typename, ros_version=2)[0].encode()


def _stamp(store: Typestore, t: float):
    Time = store.types["builtin_interfaces/msg/Time"]
    ns = int(round(t * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def write_mcap(path: Path, record) -> Path:
    """Write run.mcap from a RunRecord: its step table, camera samples and time series."""
    from grapple.records import PHASES
    from grapple.scenario import MODES

    steps, samples, series, joint_names = record.steps, record.samples, record.series, record.joint_names
    summary, scenario_raw = record.summary, record.scenario_raw
    store = typestore()
    T = store.types
    Header, JointState = T["std_msgs/msg/Header"], T["sensor_msgs/msg/JointState"]
    Status = T[PLANNER_STATUS]
    PoseStamped, Pose = T["geometry_msgs/msg/PoseStamped"], T["geometry_msgs/msg/Pose"]
    Point, Quaternion = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    TFMessage, TransformStamped = T["tf2_msgs/msg/TFMessage"], T["geometry_msgs/msg/TransformStamped"]
    Transform, Vector3 = T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/Vector3"]
    mode = MODES.get(summary.get("mode"), 0)
    empty = np.zeros(0)
    with open(path, "wb") as f:
        # small chunks: a write cut short (a killed HIL process) loses only the chunk it was in
        writer = Writer(f, compression=CompressionType.ZSTD, chunk_size=CHUNK_BYTES)
        writer.start(profile="ros2", library="grapple")

        def channel(topic: str, typename: str, metadata: dict | None = None) -> int:
            schema = writer.register_schema(typename, "ros2msg", _definition(typename))
            return writer.register_channel(topic, "cdr", schema, metadata or {})

        ids = {"joints": channel("/joint_states", "sensor_msgs/msg/JointState"),
               "commands": channel("/joint_commands", "sensor_msgs/msg/JointState"),
               "status": channel("/planner/status", PLANNER_STATUS),
               "marker": channel("/hand_eye/marker_pose", "geometry_msgs/msg/PoseStamped"),
               "tf": channel("/tf", "tf2_msgs/msg/TFMessage")}
        io = record.fmu_io
        if io is not None:  # the planner FMU's every input and output: what grapple replay feeds and checks
            ids["inputs"] = channel(FMU_INPUTS, FMU_VALUES, {"variables": json.dumps(io.inputs)})
            ids["outputs"] = channel(FMU_OUTPUTS, FMU_VALUES, {"variables": json.dumps(io.outputs)})

        def put(key: str, t: float, message, typename: str, sequence: int) -> None:
            ns = int(round(t * 1e9))
            writer.add_message(ids[key], log_time=ns, data=store.serialize_cdr(message, typename), publish_time=ns,
                               sequence=sequence)

        n = len(joint_names)
        for k, row in enumerate(steps):
            t, phase, fault, _, _, captured, offset, close, attempt, abort, _, error = row[:12].tolist()
            q, qd, qd_cmd = row[12:12 + n], row[12 + n:12 + 2 * n], row[12 + 2 * n:12 + 3 * n]
            header = Header(stamp=_stamp(store, t), frame_id="")
            put("joints", t, JointState(header=header, name=joint_names, position=np.asarray(q, float),
                                        velocity=np.asarray(qd, float), effort=empty), "sensor_msgs/msg/JointState", k)
            put("commands", t, JointState(header=header, name=joint_names, position=empty,
                                          velocity=np.asarray(qd_cmd, float), effort=empty), "sensor_msgs/msg/JointState", k)
            put("status", t, Status(header=header, phase=int(phase), phase_name=PHASES[int(phase)], mode=mode,
                                    fault=int(fault), offset=float(offset), capture_error=float(error),
                                    attempt=int(attempt), abort_reason=int(abort), close_gripper=bool(close),
                                    captured=bool(captured)), PLANNER_STATUS, k)
        if io is not None:
            FmuValues = T[FMU_VALUES]
            for k, (t, given, got) in enumerate(zip(steps[:, 0].tolist(), io.input_rows, io.output_rows, strict=True)):
                header = Header(stamp=_stamp(store, t), frame_id="")
                put("inputs", t, FmuValues(header=header, values=given), FMU_VALUES, k)
                put("outputs", t, FmuValues(header=header, values=got), FMU_VALUES, k)
            writer.add_metadata("fmu", {"file": io.fmu_file, "sha256": io.fmu_sha256, "step_s": repr(io.step_s),
                                        "parameters": json.dumps(io.parameters)})
        for k, (t, position, quat) in enumerate(samples):
            header = Header(stamp=_stamp(store, t), frame_id="hand_eye_camera")
            pose = Pose(position=Point(x=float(position[0]), y=float(position[1]), z=float(position[2])),
                        orientation=Quaternion(x=float(quat[0]), y=float(quat[1]), z=float(quat[2]), w=float(quat[3])))
            put("marker", t, PoseStamped(header=header, pose=pose), "geometry_msgs/msg/PoseStamped", k)
        for k, t in enumerate(series["t"]):
            transforms = []
            for frame in FRAMES:
                x, y, z, qx, qy, qz, qw = (float(series[f"{frame}_{c}"][k]) for c in ("x", "y", "z", "qx", "qy", "qz", "qw"))
                transforms.append(TransformStamped(
                    header=Header(stamp=_stamp(store, float(t)), frame_id="world"), child_frame_id=TF_CHILD[frame],
                    transform=Transform(translation=Vector3(x=x, y=y, z=z),
                                        rotation=Quaternion(x=qx, y=qy, z=qz, w=qw))))
            put("tf", float(t), TFMessage(transforms=transforms), "tf2_msgs/msg/TFMessage", k)
        scenario_text = json.dumps(scenario_raw, sort_keys=True, default=str)
        summary_text = json.dumps(summary, default=str)
        writer.add_metadata("scenario", {"name": str(summary.get("scenario")), "keys": scenario_text})
        writer.add_metadata("summary", {"summary.json": summary_text})
        writer.add_attachment(0, 0, "scenario.json", "application/json", scenario_text.encode())
        writer.add_attachment(0, 0, "summary.json", "application/json", summary_text.encode())
        writer.finish()
    return path
