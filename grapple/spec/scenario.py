"""Scenario files (TOML): the schema, the validator and the conversion to a plant configuration.

Every key is declared once below with its type, default, bounds and a line of documentation; the
validator rejects unknown keys (suggesting the nearest known one), wrong types, out-of-range values
and missing required keys, naming the key. `python -m grapple.spec.scenario` prints the schema
as Markdown (docs/scenarios.md is that output; a test checks it is current).
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus_adapters.transports import transport_names
from controller.enums import Limiter, Mode
from grapple.spec.plant_names import CONTRACT, FMU_PLANT, KINEMATIC_FMU, plant_choices
from plants import plant_names, plant_robots
from plants.config import SENSOR_FAULT_KINDS, EncoderModel, GlobalCameraModel, GyroModel, HandEyeCameraModel, PlantConfig, SensorFault
from plants.description import describe
from plants.models.catalog import SHIPPED, RobotTableError, resolve_robot, robot_name

MODES = {m.name.lower(): int(m) for m in Mode}  # the scenario's controller.mode -> the FMU's mode
# faults that only a HIL rehearsal has (a co-simulation has no transport): they are ignored there
BUSES = ("none", "fmi-ls-bus")
BUS_CONNECTIONS = ("direct", "simulated")
BUS_FAULT_KINDS = ("can_loss", "can_corrupt", "can_delay", "drive_silent")  # what the FMI-LS-BUS simulation injects
HIL_FAULT_KINDS = ("can_loss", "can_corrupt", "can_delay", "can_flood", "drive_silent", "pose_dropout", "pose_stale",
                   "emulator_crash")
LIMITERS = {m.name.lower(): int(m) for m in Limiter}
PLANT_ROBOTS = plant_robots()  # plants that model one robot only (the plants' registry)
ANY_ROBOT_PLANTS = (*(n for n in plant_names() if n not in PLANT_ROBOTS), KINEMATIC_FMU)  # the scenario's robot, whichever


class ScenarioError(ValueError):
    """A scenario that cannot run; the message names the file and the key."""


# the rig's sensor topics (bus_adapters/zenoh_topics.py GATEWAY_INPUTS), named here without loading Zenoh
ROS_GATEWAY_INPUTS = ("empty_frame", "marker_pose", "marker_twist", "imu", "global_pose")


@dataclass(frozen=True)
class Key:
    kind: type | tuple  # float, int, bool, str, "vec3", ("enum", values), ("subset", values)
    default: Any = None
    required: bool = False
    minimum: float | None = None
    exclusive_minimum: bool = False
    maximum: float | None = None
    doc: str = ""


def _positive(doc: str, default: float | None = None, required: bool = False) -> Key:
    return Key(float, default, required, 0.0, True, doc=doc)


def _nonneg(doc: str, default: float = 0.0) -> Key:
    return Key(float, default, minimum=0.0, doc=doc)


def _probability(doc: str) -> Key:
    return Key(float, 0.0, minimum=0.0, maximum=1.0, doc=doc)


VEC3 = "vec3"
VECN = "vector"

SCHEMA: dict[str, dict[str, Key]] = {
    "scenario": {
        "name": Key(str, required=True, doc="Short name, used for the run folder"),
        "description": Key(str, "", doc="What the scenario shows"),
        "plant": Key(str, required=True, doc="Plant model: " + ", ".join(plant_choices()) + " (the kinematic plant "
                     "compiled: Grapple's plant FMU, stepped with the planner by compiled code), or fmu:PATH, a plant FMU "
                     "(docs/plant_fmu.md; a relative PATH from the scenario file's folder)"),
        "robot": Key(str, None, doc="A shipped robot (" + ", ".join(SHIPPED) + "), or one of your own robots table: "
                     "FILE.toml (its only robot) or FILE.toml#NAME, FILE relative to the scenario file's folder "
                     "(docs/custom_robot.md); default: the plant's own robot (rig for kinematic, kinematic-fmu and "
                     "pybullet)"),
        "plant_names": Key(dict, {}, doc="For plant = fmu:PATH: the FMU's name of each plant-contract name it spells "
                           "otherwise, e.g. { q = \"arm_angles\" } (docs/plant_fmu.md)"),
        "duration_s": _positive("Longest simulated time", required=True),
        "seed": Key(int, 0, minimum=0, doc="Seed of all sensor noise and dropouts"),
        "fmi_version": Key(("enum", (2, 3)), 3, doc="Which planner FMU to load"),
        "bus": Key(("enum", BUSES), "none",
                   doc="How the planner and the plant exchange joint commands and states: none (as FMU variables), "
                       "or fmi-ls-bus (the rig's CAN frames between network FMUs, FMI-LS-BUS: FMI 3 and the "
                       "kinematic-fmu plant; docs/fmi_ls_bus.md)"),
    },
    "timing": {
        "communication_step_s": _positive("Master step: FMU doStep size and plant advance", 0.01),
        "physics_step_s": _positive("Plant integration step (a divisor of the communication step)", 0.005),
        "record_rate_hz": _positive("Rate of the recorded time series", 20.0),
        "realtime": Key(bool, False, doc="Pace the run to wall-clock time"),
        "stop_after_hold_s": _positive("End the run this long after a capture (or a settled safe stop)", 2.0),
    },
    "controller": {
        "mode": Key(("enum", tuple(MODES)), "pose_only", doc="pose_only (paper 2.1), velocity_feedback (2.2), baseline (exp. 1)"),
        "limiter": Key(("enum", tuple(LIMITERS)), "table1", doc="Joint limiter: table1 (paper), strict, direction"),
        "parameters": Key(dict, {}, doc="Any FMU parameter by name, overriding its start value"),
    },
    "robot": {
        "base_fixed": Key(bool, False, doc="Hold the robot base still (else it floats and reacts)"),
        "initial_q": Key(VECN, None, doc="Initial arm joint angles (rad); default: robots.toml"),
        "base_position": Key(VEC3, (0.0, 0.0, 0.0), doc="Base position (m)"),
        "base_rpy_deg": Key(VEC3, (0.0, 0.0, 0.0), doc="Base roll, pitch, yaw (deg)"),
    },
    "target": {
        "position": Key(VEC3, required=True, doc="Target body centre (m)"),
        "rpy_deg": Key(VEC3, (0.0, 0.0, 180.0), doc="Target roll, pitch, yaw (deg); the interface faces +x of the target"),
        "linear_velocity": Key(VEC3, (0.0, 0.0, 0.0), doc="Initial velocity of the target's centre of mass (m/s)"),
        "angular_velocity_deg_s": Key(VEC3, (0.0, 0.0, 0.0), doc="Initial angular velocity of the target (deg/s, world axes)"),
    },
    "sensors.hand_eye": {
        "rate_hz": _positive("Frame rate; also sets the FMU's vision_period", 10.0),
        "latency_s": _nonneg("Delay from exposure to delivery; also sets the FMU's vision_latency", 0.02),
        "position_noise_m": _nonneg("Position noise per axis, 1 sigma", 0.0005),
        "angle_noise_rad": _nonneg("Attitude noise per axis, 1 sigma", 0.002),
        "velocity_noise_m_s": _nonneg("Marker velocity noise, 1 sigma", 0.0005),
        "omega_noise_rad_s": _nonneg("Marker angular velocity noise, 1 sigma", 0.002),
        "dropout": _probability("Probability that a frame is lost"),
        "fov_deg": Key(float, None, minimum=1.0, maximum=179.0, doc="Field of view (full cone angle); default robots.toml"),
        "min_range_m": _nonneg("Nearest distance at which the marker is detected", 0.02),
        "max_range_m": _positive("Farthest distance at which the marker is detected", 2.0),
        "measures_twist": Key(bool, False, doc="The camera also measures the marker's velocity (twist_valid)"),
    },
    "sensors.global_camera": {
        "rate_hz": _positive("Frame rate", 5.0),
        "latency_s": _nonneg("Delay from exposure to delivery", 0.05),
        "position_noise_m": _nonneg("Position noise per axis, 1 sigma", 0.01),
        "angle_noise_rad": _nonneg("Attitude noise per axis, 1 sigma", 0.02),
        "dropout": _probability("Probability that a frame is lost"),
    },
    "sensors.encoders": {
        "rate_hz": _positive("Sample rate", 200.0),
        "resolution_rad": _nonneg("Quantisation step (0: ideal)"),
        "rate_noise_rad_s": _nonneg("Joint rate noise, 1 sigma"),
    },
    "sensors.gyro": {
        "rate_hz": _positive("Sample rate", 200.0),
        "rate_noise_rad_s": _nonneg("Rate noise, 1 sigma"),
    },
    "hil": {
        "control_period_s": _positive("Period of the HIL loop (bridge and emulator tick)", 0.01),
        "tick_lead_s": Key(float, 0.0005, minimum=0.0, maximum=0.005,
                           doc="How long before each tick both processes stop sleeping (at most a quarter of "
                               "control_period_s): the emulator spins to the tick's instant, the bridge steps a "
                               "shadow instance of the FMU (its code back in the CPU's caches) and then polls the "
                               "bus. 0: both sleep to the tick (less CPU, a wake-up's latency and a cold FMU more)"),
        "drive_timeout_s": _positive("Drive watchdog, and the bridge's limit on a silent drive", 0.25),
        "max_echo_lag": Key(int, 3, minimum=1, maximum=7, doc="Command frames a drive may lag behind before the bridge stops"),
        "max_command_errors_per_s": Key(int, 3, minimum=0, maximum=1000,
                                        doc="Command frames the drives may reject or miss within a second before the bridge stops"),
        "max_state_errors_per_s": Key(int, 3, minimum=0, maximum=1000,
                                      doc="Joint and gripper state frames that may fail their MAC or the plausibility "
                                          "gate within a second before the bridge stops (forged or corrupted states)"),
        "stale_pose_s": _positive("Oldest camera sample (by its stamp) the bridge accepts as new", 0.3),
        "max_sample_bytes": Key(int, 16384, minimum=64, maximum=16 * 1024 * 1024,
                                doc="Largest Zenoh sample the bridge takes on a rig key: a larger one is counted and "
                                    "dropped before anything is kept or recorded"),
        "startup_timeout_s": _positive("How long each side waits for the other to appear", 20.0),
        "settle_s": _positive("How long after a capture (or a settled safe stop) the rehearsal ends", 2.0),
        "joint_bus": Key(("enum", transport_names("joint_bus")), "can",
                         doc="Transport of the joint states and commands (bus_adapters/transports.py)"),
        "pose_source": Key(("enum", transport_names("pose_source")), "zenoh",
                           doc="Transport of the camera, gyro and ground-truth samples (bus_adapters/transports.py)"),
        "zenoh_prefix": Key(str, "grapple", doc="Prefix of every Zenoh key"),
        "ros2": Key(("enum", ("bridge", "rmw_zenoh", "off")), "bridge",
                    doc="The rig's topics for a ROS 2 graph (docs/ros2.md): bridge (Grapple's keys, for "
                        "zenoh-bridge-ros2dds), rmw_zenoh (the keys, attachments and liveliness tokens of rmw_zenoh "
                        "nodes), off (no ROS 2 gateway may log in, and no joint or planner topics)"),
        "ros2_domain": Key(int, 0, minimum=0, maximum=232, doc="ROS_DOMAIN_ID: of the rmw_zenoh keys (hil.ros2 = "
                                                               "rmw_zenoh), and the DDS domain of the ROS 2 gateway config"),
        "ros2_gateway_inputs": Key(("subset", ROS_GATEWAY_INPUTS), (),
                                   doc="Rig sensor topics a ROS 2 node may publish through the gateway (docs/ros2.md), "
                                       "such as [\"marker_pose\"] for a vision node; default none: the gateway only reads"),
        "ros2_require_attachment": Key(bool, False,
                                       doc="hil.ros2 = rmw_zenoh: drop rig samples without rmw_zenoh's attachment "
                                           "(by default only a malformed one is dropped: a plain Zenoh publisher may feed the rig)"),
        "can_profile": Key(("enum", ("secoc", "plain")), "secoc",
                           doc="CAN frames: secoc (freshness and MAC under the rig key, the default) or plain "
                               "(CRC and counter only, for drives that cannot verify a MAC: anyone on the bus can forge them)"),
        "can_remote_port": Key(int, 54701, minimum=1, maximum=65535, doc="Loopback port of the cross-process CAN transport"),
        # not 7447: Zenoh's and rmw_zenoh's router port, which a ROS 2 machine has taken
        "zenoh_emulator_port": Key(int, 54702, minimum=1, maximum=65535,
                                   doc="Loopback Zenoh port the emulator listens on (not 7447: rmw_zenoh's router has it)"),
        "zenoh_bridge_port": Key(int, 54703, minimum=1, maximum=65535, doc="Loopback Zenoh port the bridge listens on"),
    },
    "faults[]": {
        "kind": Key(("enum", SENSOR_FAULT_KINDS + HIL_FAULT_KINDS), required=True,
                    doc="Sensor fault (" + ", ".join(SENSOR_FAULT_KINDS) + ") or HIL-only fault (" + ", ".join(HIL_FAULT_KINDS) + ")"),
        "start_s": _nonneg("Start of the fault window", 0.0),
        "end_s": _positive("End of the fault window", required=True),
        "probability": _probability("can_loss, can_corrupt: fraction of command frames hit"),
        "delay_s": _nonneg("can_delay: how late the bridge's frames are sent (its transmit queue held back: the "
                           "commands, and the heartbeats and syncs behind them, in order)", 0.0),
        "joint": Key(int, 1, minimum=1, maximum=6, doc="drive_silent: which joint's drive stops answering"),
        "rate_hz": Key(float, 20000.0, minimum=1.0, maximum=100000.0,
                       doc="can_flood: frames per second of a foreign identifier put on the rig's bus"),
    },
    "bus": {
        "connection": Key(("enum", BUS_CONNECTIONS), "direct",
                          doc="scenario.bus = fmi-ls-bus: direct (the layered standard's ideal connection: a frame "
                              "reaches the other FMU at its next communication point) or simulated (frames take the "
                              "bus one at a time at its baud rate, the lowest identifier first, and arrive after their "
                              "last bit; the can_loss, can_corrupt, can_delay and drive_silent faults act there)"),
        "profile": Key(("enum", ("secoc", "plain")), "secoc",
                       doc="scenario.bus = fmi-ls-bus: the DBC profile the network FMUs speak, as hil.can_profile: secoc "
                           "(freshness and MACs under keys derived from a key the run derives from its seed) or plain "
                           "(CRC and counter)"),
    },
    "expect": {
        "captured": Key(bool, None, doc="The run must (true) or must not (false) capture"),
        "contact_before_capture": Key(bool, None, doc="Contact before capture must (true) or must not (false) happen"),
        "safe_stop": Key(bool, None, doc="The controller must (true) or must not (false) end in SAFE_STOP"),
        "reached_tracking_point": Key(bool, None, doc="The EE must reach the tracking point"),
        "marker_initially_visible": Key(bool, None, doc="The marker is (true) or is not (false) in the hand-eye view at t = 0"),
        "max_offset_in_entry_m": _positive("Upper bound on the EE's offset from the entry line during ENTER"),
    },
}


@dataclass(frozen=True)
class Scenario:
    path: Path | None
    name: str
    description: str
    plant: str
    robot: str
    duration_s: float
    seed: int
    fmi_version: int
    timing: dict
    controller: dict
    plant_config: PlantConfig
    expect: dict = field(default_factory=dict)
    raw: dict = field(default_factory=dict)
    hil: dict = field(default_factory=dict)
    hil_faults: tuple[dict, ...] = ()
    plant_names: dict = field(default_factory=dict)  # a plant FMU's names for contract names (scenario.plant_names)
    bus: dict = field(default_factory=lambda: {"kind": "none", "connection": "direct"})

    @property
    def bus_terminal(self) -> str | None:
        """The network FMUs' bus terminal (build.py --bus) when the scenario runs on FMI-LS-BUS, else None."""
        return "can" if self.bus["kind"] == "fmi-ls-bus" else None

    @property
    def robot_name(self) -> str:
        """The robot's name (`robot` is its reference: a shipped name or a user's FILE.toml#NAME)."""
        return robot_name(self.robot)

    @property
    def mode(self) -> str:
        return self.controller["mode"]

    def fmu_parameters(self) -> dict[str, float]:
        """FMU parameter values: the scenario's overrides plus what follows from its other keys."""
        params = {"mode": MODES[self.controller["mode"]], "limiter": LIMITERS[self.controller["limiter"]],
                  "base_fixed": self.plant_config.base_fixed, "vision_period": 1.0 / self.plant_config.hand_eye.rate_hz,
                  "vision_latency": self.plant_config.hand_eye.latency_s}
        params.update(self.controller["parameters"])
        return params

    def with_overrides(self, plant: str | None = None, seed: int | None = None,
                       fmi_version: int | None = None, bus: str | None = None) -> Scenario:
        """The same scenario with another plant, seed, FMI version or bus (validated again)."""
        raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.raw.items()}
        raw["scenario"] = dict(raw.get("scenario", {}))
        for key, value in (("plant", plant), ("seed", seed), ("fmi_version", fmi_version), ("bus", bus)):
            if value is not None:
                raw["scenario"][key] = value
        if plant in ANY_ROBOT_PLANTS and "robot" not in raw["scenario"]:
            raw["scenario"]["robot"] = self.robot  # the kinematic plants model the scenario's own robot
        return parse_scenario(raw, self.path)


