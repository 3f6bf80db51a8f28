"""run.mcap: a run (co-simulation or HIL) as ROS 2 messages in MCAP, for Foxglove, ROS 2 bag tools
and `mcap` readers, without our code. A HIL bridge's file (HilRecord, written block by block while
the rehearsal runs) has the joint, command, status and FMU topics, and the bus traffic byte for
byte (/can/frames grapple_msgs/msg/CanFrame, /zenoh/samples grapple_msgs/msg/ZenohSample); no
camera samples or TF (the bridge has no ground truth).

Topics (CDR-encoded, ROS 2 message definitions embedded as schemas):
- /joint_states            sensor_msgs/msg/JointState   measured angles and rates, every communication step
- /joint_commands          sensor_msgs/msg/JointState   the FMU's commanded rates (velocity), every step
- /planner/status          grapple_msgs/msg/PlannerStatus  phase, mode, fault, offset, capture error,
                                                        attempt, abort reason, every step
- /hand_eye/marker_pose    geometry_msgs/msg/PoseStamped  each camera sample as the FMU received it
                                                        (frame hand_eye_camera; valid samples only)
- /tf                      tf2_msgs/msg/TFMessage       world -> base_link, ee, target, capture_interface
                                                        (and urdf/base_link, urdf/target_body: the models'
                                                        roots), at the record rate (ground truth)
- /tf_static               tf2_msgs/msg/TFMessage       ee -> hand_eye_camera (the FMU's camera extrinsics)
- /robot_description, /target_description  std_msgs/msg/String  the URDFs, once (a viewer draws them)
- /fmu/steps               grapple_msgs/msg/FmuSteps     every input the planner FMU was given before a step
                                                        and every output it gave after it, a block of steps
                                                        a message (FMU_BLOCK_STEPS; a HIL record block's):
                                                        their times, then the rows one after another (the
                                                        channel's metadata `inputs` and `outputs` name the
                                                        columns: [name, size] pairs). Only grapple replay
                                                        reads them: blocks cost a message each, not a step
Metadata `scenario` (the scenario file's keys, as JSON), `summary` (summary.json) and `fmu` (the planner
FMU's file, its sha256, the step and the parameters set: what grapple replay needs), the first two also
as attachments. Messages are serialised with rosbags' typestore (per topic in bulk, CdrBatch: rosbags
lays out one message, numpy fills in the numbers of all). The file is written by Foxglove's SDK
(foxglove-sdk, its MCAP writer in compiled code: a message costs half what the mcap package's pure
Python Writer takes, bench/cosim_rtf.py) and read by the mcap package (grapple replay, export-can, the
tests).
"""

from __future__ import annotations

import json
import logging
from functools import cache
from pathlib import Path

import foxglove
import numpy as np
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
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
FMU_STEPS = "grapple_msgs/msg/FmuSteps"
FMU_STEPS_DEFINITION = """\
std_msgs/Header header
float64[] times
float64[] inputs
float64[] outputs
"""
FMU_STEPS_TOPIC = "/fmu/steps"
FMU_BLOCK_STEPS = 50  # FMU steps per /fmu/steps message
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
JOINT_STATE = "sensor_msgs/msg/JointState"
STAMP = {"sec": ("<u4", 1), "nanosec": ("<u4", 1)}  # a header's stamp, as CdrBatch leaves
STATUS_LEAVES = STAMP | {"fault": ("<u1", 1), "offset": ("<f8", 1), "capture_error": ("<f8", 1), "attempt": ("<u1", 1),
                         "abort_reason": ("<u1", 1), "close_gripper": ("?", 1), "captured": ("?", 1)}
CHUNK_BYTES = 64 * 1024
# /tf: (the Recorder's pose columns, the child frame). The urdf/ frames carry the robot and target models of
# /robot_description and /target_description (a viewer's URDF layer with frame prefix urdf/), apart from the
# truth frames, which the models would otherwise give a second parent.
TF_FRAMES = (("ee", "ee"), ("interface", "capture_interface"), ("target", "target"), ("base", "base_link"),
             ("base", "urdf/base_link"), ("target", "urdf/target_body"))
CAMERA_FRAME = "hand_eye_camera"
# The SDK logs each message its writer cannot write; RunMcap raises the first failed write's OSError itself
logging.getLogger("foxglove").setLevel(logging.CRITICAL)


