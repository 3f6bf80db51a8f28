"""run.mcap: a run (co-simulation or HIL) as ROS 2 messages in MCAP, for Foxglove, ROS 2 bag tools
and `mcap` readers, without our code. A HIL bridge's file has the joint, command, status and FMU
topics, and the bus traffic byte for byte (/can/frames grapple_msgs/msg/CanFrame, /zenoh/samples
grapple_msgs/msg/ZenohSample); no camera samples or TF (the bridge has no ground truth).

Topics (CDR-encoded, ROS 2 message definitions embedded as schemas):
- /joint_states            sensor_msgs/msg/JointState   measured angles and rates, every communication step
- /joint_commands          sensor_msgs/msg/JointState   the FMU's commanded rates (velocity), every step
- /planner/status          grapple_msgs/msg/PlannerStatus  phase, mode, fault, offset, capture error,
                                                        attempt, abort reason, every step
- /hand_eye/marker_pose    geometry_msgs/msg/PoseStamped  each camera sample as the FMU received it
                                                        (frame hand_eye_camera; valid samples only)
- /tf                      tf2_msgs/msg/TFMessage       world -> base, ee, target, capture_interface, at
                                                        the record rate (ground truth)
- /fmu/step                grapple_msgs/msg/FmuStep      every input the planner FMU was given before a step
                                                        and every output it gave after it (the channel's
                                                        metadata `inputs` and `outputs` name the columns:
                                                        [name, size] pairs)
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
FMU_STEP = "grapple_msgs/msg/FmuStep"
FMU_STEP_DEFINITION = """\
std_msgs/Header header
float64[] inputs
float64[] outputs
"""
FMU_STEP_TOPIC = "/fmu/step"
CAN_FRAME, ZENOH_SAMPLE = "grapple_msgs/msg/CanFrame", "grapple_msgs/msg/ZenohSample"
CAN_FRAME_DEFINITION = """\
std_msgs/Header header
uint32 id
bool is_extended
bool transmitted
uint8[] data
"""
ZENOH_SAMPLE_DEFINITION = """\
std_msgs/Header header
string key
uint8[] payload
"""
CAN_TOPIC, ZENOH_TOPIC = "/can/frames", "/zenoh/samples"
CHUNK_BYTES = 64 * 1024
FRAMES = ("ee", "interface", "target", "base")  # the Recorder's pose columns
TF_CHILD = {"ee": "ee", "interface": "capture_interface", "target": "target", "base": "base_link"}


@cache
def typestore() -> Typestore:
    """ROS 2 Humble's messages plus the planner's status message (built once per process)."""
    from rosbags.typesys import get_types_from_msg

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(PLANNER_STATUS_DEFINITION, PLANNER_STATUS))
    store.register(get_types_from_msg(FMU_STEP_DEFINITION, FMU_STEP))
    store.register(get_types_from_msg(CAN_FRAME_DEFINITION, CAN_FRAME))
    store.register(get_types_from_msg(ZENOH_SAMPLE_DEFINITION, ZENOH_SAMPLE))
    return store


@cache
def _definition(typename: str) -> bytes:
    """A message's definition with those it depends on, as an MCAP ros2msg schema holds it."""
    return typestore().generate_msgdef(typename, ros_version=2)[0].encode()


