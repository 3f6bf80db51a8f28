"""run.mcap: a run (co-simulation or HIL) as ROS 2 messages in MCAP, for Foxglove, ROS 2 bag tools
and `mcap` readers, without our code. Both paths make the step topics (joint states, commands,
status, FMU steps) the same way, from the planner FMU's inputs and outputs of each step
(RunMcap.step_block): a co-simulation all at once when it ends (record_cosimulation, with its
ground-truth topics), a HIL bridge block by block while the rehearsal runs (grapple.records.run_folder's
RunWriter, with the bus traffic byte for byte: /can/frames grapple_msgs/msg/CanFrame, /zenoh/samples
grapple_msgs/msg/ZenohSample; no camera samples or TF, as the bridge has no ground truth).

Topics (CDR-encoded, ROS 2 message definitions embedded as schemas):
- /joint_states            sensor_msgs/msg/JointState   measured angles and rates (as the FMU was given them),
                                                        every communication step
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
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import foxglove
import numpy as np
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from bus_adapters.ros2_messages import PLANNER_STATUS, PLANNER_STATUS_DEFINITION
from controller.enums import Phase

if TYPE_CHECKING:
    from grapple.records.live_view import LiveView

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
# /planner/status leaves the FMU's outputs of the same name give (`captured` is the ground truth's)
STATUS_OUTPUTS = ("phase", "fault", "offset", "capture_error", "close_gripper", "attempt", "abort_reason")
CHUNK_BYTES = 64 * 1024
# zstd for the smallest files; lz4 where a real-time loop shares the interpreter with the writer (the HIL
# bridge): the SDK compresses a chunk inside log() without letting go of the interpreter, and zstd's
# 0.3-0.5 ms there held a 500 Hz loop past its tick (jitter p99 0.95 ms against 0.16 ms with lz4)
COMPRESSIONS = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4}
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
        every = {name: (np.dtype(dtype), count) for name, (dtype, count) in leaves.items()}

        def serialised(changed: str | None) -> np.ndarray:
            values = {name: np.frombuffer(_PATTERNS[dtype][name == changed] * count, dtype)
                      for name, (dtype, count) in every.items()}
            return np.frombuffer(store.serialize_cdr(build(values), typename), np.uint8)

        self.template = serialised(None)
        self.offsets = {}
        self.leaves = {name: leaf for name, leaf in every.items() if leaf[1] > 0}  # an empty one is the template's
        for name, (dtype, count) in self.leaves.items():
            other = serialised(name)
            where = np.flatnonzero(other != self.template)
            size = dtype.itemsize * count
            if other.size != self.template.size or where.size != size or where[-1] - where[0] != size - 1:
                raise ValueError(f"{typename}.{name}: not a fixed-size leaf of {size} bytes")
            self.offsets[name] = int(where[0])

    def rows(self, values: dict[str, np.ndarray]) -> np.ndarray:
        """The serialised messages, one per row: `values[leaf]` has a row of `count` items per message."""
        first, (_, count) = next(iter(self.leaves.items()))
        n = np.asarray(values[first]).size // count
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


def header_of(values: dict, frame_id: str = "", prefix: str = ""):
    """A std_msgs/Header from a CdrBatch's stamp leaves (`prefix`sec, `prefix`nanosec)."""
    types = typestore().types
    stamp = types["builtin_interfaces/msg/Time"](sec=int(values[prefix + "sec"][0]), nanosec=int(values[prefix + "nanosec"][0]))
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


# Message layouts, made once per process: finding a layout serialises its message once per leaf
@cache
def joint_state_layout(joint_names: tuple[str, ...], measured: bool) -> CdrBatch:
    """sensor_msgs/msg/JointState: position and velocity (measured), or velocity only (a command)."""
    JointState, n, empty = typestore().types[JOINT_STATE], len(joint_names), np.zeros(0)
    leaves = STAMP | ({"position": ("<f8", n)} if measured else {}) | {"velocity": ("<f8", n)}
    return CdrBatch(typestore(), JOINT_STATE, lambda v: JointState(
        header=header_of(v), name=list(joint_names), position=v["position"] if measured else empty, velocity=v["velocity"],
        effort=empty), leaves)


