"""A plant that is an FMU: the master drives a plant FMU through the same Plant interface as the
Python plants (`scenario.plant = "fmu:PATH"`, or `--plant fmu:PATH`).

The plant FMU's contract (docs/plant_fmu.md): inputs `qd_cmd` and `close_gripper`; outputs the
planner FMU's inputs by name (`q`, `qd`, `base_quat`, ..., `vision_seq`, ..., `grasp_confirmed`),
and the truth the records need (`q_true`, each frame's pose and twist, `captured`, the camera
counters). Parameters are set from the scenario's plant configuration, by name, where the FMU has
them. Contacts are judged here, as for the kinematic plant: the robot's and target's collision
shapes posed in pybullet from the FMU's truth.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin

from grapple.fmi.fmu import PlannerFmu, fmu_path, model_description, variables_of
from grapple.fmi.ls_bus import NetworkSetup, initialize_fmu
from grapple.spec.plant_names import (
    CONTRACT,
    COUNTERS,
    FLAGS,
    FMU_PLANT,
    FRAMES,
    INPUTS,
    KINEMATIC_FMU,
    TRUTH,
)
from plants import make_plant
from plants.base import BodyState, Plant, Truth
from plants.clearance import Clearance
from plants.config import SENSOR_FAULT_KINDS, PlantConfig
from plants.kinematic import floating_model, rigid_inertia, total_momentum
from plants.readings import PLANNER_READINGS, Readings
from plants.scene import Scene


def plant_parameters(config: PlantConfig, robot_fov_deg: float) -> dict:
    """The plant FMU's parameters for a plant configuration (names of docs/plant_fmu.md)."""
    eye, glob, enc, gyro = config.hand_eye, config.global_camera, config.encoders, config.gyro
    params = {
        "initial_base_position": config.base_position, "initial_base_rpy": config.base_rpy, "base_fixed": config.base_fixed,
        "initial_target_position": config.target_position, "initial_target_rpy": config.target_rpy,
        "initial_target_linear_velocity": config.target_linear_velocity,
        "initial_target_angular_velocity": config.target_angular_velocity,
        "camera_rate": eye.rate_hz, "camera_latency": eye.latency_s, "camera_position_noise": eye.position_noise_m,
        "camera_angle_noise": eye.angle_noise_rad, "camera_velocity_noise": eye.velocity_noise_m_s,
        "camera_omega_noise": eye.omega_noise_rad_s, "camera_dropout": eye.dropout,
        "camera_fov": math.radians(eye.fov_deg if eye.fov_deg is not None else robot_fov_deg),
        "camera_min_range": eye.min_range_m, "camera_max_range": eye.max_range_m,
        "camera_measures_twist": eye.measures_twist,
        "global_rate": glob.rate_hz, "global_latency": glob.latency_s, "global_position_noise": glob.position_noise_m,
        "global_angle_noise": glob.angle_noise_rad, "global_dropout": glob.dropout,
        "encoder_rate": enc.rate_hz, "encoder_resolution": enc.resolution_rad, "encoder_rate_noise": enc.rate_noise_rad_s,
        "gyro_rate": gyro.rate_hz, "gyro_rate_noise": gyro.rate_noise_rad_s, "seed": config.seed % 2**31,
    }
    if config.initial_q is not None:
        params["initial_q"] = config.initial_q
    for kind in SENSOR_FAULT_KINDS:
        windows = [f for f in config.faults if f.kind == kind]
        if len(windows) > 1:
            raise ValueError(f"faults: a plant FMU takes one {kind} window, the scenario has {len(windows)}")
        if windows:
            params[f"fault_{kind}"] = (windows[0].start_s, windows[0].end_s)
    return params