def _stamp(store: Typestore, t: float):
    Time = store.types["builtin_interfaces/msg/Time"]
    ns = int(round(t * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class RunMcap:
    """An open run.mcap: channels by key, ROS 2 messages serialised with the typestore, and the run's
    metadata (scenario, summary, the FMU) written at the end. Used as a context manager."""

    def __init__(self, path: Path):
        self.path, self.store = Path(path), typestore()
        self._file = open(self.path, "wb")
        # small chunks: a write cut short (a killed HIL process) loses only the chunk it was in
        self.writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=CHUNK_BYTES)
        self.writer.start(profile="ros2", library="grapple")
        self.ids: dict[str, int] = {}

    def channel(self, key: str, topic: str, typename: str, metadata: dict | None = None) -> None:
        schema = self.writer.register_schema(typename, "ros2msg", _definition(typename))
        self.ids[key] = self.writer.register_channel(topic, "cdr", schema, metadata or {})

    def put(self, key: str, t: float, message, typename: str, sequence: int) -> None:
        ns = int(round(t * 1e9))
        self.writer.add_message(self.ids[key], log_time=ns, data=self.store.serialize_cdr(message, typename),
                                publish_time=ns, sequence=sequence)

    def header(self, t: float, frame_id: str = ""):
        return self.store.types["std_msgs/msg/Header"](stamp=_stamp(self.store, t), frame_id=frame_id)

    def fmu_steps(self, io, times) -> None:
        """Every planner FMU step, inputs and outputs (what grapple replay feeds and checks)."""
        self.channel("fmu", FMU_STEP_TOPIC, FMU_STEP, {"inputs": json.dumps(io.inputs), "outputs": json.dumps(io.outputs)})
        FmuStep = self.store.types[FMU_STEP]
        for k, (t, given, got) in enumerate(zip(times, io.input_rows, io.output_rows, strict=True)):
            self.put("fmu", t, FmuStep(header=self.header(t), inputs=given, outputs=got), FMU_STEP, k)
        self.writer.add_metadata("fmu", {"file": io.fmu_file, "sha256": io.fmu_sha256, "step_s": repr(io.step_s),
                                         "parameters": json.dumps(io.parameters)})

    def finish(self, scenario_raw: dict, summary: dict) -> Path:
        scenario_text = json.dumps(scenario_raw, sort_keys=True, default=str)
        summary_text = json.dumps(summary, default=str)
        self.writer.add_metadata("scenario", {"name": str(summary.get("scenario")), "keys": scenario_text})
        self.writer.add_metadata("summary", {"summary.json": summary_text})
        self.writer.add_attachment(0, 0, "scenario.json", "application/json", scenario_text.encode())
        self.writer.add_attachment(0, 0, "summary.json", "application/json", summary_text.encode())
        self.writer.finish()
        return self.path

    def __enter__(self) -> RunMcap:
        return self

    def __exit__(self, *exc) -> None:
        self._file.close()


def write_mcap(path: Path, record) -> Path:
    """Write run.mcap from a co-simulation's RunRecord: its step table, camera samples, time series
    and FMU steps."""
    from grapple.records import PHASES
    from grapple.scenario import MODES

    steps, samples, series, joint_names = record.steps, record.samples, record.series, record.joint_names
    summary = record.summary
    with RunMcap(path) as out:
        T = out.store.types
        JointState, Status = T["sensor_msgs/msg/JointState"], T[PLANNER_STATUS]
        PoseStamped, Pose = T["geometry_msgs/msg/PoseStamped"], T["geometry_msgs/msg/Pose"]
        Point, Quaternion = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
        TFMessage, TransformStamped = T["tf2_msgs/msg/TFMessage"], T["geometry_msgs/msg/TransformStamped"]
        Transform, Vector3 = T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/Vector3"]
        mode = MODES.get(summary.get("mode"), 0)
        empty = np.zeros(0)
        out.channel("joints", "/joint_states", "sensor_msgs/msg/JointState")
        out.channel("commands", "/joint_commands", "sensor_msgs/msg/JointState")
        out.channel("status", "/planner/status", PLANNER_STATUS)
        out.channel("marker", "/hand_eye/marker_pose", "geometry_msgs/msg/PoseStamped")
        out.channel("tf", "/tf", "tf2_msgs/msg/TFMessage")
        n = len(joint_names)
        for k, row in enumerate(steps):
            t, phase, fault, _, _, captured, offset, close, attempt, abort, _, error = row[:12].tolist()
            q, qd, qd_cmd = row[12:12 + n], row[12 + n:12 + 2 * n], row[12 + 2 * n:12 + 3 * n]
            header = out.header(t)
            out.put("joints", t, JointState(header=header, name=joint_names, position=np.asarray(q, float),
                                            velocity=np.asarray(qd, float), effort=empty), "sensor_msgs/msg/JointState", k)
            out.put("commands", t, JointState(header=header, name=joint_names, position=empty,
                                              velocity=np.asarray(qd_cmd, float), effort=empty), "sensor_msgs/msg/JointState", k)
            out.put("status", t, Status(header=header, phase=int(phase), phase_name=PHASES[int(phase)], mode=mode,
                                        fault=int(fault), offset=float(offset), capture_error=float(error),
                                        attempt=int(attempt), abort_reason=int(abort), close_gripper=bool(close),
                                        captured=bool(captured)), PLANNER_STATUS, k)
        if record.fmu_io is not None:
            out.fmu_steps(record.fmu_io, steps[:, 0].tolist())
        for k, (t, position, quat) in enumerate(samples):
            pose = Pose(position=Point(x=float(position[0]), y=float(position[1]), z=float(position[2])),
                        orientation=Quaternion(x=float(quat[0]), y=float(quat[1]), z=float(quat[2]), w=float(quat[3])))
            out.put("marker", t, PoseStamped(header=out.header(t, "hand_eye_camera"), pose=pose),
                    "geometry_msgs/msg/PoseStamped", k)
        for k, t in enumerate(series["t"]):
            transforms = []
            for frame in FRAMES:
                x, y, z, qx, qy, qz, qw = (float(series[f"{frame}_{c}"][k]) for c in ("x", "y", "z", "qx", "qy", "qz", "qw"))
                transforms.append(TransformStamped(
                    header=out.header(float(t), "world"), child_frame_id=TF_CHILD[frame],
                    transform=Transform(translation=Vector3(x=x, y=y, z=z), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw))))
            out.put("tf", float(t), TFMessage(transforms=transforms), "tf2_msgs/msg/TFMessage", k)
        return out.finish(record.scenario_raw, summary)