@cache
def status_layout(phase: int, mode: int) -> CdrBatch:
    """grapple_msgs/msg/PlannerStatus in one phase (its name is a string: a layout per phase)."""
    Status = typestore().types[PLANNER_STATUS]
    return CdrBatch(typestore(), PLANNER_STATUS, lambda v: Status(
        header=header_of(v), phase=phase, phase_name=Phase(phase).name, mode=mode, fault=int(v["fault"][0]),
        offset=float(v["offset"][0]), capture_error=float(v["capture_error"][0]), attempt=int(v["attempt"][0]),
        abort_reason=int(v["abort_reason"][0]), close_gripper=bool(v["close_gripper"][0]),
        captured=bool(v["captured"][0])), STATUS_LEAVES)


@cache
def fmu_steps_layout(steps: int, n_inputs: int, n_outputs: int) -> CdrBatch:
    """grapple_msgs/msg/FmuSteps of this many steps and input and output values a step."""
    FmuSteps = typestore().types[FMU_STEPS]
    return CdrBatch(typestore(), FMU_STEPS, lambda v: FmuSteps(
        header=header_of(v), times=v["times"], inputs=v["inputs"], outputs=v["outputs"]),
        STAMP | {"times": ("<f8", steps), "inputs": ("<f8", steps * n_inputs), "outputs": ("<f8", steps * n_outputs)})


@cache
def marker_pose_layout() -> CdrBatch:
    """geometry_msgs/msg/PoseStamped in the hand-eye camera's frame."""
    T = typestore().types
    PoseStamped, Pose = T["geometry_msgs/msg/PoseStamped"], T["geometry_msgs/msg/Pose"]
    Point, Quaternion = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    return CdrBatch(typestore(), "geometry_msgs/msg/PoseStamped", lambda v: PoseStamped(
        header=header_of(v, CAMERA_FRAME),
        pose=Pose(position=Point(x=v["position"][0], y=v["position"][1], z=v["position"][2]),
                  orientation=Quaternion(x=v["orientation"][0], y=v["orientation"][1], z=v["orientation"][2],
                                         w=v["orientation"][3]))),
        STAMP | {"position": ("<f8", 3), "orientation": ("<f8", 4)})


@cache
def tf_layout(parent: str, children: tuple[str, ...]) -> CdrBatch:
    """tf2_msgs/msg/TFMessage: parent to each child frame (leaves `child`.sec, .nanosec, .translation, .rotation)."""
    T = typestore().types
    TFMessage, TransformStamped = T["tf2_msgs/msg/TFMessage"], T["geometry_msgs/msg/TransformStamped"]
    Transform, Vector3, Quaternion = T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    return CdrBatch(typestore(), "tf2_msgs/msg/TFMessage", lambda v: TFMessage(transforms=[TransformStamped(
        header=header_of(v, parent, f"{child}."), child_frame_id=child,
        transform=Transform(translation=Vector3(*v[f"{child}.translation"].tolist()),
                            rotation=Quaternion(*v[f"{child}.rotation"].tolist()))) for child in children]), {
        f"{child}.{leaf}": kind for child in children
        for leaf, kind in (("sec", STAMP["sec"]), ("nanosec", STAMP["nanosec"]), ("translation", ("<f8", 3)),
                           ("rotation", ("<f8", 4)))})


@cache
def can_frame_layout(data_length: int) -> CdrBatch:
    """grapple_msgs/msg/CanFrame with this many data bytes."""
    CanFrame = typestore().types[CAN_FRAME]
    return CdrBatch(typestore(), CAN_FRAME, lambda v: CanFrame(
        header=header_of(v), id=int(v["id"][0]), is_extended=bool(v["is_extended"][0]), transmitted=bool(v["transmitted"][0]),
        data=v["data"]), STAMP | {"id": ("<u4", 1), "is_extended": ("?", 1), "transmitted": ("?", 1),
                                  "data": ("<u1", data_length)})


@cache
def zenoh_sample_layout(key: str, payload_length: int) -> CdrBatch:
    """grapple_msgs/msg/ZenohSample on this key with this many payload bytes."""
    ZenohSample = typestore().types[ZENOH_SAMPLE]
    return CdrBatch(typestore(), ZENOH_SAMPLE, lambda v: ZenohSample(header=header_of(v), key=key, payload=v["payload"]),
                    STAMP | {"payload": ("<u1", payload_length)})


def variable_slices(variables: list[tuple[str, int]]) -> list[tuple[str, slice]]:
    """Each (name, size) variable's columns in a row that holds them one after the other (an FMU step's
    inputs or outputs)."""
    out, start = [], 0
    for name, size in variables:
        out.append((name, slice(start, start + size)))
        start += size
    return out