@cache
def typestore() -> Typestore:
    """ROS 2 Humble's messages plus the planner's status message (built once per process)."""
    from rosbags.typesys import get_types_from_msg

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(PLANNER_STATUS_DEFINITION, PLANNER_STATUS))
    store.register(get_types_from_msg(FMU_STEPS_DEFINITION, FMU_STEPS))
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


# two values of each leaf type whose every byte differs: serialising the template with one and then the
# other shows exactly the bytes of that leaf
_PATTERNS = {np.dtype("<f8"): (b"\x01" * 8, b"\x02" * 8), np.dtype("<u4"): (b"\x01" * 4, b"\x02" * 4),
             np.dtype("<u1"): (b"\x01", b"\x02"), np.dtype("?"): (b"\x00", b"\x01")}


class CdrBatch:
    """Many messages of one type and one shape (the same string and sequence lengths: a run's joint
    states, its FMU steps) serialised at once. rosbags serialises a template message; each numeric
    leaf's bytes are found by serialising it again with that leaf changed; the messages are copies of
    the template with their numbers written there, as rows of a numpy array. The layout is rosbags'
    (CDR, little-endian, with its alignment); tests/test_mcap.py decodes every message back.

    `build(leaf_values)` makes the message from each leaf's values (a 1-D array of `count` items);
    `leaves` names each leaf's dtype and count."""

    def __init__(self, store: Typestore, typename: str, build, leaves: dict[str, tuple[str, int]]):
        self.leaves = {name: (np.dtype(dtype), count) for name, (dtype, count) in leaves.items()}

        def serialised(changed: str | None) -> np.ndarray:
            values = {name: np.frombuffer(_PATTERNS[dtype][name == changed] * count, dtype)
                      for name, (dtype, count) in self.leaves.items()}
            return np.frombuffer(store.serialize_cdr(build(values), typename), np.uint8)

        self.template = serialised(None)
        self.offsets = {}
        for name, (dtype, count) in self.leaves.items():
            other = serialised(name)
            where = np.flatnonzero(other != self.template)
            size = dtype.itemsize * count
            if other.size != self.template.size or where.size != size or where[-1] - where[0] != size - 1:
                raise ValueError(f"{typename}.{name}: not a fixed-size leaf of {size} bytes")
            self.offsets[name] = int(where[0])

    def rows(self, values: dict[str, np.ndarray]) -> np.ndarray:
        """The serialised messages, one per row: `values[leaf]` has a row of `count` items per message."""
        n = len(next(iter(values.values())))
        out = np.tile(self.template, (n, 1))
        for name, (dtype, count) in self.leaves.items():
            column = np.ascontiguousarray(np.asarray(values[name]).reshape(n, count), dtype=dtype)
            start, size = self.offsets[name], dtype.itemsize * count
            out[:, start:start + size] = column.view(np.uint8).reshape(n, size)
        return out


def stamps(times: np.ndarray) -> dict[str, np.ndarray]:
    """builtin_interfaces/msg/Time leaves for times in seconds."""
    ns = np.round(np.asarray(times, dtype=float) * 1e9).astype(np.int64)
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


class _McapFile:
    """The file the SDK's writer writes run.mcap through, keeping the first OSError a write raised
    (the writer itself tells only that a write failed, and that later)."""

    def __init__(self, path: Path):
        self._file, self.error = open(path, "wb"), None

    def _kept(self, call, *args):
        try:
            return call(*args)
        except OSError as exc:
            self.error = self.error or exc
            raise

    def write(self, data) -> int:
        return self._kept(self._file.write, data)

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._kept(self._file.seek, offset, whence)

    def flush(self) -> None:
        self._kept(self._file.flush)

    def close(self) -> None:
        self._file.close()