def _type_name(kind) -> str:
    if isinstance(kind, tuple) and kind[0] == "subset":
        return "an array of distinct names from " + ", ".join(repr(v) for v in kind[1])
    if kind is VEC3:
        return "array of 3 numbers"
    if kind is VECN:
        return "array of numbers"
    if isinstance(kind, tuple):
        return "one of " + ", ".join(repr(v) for v in kind[1])
    return {float: "number", int: "integer", bool: "boolean", str: "string", dict: "table"}[kind]


def _check_value(where: str, key: Key, value: Any) -> Any:
    kind = key.kind
    if isinstance(kind, tuple) and kind[0] == "subset":
        if not isinstance(value, list) or any(v not in kind[1] for v in value) or len(set(value)) != len(value):
            raise ScenarioError(f"{where}: must be {_type_name(kind)}, got {value!r}")
        return tuple(value)
    if isinstance(kind, tuple):
        # a value of another type never matches (2.0 is not the FMI version 2, true is not 1)
        if value not in kind[1] or isinstance(value, bool) or not any(type(value) is type(v) for v in kind[1]):
            raise ScenarioError(f"{where}: must be {_type_name(kind)}, got {value!r}")
        return value
    if kind in (VEC3, VECN):
        if not isinstance(value, list) or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            raise ScenarioError(f"{where}: must be an {_type_name(kind)}, got {value!r}")
        if kind is VEC3 and len(value) != 3:
            raise ScenarioError(f"{where}: must have 3 elements, got {len(value)}")
        if not all(math.isfinite(v) for v in value):
            raise ScenarioError(f"{where}: must be finite, got {value!r}")
        return tuple(float(v) for v in value)
    if kind is float:
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ScenarioError(f"{where}: must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ScenarioError(f"{where}: must be finite, got {value!r}")
    elif kind is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ScenarioError(f"{where}: must be an integer, got {value!r}")
    elif not isinstance(value, kind):
        raise ScenarioError(f"{where}: must be a {_type_name(kind)}, got {value!r}")
    if key.minimum is not None and kind in (float, int):
        low_bad = value <= key.minimum if key.exclusive_minimum else value < key.minimum
        if low_bad:
            op = ">" if key.exclusive_minimum else ">="
            raise ScenarioError(f"{where}: must be {op} {key.minimum:g}, got {value!r}")
    if key.maximum is not None and kind in (float, int) and value > key.maximum:
        raise ScenarioError(f"{where}: must be <= {key.maximum:g}, got {value!r}")
    return value


class Problems(list):
    """Every problem of a file, collected so that one validation names them all."""

    def check(self, check, *args, default=None):
        """check(*args), or `default` with its ScenarioError noted."""
        try:
            return check(*args)
        except ScenarioError as exc:
            self.append(str(exc))
            return default

    def raise_any(self, label: str = "") -> None:
        if len(self) == 1:
            raise ScenarioError(f"{label}{self[0]}")
        if self:
            raise ScenarioError(f"{label}{len(self)} problems:\n  " + "\n  ".join(self))


def _check_table(where: str, table: Any, schema: dict[str, Key], problems: Problems) -> dict:
    if not isinstance(table, dict):
        problems.append(f"{where}: must be a table, got {table!r}")
        table = {}
    for name in table:
        if name not in schema:
            near = difflib.get_close_matches(name, list(schema), n=1)
            hint = f"; did you mean {near[0]!r}?" if near else f"; known keys: {', '.join(schema)}"
            problems.append(f"{where}.{name}: unknown key{hint}")
    out = {}
    for name, key in schema.items():
        if name in table:
            out[name] = problems.check(_check_value, f"{where}.{name}", key, table[name], default=key.default)
        else:
            if key.required:
                problems.append(f"{where}.{name}: required key is missing ({key.doc})")
            out[name] = key.default
    return out


def check_table(where: str, table: Any, schema: dict[str, Key]) -> dict:
    """A table's values by its schema; ScenarioError names every bad key."""
    problems = Problems()
    out = _check_table(where, table, schema, problems)
    problems.raise_any()
    return out


def _sections(raw: dict, problems: Problems) -> dict[str, dict]:
    """Flatten the nested TOML tables into the schema's section names ('sensors.hand_eye', ...)."""
    known_top = {s.split(".")[0].removesuffix("[]") for s in SCHEMA}
    for name in raw:
        if name not in known_top:
            near = difflib.get_close_matches(name, sorted(known_top), n=1)
            hint = f"; did you mean [{near[0]}]?" if near else f"; known tables: {', '.join(sorted(known_top))}"
            problems.append(f"[{name}]: unknown table{hint}")
    sensors = raw.get("sensors", {})
    if not isinstance(sensors, dict):
        problems.append("sensors: must be a table")
        sensors = {}
    sensor_names = {s.split(".", 1)[1] for s in SCHEMA if s.startswith("sensors.")}
    for name in sensors:
        if name not in sensor_names:
            near = difflib.get_close_matches(name, sorted(sensor_names), n=1)
            hint = f"; did you mean [sensors.{near[0]}]?" if near else f"; known: {', '.join(sorted(sensor_names))}"
            problems.append(f"[sensors.{name}]: unknown sensor{hint}")
    out = {}
    for section, schema in SCHEMA.items():
        if section == "faults[]":
            continue
        if section.startswith("sensors."):
            out[section] = _check_table(section, sensors.get(section.split(".", 1)[1], {}), schema, problems)
        else:
            out[section] = _check_table(section, raw.get(section, {}), schema, problems)
    faults = raw.get("faults", [])
    if not isinstance(faults, list):
        problems.append("faults: must be an array of tables ([[faults]])")
        faults = []
    out["faults"] = [_check_table(f"faults[{i}]", f, SCHEMA["faults[]"], problems) for i, f in enumerate(faults)]
    return out


MAX_STEPS = 10**8  # communication steps in one run: beyond this a run cannot end in any useful time
MAX_SUBSTEPS = 10**4  # physics steps per communication step


def _check_parameter_value(where: str, value: Any) -> None:
    """An FMU parameter override: a finite number or a non-empty array of finite numbers."""
    items = value if isinstance(value, list) else [value]
    if isinstance(value, list) and not value:
        raise ScenarioError(f"{where}: an empty array")
    for item in items:
        if isinstance(item, bool) or not isinstance(item, int | float):
            raise ScenarioError(f"{where}: must be a number or an array of numbers, got {value!r}")
        if not math.isfinite(item):
            raise ScenarioError(f"{where}: must be finite, got {value!r}")


def _check_timing(duration: float, timing: dict) -> None:
    h, dt = timing["communication_step_s"], timing["physics_step_s"]
    if h > duration:
        raise ScenarioError(f"timing.communication_step_s: must not exceed scenario.duration_s ({duration:g} s), got {h:g} s")
    if duration / h > MAX_STEPS:
        raise ScenarioError(f"timing.communication_step_s: {h:g} s makes {duration / h:.3g} steps of a {duration:g} s run "
                            f"(at most {MAX_STEPS:g})")
    if h / dt > MAX_SUBSTEPS:
        raise ScenarioError(f"timing.physics_step_s: {dt:g} s makes {h / dt:.3g} physics steps per communication step "
                            f"(at most {MAX_SUBSTEPS:g})")


_ZENOH_CHUNK = re.compile(r"^[A-Za-z0-9_\-.]+$")


def _check_tick_lead(hil: dict) -> None:
    if hil["tick_lead_s"] > hil["control_period_s"] / 4:
        raise ScenarioError(f"hil.tick_lead_s: must be at most a quarter of hil.control_period_s "
                            f"({hil['control_period_s'] / 4:g} s), got {hil['tick_lead_s']:g} s")


def _check_zenoh_prefix(prefix: str) -> None:
    """A Zenoh key prefix: non-empty chunks separated by '/', no wildcards or special characters."""
    chunks = prefix.split("/")
    if not prefix or not all(_ZENOH_CHUNK.match(c) for c in chunks):
        raise ScenarioError(f"hil.zenoh_prefix: must be '/'-separated non-empty chunks of letters, digits, '_', '-', '.', "
                            f"got {prefix!r}")


def _check_plant(plant: str, path: Path | None) -> str:
    """A plant name, or fmu: and the plant FMU's absolute path."""
    if not plant.startswith(FMU_PLANT):
        if plant not in plant_choices():
            raise ScenarioError(f"scenario.plant: must be one of {', '.join(plant_choices())} or fmu:PATH, got {plant!r}")
        return plant
    fmu = Path(plant[len(FMU_PLANT):]).expanduser()
    if not fmu.is_absolute():
        fmu = (path.parent if path else Path.cwd()) / fmu
    if fmu.suffix != ".fmu" or not fmu.is_file():
        raise ScenarioError(f"scenario.plant: {plant!r} is not an FMU file ({fmu})")
    return FMU_PLANT + str(fmu.resolve())


def _check_robot(robot: str | None, path: Path | None) -> str | None:
    """The robot's reference (plants/models/catalog.py), or None for the plant's own robot."""
    if robot is None:
        return None
    try:
        return resolve_robot(robot, path.parent if path else None)
    except RobotTableError as exc:
        raise ScenarioError(f"scenario.robot: {exc}") from None


def fmu_plant_robot(plant: str) -> str | None:
    """The robot a Grapple plant FMU models, from its file name (GrapplePlant_<robot>_fmi<v>.fmu)."""
    match = re.fullmatch(r"GrapplePlant_(\w+)_fmi[23]\.fmu", Path(plant).name) if plant.startswith(FMU_PLANT) else None
    return match.group(1) if match and match.group(1) in SHIPPED else None


def parse_scenario(raw: dict, path: Path | None = None, more_checks: Callable[[Scenario], list[str]] | None = None) -> Scenario:
    """Validate a parsed TOML document; ScenarioError names every bad key at once: the schema's
    (types, ranges, unknown keys), then the checks across keys, then `more_checks(scenario)` (such
    as the FMU's parameter check) when the robot and the plant are known."""
    label = f"{path.name}: " if path else ""
    problems = Problems()
    s = _sections(raw, problems)  # a value of the wrong type is noted and its default taken
    try:
        scenario = _checked_scenario(s, raw, path, problems)
    except (TypeError, ValueError, KeyError, AttributeError):
        if not problems:
            raise
        scenario = None  # a noted problem left nothing to build on: the problems say what
    except ScenarioError as exc:
        problems.append(str(exc))
        scenario = None
    chosen_ok = not any(p.startswith(("scenario.robot", "scenario.plant")) for p in problems)
    if scenario is not None and more_checks is not None and chosen_ok:
        problems.extend(more_checks(scenario))
    problems.raise_any(label)
    return scenario


def _checked_scenario(s: dict, raw: dict, path: Path | None, problems: Problems) -> Scenario:
    """The checks across keys on the schema-checked sections, noted in `problems`; the scenario."""
    meta, timing, ctrl, robot, target = s["scenario"], s["timing"], s["controller"], s["robot"], s["target"]
    # the checks of single keys first: they hold whatever else is wrong
    for name, value in ctrl["parameters"].items():
        problems.check(_check_parameter_value, f"controller.parameters.{name}", value)
    problems.check(_check_zenoh_prefix, s["hil"]["zenoh_prefix"])
    problems.check(_check_tick_lead, s["hil"])
    meta["plant"] = problems.check(_check_plant, meta["plant"], path, default="kinematic")
    for contract, fmu_name in meta["plant_names"].items():
        if contract not in CONTRACT:
            problems.append(f"scenario.plant_names.{contract}: not a plant-contract name (docs/plant_fmu.md)")
        elif not isinstance(fmu_name, str) or not fmu_name:
            problems.append(f"scenario.plant_names.{contract}: must be the FMU's variable name, got {fmu_name!r}")
    chosen = problems.check(_check_robot, meta["robot"], path, default=False)  # False: a bad robot, noted
    robot_known = chosen is not False
    robot_ref = chosen or PLANT_ROBOTS.get(meta["plant"]) or fmu_plant_robot(meta["plant"]) or "rig"
    if meta["plant"] in PLANT_ROBOTS and PLANT_ROBOTS[meta["plant"]] != robot_ref:
        problems.append(f"scenario.robot: plant {meta['plant']!r} models the {PLANT_ROBOTS[meta['plant']]!r} "
                        f"robot, not {robot_name(robot_ref)!r} (plant = \"pybullet\" simulates any robot)")
    n_joints = len(describe(robot_ref).arm_joints)
    if robot_known and robot["initial_q"] is not None and len(robot["initial_q"]) != n_joints:
        problems.append(f"robot.initial_q: the {robot_name(robot_ref)!r} robot has {n_joints} arm joints, "
                        f"got {len(robot['initial_q'])} angles")
    timing_ok = problems.check(_check_timing, meta["duration_s"], timing, default=False) is None
    ratio = timing["communication_step_s"] / timing["physics_step_s"]
    if timing_ok and (abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1):
        problems.append(f"timing.physics_step_s: must divide communication_step_s "
                        f"({timing['communication_step_s']:g} s), got {timing['physics_step_s']:g} s")
    for i, f in enumerate(s["faults"]):
        if f["end_s"] <= f["start_s"]:
            problems.append(f"faults[{i}].end_s: must be after start_s ({f['start_s']:g}), got {f['end_s']:g}")
    eye, glob = s["sensors.hand_eye"], s["sensors.global_camera"]
    if eye["max_range_m"] <= eye["min_range_m"]:
        problems.append(f"sensors.hand_eye.max_range_m: must exceed min_range_m ({eye['min_range_m']:g}), "
                        f"got {eye['max_range_m']:g}")
    config = PlantConfig(
        robot=robot_ref, base_fixed=robot["base_fixed"], initial_q=robot["initial_q"],
        base_position=robot["base_position"], base_rpy=tuple(math.radians(a) for a in robot["base_rpy_deg"]),
        target_position=target["position"], target_rpy=tuple(math.radians(a) for a in target["rpy_deg"]),
        target_linear_velocity=target["linear_velocity"],
        target_angular_velocity=tuple(math.radians(a) for a in target["angular_velocity_deg_s"]),
        hand_eye=HandEyeCameraModel(**eye), global_camera=GlobalCameraModel(**glob),
        encoders=EncoderModel(**s["sensors.encoders"]), gyro=GyroModel(**s["sensors.gyro"]),
        faults=tuple(SensorFault(f["kind"], f["start_s"], f["end_s"]) for f in s["faults"]
                     if f["kind"] in SENSOR_FAULT_KINDS),
        physics_step_s=timing["physics_step_s"],
        seed=meta["seed"])
    expect = {k: v for k, v in s["expect"].items() if v is not None}
    hil_faults = tuple(f for f in s["faults"] if f["kind"] in HIL_FAULT_KINDS)
    problems.extend(_bus_problems(meta, s["bus"], raw, hil_faults))
    return Scenario(path, meta["name"], meta["description"], meta["plant"], robot_ref, meta["duration_s"],
                    meta["seed"], meta["fmi_version"], timing, ctrl, config, expect, raw, s["hil"], hil_faults,
                    dict(meta["plant_names"]), {"kind": meta["bus"], **s["bus"]})


def _bus_problems(meta: dict, bus: dict, raw: dict, hil_faults: tuple[dict, ...]) -> list[str]:
    """What keeps a scenario's bus keys from making a run."""
    if meta["bus"] == "none":
        return ["[bus]: only with scenario.bus = \"fmi-ls-bus\""] if "bus" in raw else []
    problems = []
    if meta["plant"] != KINEMATIC_FMU:
        problems.append(f"scenario.bus: fmi-ls-bus runs Grapple's network FMUs, planner and plant: plant = "
                        f"\"{KINEMATIC_FMU}\", got {meta['plant']!r}")
    if meta["fmi_version"] != 3:
        problems.append("scenario.bus: fmi-ls-bus is an FMI 3 layered standard: fmi_version = 3")
    for f in hil_faults:
        if bus["connection"] == "direct" and f["kind"] in BUS_FAULT_KINDS:
            problems.append(f"faults: {f['kind']} on the bus needs bus.connection = \"simulated\" (the direct "
                            "connection is ideal)")
    return problems


def read_toml(path: Path, what: str = "scenario") -> dict:
    """A TOML file's tables; ScenarioError when it is missing or not TOML."""
    if not path.is_file():
        raise ScenarioError(f"{path}: no such {what} file")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path.name}: not valid TOML: {exc}") from None