def write_hil_mcap(path: Path, io, times: list[float], joint_names: list[str], traffic, scenario_raw: dict,
                   summary: dict) -> Path:
    """Write a HIL bridge's run.mcap: every FMU step, and from it the joint states the drives reported
    (the FMU's q and qd inputs), the commands and the planner's status (its outputs); and the bus
    traffic byte for byte (bus_adapters.traffic.Traffic: /can/frames, /zenoh/samples, stamped with the
    bridge's clock since the record began)."""
    from grapple.records import PHASES, variable_slices
    from grapple.scenario import MODES

    given = {name: io.input_rows[:, part] for name, part in variable_slices(io.inputs)}
    got = {name: io.output_rows[:, part] for name, part in variable_slices(io.outputs)}
    mode = MODES.get(summary.get("mode"), 0)
    with RunMcap(path) as out:
        T = out.store.types
        JointState, Status = T["sensor_msgs/msg/JointState"], T[PLANNER_STATUS]
        out.channel("joints", "/joint_states", "sensor_msgs/msg/JointState")
        out.channel("commands", "/joint_commands", "sensor_msgs/msg/JointState")
        out.channel("status", "/planner/status", PLANNER_STATUS)
        empty = np.zeros(0)
        for k, t in enumerate(times):
            header = out.header(t)
            out.put("joints", t, JointState(header=header, name=joint_names, position=given["q"][k],
                                            velocity=given["qd"][k], effort=empty), "sensor_msgs/msg/JointState", k)
            out.put("commands", t, JointState(header=header, name=joint_names, position=empty,
                                              velocity=got["qd_cmd"][k], effort=empty), "sensor_msgs/msg/JointState", k)
            phase = int(got["phase"][k, 0])
            out.put("status", t, Status(header=header, phase=phase, phase_name=PHASES[phase], mode=mode,
                                        fault=int(got["fault"][k, 0]), offset=float(got["offset"][k, 0]),
                                        capture_error=float(got["capture_error"][k, 0]), attempt=0, abort_reason=0,
                                        close_gripper=bool(got["close_gripper"][k, 0]), captured=False), PLANNER_STATUS, k)
        out.fmu_steps(io, times)
        CanFrame, ZenohSample = T[CAN_FRAME], T[ZENOH_SAMPLE]
        out.channel("can", CAN_TOPIC, CAN_FRAME)
        out.channel("zenoh", ZENOH_TOPIC, ZENOH_SAMPLE)
        for k, (t, can_id, extended, sent, data) in enumerate(list(traffic.frames)):  # a copy: bus threads may add
            out.put("can", t, CanFrame(header=out.header(t), id=can_id, is_extended=extended, transmitted=sent,
                                       data=np.frombuffer(data, np.uint8)), CAN_FRAME, k)
        for k, (t, key, payload) in enumerate(list(traffic.samples)):
            out.put("zenoh", t, ZenohSample(header=out.header(t), key=key, payload=np.frombuffer(payload, np.uint8)),
                    ZENOH_SAMPLE, k)
        return out.finish(scenario_raw, summary)