class FmuPlant(Plant):
    name = "fmu"

    def __init__(self, path: str | Path, names: dict[str, str] | None = None, network: NetworkSetup | None = None) -> None:
        """`names`: the FMU's name of each contract name it spells otherwise (scenario.plant_names);
        `network`: a network FMU's setup (grapple.fmi.ls_bus: its commands come over its bus terminal,
        and qd_cmd and close_gripper are outputs, what its drives apply; only the compiled pair loop
        drives it)."""
        super().__init__()
        self.path = Path(path)
        self.names = dict(names or {})
        self.network = network
        self.fmu: PlannerFmu | None = None
        self.scene: Scene | None = None

    def _reset_physics(self) -> None:
        robot, config, network = self.robot, self.config, self.network
        if self.fmu is not None:
            self.fmu.close()
            self.fmu = None
        problems = contract_problems(model_description(self.path), len(robot.arm_joints), self.names, network is not None)
        if problems:
            raise PlantFmuError(f"{self.path.name} is not a plant FMU (docs/plant_fmu.md): " + "; ".join(problems))
        self.fmu = PlannerFmu(self.path, instance_name=f"plant_{robot.name}", event_mode=network is not None)
        known, name = self.fmu.variables, self.fmu_name
        params = {name(k): v for k, v in plant_parameters(config, robot.fov_deg).items() if name(k) in known}
        initialize_fmu(self.fmu, params, network)
        self.inputs = self.fmu.block([] if network is not None else [name(c) for c in INPUTS])
        self.outputs = self.fmu.block([name(c) for c in (*PLANNER_READINGS, *TRUTH)])
        self.cmd = {c: self.inputs.values[name(c)] for c in INPUTS if name(c) in self.inputs.values}
        self.out = {c: self.outputs.values[name(c)] for c in (*PLANNER_READINGS, *TRUTH)}
        self.outputs.read()
        self._qd_cmd = np.zeros(len(robot.arm_joints))
        self._truth: Truth | None = None
        self._readings = Readings(q=np.zeros(len(robot.arm_joints)), qd=np.zeros(len(robot.arm_joints)))
        if self.scene is None:
            self.scene = Scene(robot.urdf, "fixed", robot.target_urdf, "fixed", config.physics_step_s)
            self.clearances = Clearance(self.scene, robot)
        self.clearances.reset()
        self.model = floating_model(robot)
        self.data = self.model.createData()
        self._neutral = pin.neutral(self.model)
        joint = {name: self.model.joints[self.model.getJointId(name)] for name in (*robot.arm_joints, *robot.finger_joints)}
        self._arm_q = [joint[name].idx_q for name in robot.arm_joints]
        self._arm_v = [joint[name].idx_v for name in robot.arm_joints]
        self._finger_q = [joint[name].idx_q for name in robot.finger_joints]
        self._target_body_inertia = rigid_inertia(str(robot.target_urdf))
        self.captured = False

    def fmu_name(self, contract: str) -> str:
        return self.names.get(contract, contract)

    def show(self, outputs: dict[str, np.ndarray], qd_cmd: np.ndarray) -> None:
        """Make truth(), readings() and momentum() describe these outputs (by the FMU's names) and the
        command that led to them: a logged state, for records made after the run."""
        for fmu_name, values in outputs.items():
            self.outputs.values[fmu_name][:] = values
        self._qd_cmd = np.asarray(qd_cmd, float).copy()
        self._truth = None

    def command(self, qd_cmd: np.ndarray, close_gripper: bool) -> None:
        self._qd_cmd = np.asarray(qd_cmd, dtype=float).copy()
        self.cmd["qd_cmd"][:] = self._qd_cmd
        self.cmd["close_gripper"][0] = close_gripper
        self.inputs.write()

    def advance(self, dt: float) -> None:
        self.fmu.fast_step(dt)
        self.outputs.read()
        self.time += dt
        self._truth = None
        self.captured = bool(self.out["captured"][0])
        if not self.captured and self.clearances.touching(self._clearance_state()):
            self.contact_count += 1

    def readings(self) -> Readings:
        out, r = self.out, self._readings
        for name in PLANNER_READINGS:
            value = out[name]
            setattr(r, name, bool(value[0]) if name in FLAGS else int(value[0]) if name.endswith("_seq") else value.copy())
        r.marker_in_view = bool(out["marker_in_view"][0])
        counters = self.sensors.counters
        for name in COUNTERS:
            setattr(counters, name, int(out[name][0]))
        counters.frames_in_flight = counters.frames_taken - counters.frames_delivered - counters.frames_dropped - counters.frames_stale
        return r

    def truth(self) -> Truth:
        if self._truth is None:
            out = self.out
            frames = {f: BodyState(out[f"{f}_position"].copy(), out[f"{f}_orientation"].copy(), out[f"{f}_velocity"].copy(),
                                   out[f"{f}_angular_velocity"].copy()) for f in FRAMES}
            self._truth = Truth(self.time, out["q_true"].copy(), self._qd_cmd.copy(), bool(out["captured"][0]),
                                float(out["gripper_closed"][0]), frames.__getitem__)
        return self._truth

    def _configuration(self, base: BodyState, q_arm: np.ndarray, qd_arm: np.ndarray,
                       finger: float) -> tuple[np.ndarray, np.ndarray]:
        """pinocchio q and v of the robot (the base twist in base axes)."""
        q, v = self._neutral.copy(), np.zeros(self.model.nv)
        R = base.rotation
        v_local, w_local = R.T @ base.linear_velocity, R.T @ base.angular_velocity
        if self.robot.base_joint == "planar":
            q[:4] = [base.position[0], base.position[1], R[0, 0], R[1, 0]]
            v[:3] = [v_local[0], v_local[1], w_local[2]]
        else:
            q[:7] = np.concatenate([base.position, base.quat])
            v[:6] = np.concatenate([v_local, w_local])
        q[self._arm_q], v[self._arm_v] = q_arm, qd_arm
        q[self._finger_q] = finger
        return q, v

    def momentum(self) -> tuple[np.ndarray, np.ndarray]:
        """pinocchio's centroidal momentum of the configuration the FMU reports, plus the target's: an
        independent check of the FMU's momentum conservation."""
        return self.momentum_of(self.out, self._qd_cmd)

    def momentum_of(self, out: dict[str, np.ndarray], qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """momentum() of a logged state: `out` holds the FMU's outputs MOMENTUM_OUTPUTS (by contract
        name), `qd` the joint rates."""
        base, target = (BodyState(out[f"{f}_position"], out[f"{f}_orientation"], out[f"{f}_velocity"],
                                  out[f"{f}_angular_velocity"]) for f in ("base", "target"))
        q, v = self._configuration(base, out["q_true"], qd, float(out["finger_position"][0]))
        height = base.position[2] if self.robot.base_joint == "planar" else 0.0
        return total_momentum(self.model, self.data, q, v, height, target, self.robot.target_mass,
                              self._target_body_inertia)

    def _clearance_state(self) -> np.ndarray:
        truth = self.truth()
        fingers = np.full(len(self.robot.finger_joints), self.out["finger_position"][0])
        return self.clearances.state(truth, np.concatenate([truth.q, fingers]))

    def clearance(self) -> float:
        return self.clearances.value(self._clearance_state())

    def close(self) -> None:
        if self.fmu is not None:
            self.fmu.close()
            self.fmu = None
        if self.scene is not None:
            self.scene.close()
            self.scene = None


_SIZES = {"base_quat": 4, "marker_quat_cam": 4, "global_quat_base": 4, "base_omega": 3, "marker_pos_cam": 3,
          "marker_vel_cam": 3, "marker_omega_cam": 3, "global_pos_base": 3,
          **{f"{f}_{p}": 4 if p == "orientation" else 3 for f in FRAMES
             for p in ("position", "orientation", "velocity", "angular_velocity")}}
_UNITS = {"q": "rad", "q_true": "rad", "qd": "rad/s", "qd_cmd": "rad/s", "base_omega": "rad/s", "marker_pos_cam": "m",
          "marker_vel_cam": "m/s", "marker_omega_cam": "rad/s", "global_pos_base": "m", "finger_position": "m",
          **{f"{f}_{p}": u for f in FRAMES for p, u in (("position", "m"), ("velocity", "m/s"), ("angular_velocity", "rad/s"))}}


class PlantFmuError(ValueError):
    """A plant FMU that does not follow the plant contract; the message lists every problem."""


def contract_problems(md, n_joints: int, names: dict[str, str], network: bool = False) -> list[str]:
    """What keeps an FMU (its model description) from being a plant of an n-joint arm (docs/plant_fmu.md);
    `network`: a network FMU, whose commands come over its bus terminal (its INPUTS are outputs then)."""
    if md.coSimulation is None:
        return ["it is model exchange only: a plant FMU must support co-simulation"]
    variables = variables_of(md)
    units = {v.name.split("[")[0]: v.unit or (v.declaredType.unit if v.declaredType else None) for v in md.modelVariables}
    problems, missing = [], []
    for contract in CONTRACT:
        name = names.get(contract, contract)
        var = variables.get(name)
        if var is None:
            missing.append(contract if name == contract else f"{contract} (as {name})")
            continue
        wanted = "input" if contract in INPUTS and not network else "output"
        if var.causality != wanted:
            problems.append(f"{name} is {var.causality}, the contract needs an {wanted}")
        size = n_joints if contract in ("q", "qd", "q_true", "qd_cmd") else _SIZES.get(contract, 1)
        if var.size != size:
            problems.append(f"{name} has {var.size} values, the contract {size}")
        unit = units.get(name)
        if unit and contract in _UNITS and unit != _UNITS[contract]:
            problems.append(f"{name} is in {unit}, the contract in {_UNITS[contract]}")
    if missing:
        problems.insert(0, f"it lacks {', '.join(missing)} (scenario.plant_names maps names that differ)")
    return problems


def make_any_plant(name: str, names: dict[str, str] | None = None, fmu_folder: Path | None = None,
                   robot: str = "rig", version: int = 3, network: NetworkSetup | None = None) -> Plant:
    """The plant a scenario names: one of plants/ (make_plant), fmu:PATH (with its name mapping), or
    kinematic-fmu: Grapple's plant FMU of `robot` in `fmu_folder` (where build.py puts it, beside the
    planner FMU); with `network`, its network FMU."""
    bus = "can" if network is not None else None
    if name.startswith(FMU_PLANT):
        return FmuPlant(name[len(FMU_PLANT):], names)
    if name == KINEMATIC_FMU:
        path = fmu_path(Path(fmu_folder or "."), robot, version, "plant", bus)
        if not path.is_file():
            build = "`grapple build --kind plant" + (f" --bus {bus}" if bus else "") + "`"
            raise PlantFmuError(f"plant {KINEMATIC_FMU!r} runs {path.name}, which is not in {path.parent} "
                                f"({build} builds it)")
        return FmuPlant(path, network=network)
    return make_plant(name)