def rows_by_layout(kinds: list, layout_and_values: Callable[[Any, np.ndarray], tuple[CdrBatch, dict]]) -> list[bytes]:
    """Messages whose layouts differ (a phase name, a data length): kinds[k] names message k's layout;
    layout_and_values(kind, where) gives that layout and the leaf values of the messages `where`
    (indices). The serialised messages, in the order of `kinds`."""
    groups: dict = {}
    for k, kind in enumerate(kinds):
        groups.setdefault(kind, []).append(k)
    rows: list[bytes] = [b""] * len(kinds)
    for kind, where in groups.items():
        layout, values = layout_and_values(kind, np.array(where))
        block = layout.rows(values)
        for k, row in zip(where, block, strict=True):
            rows[k] = row.tobytes()
    return rows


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

    def __init__(self, path: Path, compression: str = "zstd"):
        """`compression`: of the chunks, "zstd" or "lz4" (COMPRESSIONS)."""
        self.path, self.store = Path(path), typestore()
        self._context = foxglove.Context()  # the file's own: no other file's channels log into it
        self._file = _McapFile(self.path)
        # small chunks: a write cut short (a killed HIL process) loses only the chunk it was in; no
        # compression thread, as a campaign's workers already use every core: each chunk is compressed
        # in the log() call that fills it
        self.writer = self._checked(foxglove.open_mcap, self._file, context=self._context, writer_options=MCAPWriteOptions(
            compression=COMPRESSIONS[compression], chunk_size=CHUNK_BYTES, profile="ros2", compression_threads=0))
        self.channels: dict[str, foxglove.Channel] = {}  # by key; each numbers its messages from 1
        # by key: who else gets a channel's messages as written (the HIL bridge's live ROS 2 topics)
        self.mirrors: dict[str, Callable[[list[bytes]], None]] = {}
        self.live: LiveView | None = None  # a live view of the channels, as written (show_live)
        self._closed = False

    def show_live(self, live: LiveView) -> None:
        """Every channel, those opened so far and those to come, and their messages as written, on `live`."""
        self.live = live
        for key in self.channels:
            self._advertise(key)

    def _advertise(self, key: str) -> None:
        channel = self.channels[key]
        schema = channel.schema()
        self.live.advertise(key, channel.topic(), schema.name, schema.data.decode())

    def channel(self, key: str, topic: str, typename: str, metadata: dict | None = None) -> None:
        schema = foxglove.Schema(name=typename, encoding="ros2msg", data=_definition(typename))
        self.channels[key] = foxglove.Channel(topic, message_encoding="cdr", schema=schema, metadata=metadata or {},
                                              context=self._context)
        if self.live is not None:
            self._advertise(key)

    def put(self, key: str, t: float, message, typename: str) -> None:
        self.put_rows(key, np.array([t]), [bytes(self.store.serialize_cdr(message, typename))])

    def put_rows(self, key: str, times: np.ndarray, rows: list[bytes] | np.ndarray) -> None:
        """Messages already serialised (CdrBatch rows, or a bytes object each), stamped `times` (s), in order."""
        ns = np.round(np.asarray(times, dtype=float) * 1e9).astype(np.int64).tolist()
        if isinstance(rows, np.ndarray):
            block, width = rows.tobytes(), rows.shape[1]
            rows = [block[k * width:(k + 1) * width] for k in range(len(ns))]
        log = self.channels[key].base.log  # the compiled channel's own: Channel.log adds a third to each call
        for t, data in zip(ns, rows, strict=True):
            log(data, t, None)
        if key in self.mirrors:
            self.mirrors[key](rows)
        if self.live is not None:
            self.live.log(key, ns, rows)
        if self._file.error is not None:  # a chunk these messages completed could not be written
            raise self._file.error

    def _checked(self, call, *args, **kwargs):
        """A writer call, its failure raised as the OSError behind it."""
        try:
            return call(*args, **kwargs)
        except RuntimeError as exc:
            raise self._file.error or OSError(f"{self.path}: {exc}") from None

    def open_step_topics(self, joint_names: list[str], inputs: list[tuple[str, int]], outputs: list[tuple[str, int]],
                         mode: int) -> None:
        """/joint_states, /joint_commands, /planner/status and /fmu/steps, all four made from the planner
        FMU's inputs and outputs (name, size) of each step, on both paths: its inputs hold the joint
        states as they were measured, its outputs the commands and the status."""
        self.channel("joints", "/joint_states", JOINT_STATE)
        self.channel("commands", "/joint_commands", JOINT_STATE)
        self.channel("status", "/planner/status", PLANNER_STATUS)
        self.channel("fmu", FMU_STEPS_TOPIC, FMU_STEPS, {"inputs": json.dumps(inputs), "outputs": json.dumps(outputs)})
        self.fmu_widths = (sum(n for _, n in inputs), sum(n for _, n in outputs))  # values a step, in and out
        self._joint_names, self._mode = tuple(joint_names), mode
        self._given, self._got = dict(variable_slices(inputs)), dict(variable_slices(outputs))

    def prepare_step_layouts(self, block_steps: int) -> None:
        """Make now every layout blocks of `block_steps` steps can need (each phase's status, the FMU
        steps), rather than when a phase is first met: a streaming writer's blocks then cost the same
        from the first (about 20 ms less for the first ones)."""
        for measured in (True, False):
            joint_state_layout(self._joint_names, measured)
        for phase in Phase:
            status_layout(phase, self._mode)
        fmu_steps_layout(block_steps, *self.fmu_widths)

    def step_block(self, times: np.ndarray, input_rows: np.ndarray, output_rows: np.ndarray,
                   captured: np.ndarray | None = None) -> None:
        """Steps in order (their times, and a row each of the FMU's inputs and outputs) on the four step
        topics. `captured`: the ground truth's capture flag at each step, where the run has one (a
        co-simulation); status fields the FMU was not asked for (a bridge's attempt count) are zero."""
        given, got = self._given, self._got
        times = np.asarray(times, dtype=float)
        n_inputs, n_outputs = self.fmu_widths
        input_rows = np.asarray(input_rows, dtype=float).reshape(-1, n_inputs)
        output_rows = np.asarray(output_rows, dtype=float).reshape(-1, n_outputs)
        names, stamp = self._joint_names, stamps(times)
        self.put_rows("joints", times, joint_state_layout(names, True).rows(
            stamp | {"position": input_rows[:, given["q"]], "velocity": input_rows[:, given["qd"]]}))
        self.put_rows("commands", times, joint_state_layout(names, False).rows(stamp | {"velocity": output_rows[:, got["qd_cmd"]]}))
        zeros = np.zeros(len(times))
        status = {name: output_rows[:, got[name].start] if name in got else zeros for name in STATUS_OUTPUTS}
        status["captured"] = zeros if captured is None else np.asarray(captured)
        values = stamp | {name: status[name] for name in STATUS_LEAVES if name in status}
        self.put_rows("status", times, rows_by_layout(status["phase"].astype(int).tolist(), lambda p, where: (
            status_layout(p, self._mode), {name: column[where] for name, column in values.items()})))
        self._fmu_block(times, input_rows, output_rows)

    def _fmu_block(self, times: np.ndarray, input_rows: np.ndarray, output_rows: np.ndarray) -> None:
        """FMU steps as /fmu/steps messages of FMU_BLOCK_STEPS steps, the last one shorter, each stamped
        with its first step's time."""
        n = len(times)
        full = n - n % FMU_BLOCK_STEPS
        for start, stop, size in ((0, full, FMU_BLOCK_STEPS), (full, n, n - full)):
            if stop > start:
                blocks = (stop - start) // size
                t = times[start:stop].reshape(blocks, size)
                self.put_rows("fmu", t[:, 0], fmu_steps_layout(size, *self.fmu_widths).rows(stamps(t[:, 0]) | {
                    "times": t, "inputs": input_rows[start:stop].reshape(blocks, -1),
                    "outputs": output_rows[start:stop].reshape(blocks, -1)}))

    def fmu_metadata(self, file: str, sha256: str, step_s: float, parameters: dict) -> None:
        self._checked(self.writer.write_metadata, "fmu", {"file": file, "sha256": sha256, "step_s": repr(step_s),
                                         "parameters": json.dumps(parameters)})

    def open_traffic_topics(self) -> None:
        """/can/frames and /zenoh/samples, with the layouts a streaming writer's blocks need made now
        (see prepare_step_layouts)."""
        self.channel("can", CAN_TOPIC, CAN_FRAME)
        self.channel("zenoh", ZENOH_TOPIC, ZENOH_SAMPLE)
        for length in range(9):  # classic CAN frames
            can_frame_layout(length)
        zenoh_sample_layout("", 0)  # rosbags makes a type's serialiser on first use; a key's layout is cheap after

    def traffic_block(self, frames: list, samples: list) -> None:
        """Bus traffic byte for byte (bus_adapters.traffic.Traffic's frames and samples), a layout per
        data length (and key)."""
        times = np.array([f[0] for f in frames], dtype=float)
        ids, extended, sent = (np.array([f[k] for f in frames]) for k in (1, 2, 3))
        self.put_rows("can", times, rows_by_layout([len(f[4]) for f in frames], lambda n, where: (
            can_frame_layout(n), stamps(times[where]) | {"id": ids[where], "is_extended": extended[where],
                                                         "transmitted": sent[where],
                                                         "data": np.frombuffer(b"".join(frames[k][4] for k in where), np.uint8)})))
        times = np.array([s[0] for s in samples], dtype=float)
        self.put_rows("zenoh", times, rows_by_layout([(s[1], len(s[2])) for s in samples], lambda key, where: (
            zenoh_sample_layout(*key), stamps(times[where]) | {
                "payload": np.frombuffer(b"".join(samples[k][2] for k in where), np.uint8)})))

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
        """Finish the file (its summary and index), as it is; again, nothing."""
        if self._closed:
            return
        self._closed = True
        registry = getattr(foxglove.channel, "_channels_by_id", {})  # the SDK keeps every channel made, for good
        for channel in self.channels.values():
            channel.close()
            registry.pop(channel.base.id(), None)
        self.channels = {}
        try:
            self._checked(self.writer.close)
        finally:
            self._file.close()