def load_scenario(path: str | Path, more_checks: Callable[[Scenario], list[str]] | None = None) -> Scenario:
    """Read and validate a scenario file (`more_checks` as for parse_scenario)."""
    path = Path(path)
    return parse_scenario(read_toml(path), path, more_checks)


def schema_markdown() -> str:
    lines = ["# Scenario files", "", "Generated by `python -m grapple.spec.scenario > docs/scenarios.md` from `grapple/spec/scenario.py`.", "",
             "Scenarios are TOML files (see `hil_scenarios/`). Unknown keys are errors.", ""]
    for section, keys in SCHEMA.items():
        title = "[[faults]] (array of tables)" if section == "faults[]" else f"[{section}]"
        lines += [f"## {title}", "", "| key | type | default | meaning |", "|---|---|---|---|"]
        for name, key in keys.items():
            shown = list(key.default) if isinstance(key.default, tuple) else key.default  # as TOML writes it
            default = "required" if key.required else ("—" if key.default is None else f"`{shown}`")
            bounds = []
            if key.minimum is not None:
                bounds.append(f"{'>' if key.exclusive_minimum else '>='} {key.minimum:g}")
            if key.maximum is not None:
                bounds.append(f"<= {key.maximum:g}")
            kind = _type_name(key.kind) + (f" ({', '.join(bounds)})" if bounds else "")
            lines.append(f"| `{name}` | {kind} | {default} | {key.doc} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    print(schema_markdown())