class RunMcap:
    """An open run.mcap: channels by key, ROS 2 messages serialised with the typestore, and the run's
    metadata (scenario, summary, the FMU) written at the end. Used as a context manager."""

    def __init__(self, path: Path):
        self.path, self.store = Path(path), typestore()
        self._context = foxglove.Context()  # the file's own: no other file's channels log into it
        self._file = _McapFile(self.path)
        # small chunks: a write cut short (a killed HIL process) loses only the chunk it was in; one
        # compression thread, as a campaign's workers already use every core
        self.writer = self._checked(foxglove.open_mcap, self._file, context=self._context, writer_options=MCAPWriteOptions(
            compression=MCAPCompression.Zstd, chunk_size=CHUNK_BYTES, profile="ros2", compression_threads=0))
        self.channels: dict[str, foxglove.Channel] = {}  # by key; each numbers its messages from 1

    def channel(self, key: str, topic: str, typename: str, metadata: dict | None = None) -> None:
        schema = foxglove.Schema(name=typename, encoding="ros2msg", data=_definition(typename))
        self.channels[key] = foxglove.Channel(topic, message_encoding="cdr", schema=schema, metadata=metadata or {},
                                              context=self._context)

    def put(self, key: str, t: float, message, typename: str) -> None:
        self.put_rows(key, np.array([t]), [bytes(self.store.serialize_cdr(message, typename))])

    def put_rows(self, key: str, times: np.ndarray, rows: list[bytes] | np.ndarray) -> None:
        """Messages already serialised (CdrBatch rows, or a bytes object each), stamped `times` (s), in order."""
        ns = np.round(np.asarray(times, dtype=float) * 1e9).astype(np.int64).tolist()
        if isinstance(rows, np.ndarray):
            block, width = rows.tobytes(), rows.shape[1]
            rows = [block[k * width:(k + 1) * width] for k in range(len(ns))]
        log = self.channels[key].log
        for t, data in zip(ns, rows, strict=True):
            log(data, log_time=t)
        if self._file.error is not None:  # a chunk these messages completed could not be written
            raise self._file.error

    def _checked(self, call, *args, **kwargs):
        """A writer call, its failure raised as the OSError behind it."""
        try:
            return call(*args, **kwargs)
        except RuntimeError as exc:
            raise self._file.error or OSError(f"{self.path}: {exc}") from None

    def header(self, t: float, frame_id: str = ""):
        return self.store.types["std_msgs/msg/Header"](stamp=_stamp(self.store, t), frame_id=frame_id)

    def fmu_steps(self, io, times) -> None:
        """Every planner FMU step, inputs and outputs (what grapple replay feeds and checks)."""
        self.open_fmu_topic(io.inputs, io.outputs)
        self.fmu_block(times, io.input_rows, io.output_rows)
        self.fmu_metadata(io.fmu_file, io.fmu_sha256, io.step_s, io.parameters)

    def open_fmu_topic(self, inputs: list[tuple[str, int]], outputs: list[tuple[str, int]]) -> None:
        self.channel("fmu", FMU_STEPS_TOPIC, FMU_STEPS, {"inputs": json.dumps(inputs), "outputs": json.dumps(outputs)})
        self._fmu_widths, self._fmu_batches = (sum(n for _, n in inputs), sum(n for _, n in outputs)), {}

    def _fmu_batch(self, steps: int) -> CdrBatch:
        """The layout of a /fmu/steps message of this many steps."""
        if steps not in self._fmu_batches:
            FmuSteps, (n_in, n_out) = self.store.types[FMU_STEPS], self._fmu_widths
            self._fmu_batches[steps] = CdrBatch(self.store, FMU_STEPS, lambda v: FmuSteps(
                header=self.header_of(v), times=v["times"], inputs=v["inputs"], outputs=v["outputs"]),
                STAMP | {"times": ("<f8", steps), "inputs": ("<f8", steps * n_in), "outputs": ("<f8", steps * n_out)})
        return self._fmu_batches[steps]

    def fmu_block(self, times: np.ndarray, input_rows: np.ndarray, output_rows: np.ndarray) -> None:
        """FMU steps (a row each) as /fmu/steps messages of FMU_BLOCK_STEPS steps, the last one shorter,
        each stamped with its first step's time."""
        n = len(times)
        full = n - n % FMU_BLOCK_STEPS
        for start, stop, size in ((0, full, FMU_BLOCK_STEPS), (full, n, n - full)):
            if stop > start:
                blocks = (stop - start) // size
                t = np.asarray(times[start:stop], dtype=float).reshape(blocks, size)
                self.put_rows("fmu", t[:, 0], self._fmu_batch(size).rows(stamps(t[:, 0]) | {
                    "times": t, "inputs": input_rows[start:stop].reshape(blocks, -1),
                    "outputs": output_rows[start:stop].reshape(blocks, -1)}))

    def fmu_metadata(self, file: str, sha256: str, step_s: float, parameters: dict) -> None:
        self._checked(self.writer.write_metadata, "fmu", {"file": file, "sha256": sha256, "step_s": repr(step_s),
                                         "parameters": json.dumps(parameters)})

    def header_of(self, values: dict, frame_id: str = "", prefix: str = ""):
        """A std_msgs/Header from a CdrBatch's stamp leaves (`prefix`sec, `prefix`nanosec)."""
        Time = self.store.types["builtin_interfaces/msg/Time"]
        stamp = Time(sec=int(values[prefix + "sec"][0]), nanosec=int(values[prefix + "nanosec"][0]))
        return self.store.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def joint_topics(self, times: np.ndarray, joint_names: list[str], q: np.ndarray, qd: np.ndarray,
                     qd_cmd: np.ndarray) -> None:
        """/joint_states (measured angles and rates) and /joint_commands (the commanded rates)."""
        self.open_joint_topics(joint_names)
        self.joint_block(times, q, qd, qd_cmd)

    def open_joint_topics(self, joint_names: list[str]) -> None:
        JointState, n, empty = self.store.types[JOINT_STATE], len(joint_names), np.zeros(0)
        self.channel("joints", "/joint_states", JOINT_STATE)
        self.channel("commands", "/joint_commands", JOINT_STATE)
        self._measured = CdrBatch(self.store, JOINT_STATE, lambda v: JointState(
            header=self.header_of(v), name=joint_names, position=v["position"], velocity=v["velocity"], effort=empty),
            STAMP | {"position": ("<f8", n), "velocity": ("<f8", n)})
        self._commanded = CdrBatch(self.store, JOINT_STATE, lambda v: JointState(
            header=self.header_of(v), name=joint_names, position=empty, velocity=v["velocity"], effort=empty),
            STAMP | {"velocity": ("<f8", n)})

    def joint_block(self, times: np.ndarray, q: np.ndarray, qd: np.ndarray, qd_cmd: np.ndarray) -> None:
        self.put_rows("joints", times, self._measured.rows(stamps(times) | {"position": q, "velocity": qd}))
        self.put_rows("commands", times, self._commanded.rows(stamps(times) | {"velocity": qd_cmd}))

    def status_topic(self, times: np.ndarray, mode: int, columns: dict[str, np.ndarray]) -> None:
        """/planner/status: `columns` holds phase, fault, offset, capture_error, attempt, abort_reason,
        close_gripper and captured, one value per step. A template per phase (its name is a string)."""
        self.open_status_topic(mode)
        self.status_block(times, columns)

    def open_status_topic(self, mode: int) -> None:
        self.channel("status", "/planner/status", PLANNER_STATUS)
        self._status_mode, self._status_batches = mode, {}

    def _status_batch(self, phase: int) -> CdrBatch:
        from grapple.records import PHASES

        if phase not in self._status_batches:
            Status, mode = self.store.types[PLANNER_STATUS], self._status_mode
            self._status_batches[phase] = CdrBatch(self.store, PLANNER_STATUS, lambda v: Status(
                header=self.header_of(v), phase=phase, phase_name=PHASES[phase], mode=mode, fault=int(v["fault"][0]),
                offset=float(v["offset"][0]), capture_error=float(v["capture_error"][0]), attempt=int(v["attempt"][0]),
                abort_reason=int(v["abort_reason"][0]), close_gripper=bool(v["close_gripper"][0]),
                captured=bool(v["captured"][0])), STATUS_LEAVES)
        return self._status_batches[phase]

    def status_block(self, times: np.ndarray, columns: dict[str, np.ndarray]) -> None:
        values = stamps(times) | {name: columns[name] for name in STATUS_LEAVES if name in columns}
        phase = np.asarray(columns["phase"]).astype(int)
        rows: list[bytes] = [b""] * len(phase)
        for p in np.unique(phase).tolist():
            where = np.flatnonzero(phase == p)
            block = self._status_batch(p).rows({name: np.asarray(column)[where] for name, column in values.items()})
            for k, row in zip(where.tolist(), block, strict=True):
                rows[k] = row.tobytes()
        self.put_rows("status", times, rows)

    def open_traffic_topics(self) -> None:
        self.channel("can", CAN_TOPIC, CAN_FRAME)
        self.channel("zenoh", ZENOH_TOPIC, ZENOH_SAMPLE)

    def traffic_block(self, frames: list, samples: list) -> None:
        """Bus traffic byte for byte (bus_adapters.traffic.Traffic's frames and samples)."""
        CanFrame, ZenohSample = self.store.types[CAN_FRAME], self.store.types[ZENOH_SAMPLE]
        self.put_rows("can", np.array([f[0] for f in frames], dtype=float), [bytes(self.store.serialize_cdr(CanFrame(
            header=self.header(t), id=can_id, is_extended=extended, transmitted=sent, data=np.frombuffer(data, np.uint8)),
            CAN_FRAME)) for t, can_id, extended, sent, data in frames])
        self.put_rows("zenoh", np.array([s[0] for s in samples], dtype=float), [bytes(self.store.serialize_cdr(ZenohSample(
            header=self.header(t), key=key, payload=np.frombuffer(payload, np.uint8)), ZENOH_SAMPLE))
            for t, key, payload in samples])

    def robot_descriptions(self, files: tuple) -> None:
        """/robot_description and /target_description (std_msgs/msg/String, the URDFs), once at t = 0:
        what a viewer's URDF layer draws (docs/foxglove_layout.json)."""
        String = self.store.types["std_msgs/msg/String"]
        for topic, file in zip(("/robot_description", "/target_description"), files, strict=False):
            self.channel(topic, topic, "std_msgs/msg/String")
            self.put(topic, 0.0, String(data=Path(file).read_text()), "std_msgs/msg/String")

    def finish(self, scenario_raw: dict, summary: dict) -> Path:
        scenario_text = json.dumps(scenario_raw, sort_keys=True, default=str)
        summary_text = json.dumps(summary, default=str)
        self._checked(self.writer.write_metadata, "scenario", {"name": str(summary.get("scenario")), "keys": scenario_text})
        self._checked(self.writer.write_metadata, "summary", {"summary.json": summary_text})
        for name, text in (("scenario.json", scenario_text), ("summary.json", summary_text)):
            self._checked(self.writer.attach, log_time=0, create_time=0, name=name, media_type="application/json",
                          data=text.encode())
        self.close()
        return self.path

    def __enter__(self) -> RunMcap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Finish the file (its summary and index), as it is; once."""
        for channel in self.channels.values():
            channel.close()
        self.channels = {}
        try:
            self._checked(self.writer.close)
        finally:
            self._file.close()


def write_mcap(path: Path, record) -> Path:
    """Write run.mcap from a co-simulation's RunRecord: its step table, camera samples, time series
    and FMU steps."""
    from grapple.scenario import MODES

    steps, samples, series, joint_names = record.steps, record.samples, record.series, record.joint_names
    summary, n = record.summary, len(record.joint_names)
    with RunMcap(path) as out:
        T = out.store.types
        times = steps[:, 0]
        out.joint_topics(times, joint_names, steps[:, 12:12 + n], steps[:, 12 + n:12 + 2 * n], steps[:, 12 + 2 * n:12 + 3 * n])
        columns = dict(zip(("phase", "fault", "captured", "offset", "close_gripper", "attempt", "abort_reason",
                            "capture_error"), steps[:, [1, 2, 5, 6, 7, 8, 9, 11]].T, strict=True))
        out.status_topic(times, MODES.get(summary.get("mode"), 0), columns)
        if record.fmu_io is not None:
            out.fmu_steps(record.fmu_io, times)
        PoseStamped, Pose = T["geometry_msgs/msg/PoseStamped"], T["geometry_msgs/msg/Pose"]
        Point, Quaternion = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
        out.channel("marker", "/hand_eye/marker_pose", "geometry_msgs/msg/PoseStamped")
        marker = CdrBatch(out.store, "geometry_msgs/msg/PoseStamped", lambda v: PoseStamped(
            header=out.header_of(v, CAMERA_FRAME),
            pose=Pose(position=Point(x=v["position"][0], y=v["position"][1], z=v["position"][2]),
                      orientation=Quaternion(x=v["orientation"][0], y=v["orientation"][1], z=v["orientation"][2],
                                             w=v["orientation"][3]))),
            STAMP | {"position": ("<f8", 3), "orientation": ("<f8", 4)})
        sample_times = np.array([t for t, _, _ in samples], dtype=float)
        out.put_rows("marker", sample_times, marker.rows(stamps(sample_times) | {
            "position": np.array([p for _, p, _ in samples], dtype=float).reshape(-1, 3),
            "orientation": np.array([q for _, _, q in samples], dtype=float).reshape(-1, 4)}))
        TFMessage, TransformStamped = T["tf2_msgs/msg/TFMessage"], T["geometry_msgs/msg/TransformStamped"]
        Transform, Vector3 = T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/Vector3"]
        out.channel("tf", "/tf", "tf2_msgs/msg/TFMessage")

        def transforms(v: dict):
            return TFMessage(transforms=[TransformStamped(
                header=out.header_of(v, "world", f"{child}."), child_frame_id=child,
                transform=Transform(translation=Vector3(*v[f"{child}.translation"].tolist()),
                                    rotation=Quaternion(*v[f"{child}.rotation"].tolist())))
                for _, child in TF_FRAMES])

        tf = CdrBatch(out.store, "tf2_msgs/msg/TFMessage", transforms, {
            f"{child}.{leaf}": kind for _, child in TF_FRAMES
            for leaf, kind in (("sec", STAMP["sec"]), ("nanosec", STAMP["nanosec"]), ("translation", ("<f8", 3)),
                               ("rotation", ("<f8", 4)))})
        record_times, tf_values = np.asarray(series["t"], dtype=float), {}
        for frame, child in TF_FRAMES:
            tf_values |= {f"{child}.{k}": v for k, v in stamps(record_times).items()}
            tf_values[f"{child}.translation"] = np.stack([series[f"{frame}_{c}"] for c in "xyz"], axis=1)
            tf_values[f"{child}.rotation"] = np.stack([series[f"{frame}_{c}"] for c in ("qx", "qy", "qz", "qw")], axis=1)
        out.put_rows("tf", record_times, tf.rows(tf_values))
        if "camera_in_ee" in record.geometry:  # the hand-eye camera rides on the EE: one static transform
            x, y, z, qx, qy, qz, qw = record.geometry["camera_in_ee"]
            out.channel("tf_static", "/tf_static", "tf2_msgs/msg/TFMessage")
            out.put("tf_static", 0.0, TFMessage(transforms=[TransformStamped(
                header=out.header(0.0, "ee"), child_frame_id=CAMERA_FRAME,
                transform=Transform(translation=Vector3(x=x, y=y, z=z), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)))]),
                "tf2_msgs/msg/TFMessage")
        out.robot_descriptions(record.robot_files)
        return out.finish(record.scenario_raw, summary)


class HilRecord:
    """A HIL bridge's run.mcap, written while the rehearsal runs: each block of FMU steps (and from it
    the joint states the drives reported, the commands and the planner's status) and the bus traffic
    since the last block, byte for byte (/can/frames, /zenoh/samples, stamped with the bridge's clock
    since the record began). A bridge killed mid-run leaves a file that readers recover up to its last
    complete chunk; the FMU's metadata, the scenario and the summary come at the end."""

    def __init__(self, path: Path, joint_names: list[str], inputs: list[tuple[str, int]],
                 outputs: list[tuple[str, int]], mode: int):
        from grapple.records import variable_slices

        self.out = RunMcap(path)
        self.given, self.got = dict(variable_slices(inputs)), dict(variable_slices(outputs))
        self.widths = (sum(n for _, n in inputs), sum(n for _, n in outputs))
        self.out.open_joint_topics(joint_names)
        self.out.open_status_topic(mode)
        self.out.open_fmu_topic(inputs, outputs)
        self.out.open_traffic_topics()

    def block(self, times: list[float], input_rows: list, output_rows: list, frames: list, samples: list) -> None:
        """FMU steps (their times, the inputs given and the outputs got, a row each) and bus traffic."""
        given, got = self.given, self.got
        times = np.asarray(times, dtype=float)
        input_rows = np.asarray(input_rows, dtype=float).reshape(-1, self.widths[0])
        output_rows = np.asarray(output_rows, dtype=float).reshape(-1, self.widths[1])
        self.out.joint_block(times, input_rows[:, given["q"]], input_rows[:, given["qd"]], output_rows[:, got["qd_cmd"]])
        zeros = np.zeros(len(times))  # the bridge has no attempt count, abort reason or capture truth
        self.out.status_block(times, {
            "phase": output_rows[:, got["phase"]][:, 0], "fault": output_rows[:, got["fault"]][:, 0],
            "offset": output_rows[:, got["offset"]][:, 0], "capture_error": output_rows[:, got["capture_error"]][:, 0],
            "close_gripper": output_rows[:, got["close_gripper"]][:, 0], "attempt": zeros, "abort_reason": zeros,
            "captured": zeros})
        self.out.fmu_block(times, input_rows, output_rows)
        self.out.traffic_block(frames, samples)

    def finish(self, fmu: dict, scenario_raw: dict, summary: dict) -> Path:
        """`fmu`: file, sha256, step_s and parameters (what grapple replay needs)."""
        self.out.fmu_metadata(fmu["file"], fmu["sha256"], fmu["step_s"], fmu["parameters"])
        return self.out.finish(scenario_raw, summary)

    def close(self) -> None:
        self.out.close()