def write_truth_topics(out: RunMcap, record) -> None:
    """A co-simulation's own topics (RunRecord): the camera samples as the FMU received them, the
    ground truth's frames at the record rate, the camera's extrinsics and the robot descriptions."""
    samples, series = record.samples, record.series
    out.channel("marker", "/hand_eye/marker_pose", "geometry_msgs/msg/PoseStamped")
    sample_times = np.array([t for t, _, _ in samples], dtype=float)
    out.put_rows("marker", sample_times, marker_pose_layout().rows(stamps(sample_times) | {
        "position": np.array([p for _, p, _ in samples], dtype=float).reshape(-1, 3),
        "orientation": np.array([q for _, _, q in samples], dtype=float).reshape(-1, 4)}))
    out.channel("tf", "/tf", "tf2_msgs/msg/TFMessage")
    record_times, tf_values = np.asarray(series["t"], dtype=float), {}
    for frame, child in TF_FRAMES:
        tf_values |= {f"{child}.{k}": v for k, v in stamps(record_times).items()}
        tf_values[f"{child}.translation"] = np.stack([series[f"{frame}_{c}"] for c in "xyz"], axis=1)
        tf_values[f"{child}.rotation"] = np.stack([series[f"{frame}_{c}"] for c in ("qx", "qy", "qz", "qw")], axis=1)
    out.put_rows("tf", record_times, tf_layout("world", tuple(child for _, child in TF_FRAMES)).rows(tf_values))
    if "camera_in_ee" in record.geometry:  # the hand-eye camera rides on the EE: one static transform
        pose = np.asarray(record.geometry["camera_in_ee"], dtype=float)[None]
        out.channel("tf_static", "/tf_static", "tf2_msgs/msg/TFMessage")
        out.put_rows("tf_static", np.zeros(1), tf_layout("ee", (CAMERA_FRAME,)).rows({
            f"{CAMERA_FRAME}.sec": [0], f"{CAMERA_FRAME}.nanosec": [0], f"{CAMERA_FRAME}.translation": pose[:, :3],
            f"{CAMERA_FRAME}.rotation": pose[:, 3:]}))
    out.robot_descriptions(record.robot_files)


def record_cosimulation(out: RunMcap, record) -> None:
    """A co-simulation's RunRecord into an open run.mcap, all at once: the step topics from its FMU
    inputs and outputs, its ground-truth topics and the FMU's metadata (the scenario and the summary
    come with RunMcap.finish)."""
    from grapple.spec.scenario import MODES

    io = record.fmu_io
    out.open_step_topics(record.joint_names, io.inputs, io.outputs, MODES.get(record.summary.get("mode"), 0))
    out.step_block(record.steps[:, 0], io.input_rows, io.output_rows, captured=record.steps[:, 5])
    write_truth_topics(out, record)
    if record.bus_frames:  # the network FMUs' CAN frames, as a HIL run records the rig's
        out.open_traffic_topics()
        out.traffic_block(record.bus_frames, [])
    out.fmu_metadata(io.fmu_file, io.fmu_sha256, io.step_s, io.parameters)


def write_mcap(path: Path, record) -> Path:
    """run.mcap of a co-simulation's RunRecord on its own (a run folder's comes with grapple.records.run_folder.write_run)."""
    with RunMcap(path) as out:
        record_cosimulation(out, record)
        return out.finish(record.scenario_raw, record.summary)
