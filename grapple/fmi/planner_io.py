"""The planner FMU's side of a run, one for the co-simulation master and the HIL bridge: sensor
readings to the FMU's inputs by name, one step, its outputs (the joint commands among them), every
step's inputs and outputs kept for run.mcap and replays, and the finish rule.

A plant hands over `plants.sensors.Readings`; the HIL bridge fills one from its transports (joint
states over CAN, poses over Zenoh), so both feed the FMU through the same mapping.
"""

from __future__ import annotations

import numpy as np

from controller.enums import Phase
from grapple.fmi.fmu import FmuCallError, PlannerFmu
from grapple.fmi.pair_loop import StepLoop
from plants.readings import Readings

JOINT_AND_GYRO_INPUTS = ("q", "qd", "base_quat", "base_omega")  # new values at every step
HAND_EYE_INPUTS = ("marker_pos_cam", "marker_quat_cam", "marker_vel_cam", "marker_omega_cam", "vision_valid",
                   "twist_valid", "vision_seq")  # change only when vision_seq does
GLOBAL_INPUTS = ("global_pos_base", "global_quat_base", "global_valid", "global_seq")  # change with global_seq
READING_INPUTS = JOINT_AND_GYRO_INPUTS + HAND_EYE_INPUTS + GLOBAL_INPUTS + ("grasp_confirmed",)
COMMAND_OUTPUTS = ("qd_cmd", "qdd_cmd", "phase", "offset", "capture_error", "in_corridor", "close_gripper",
                   "safe_stop", "fault", "ee_twist_cmd", "attempt", "abort_reason", "capture_error_predicted",
                   "interface_pos_est", "reach_left")
HOLD, SAFE_STOP = Phase.HOLD, Phase.SAFE_STOP
_FINISHING = frozenset({float(HOLD), float(SAFE_STOP)})  # the phases the finish rule can end in, as the FMU gives them


def finished(phase, captured, stopped):
    """The finish rule (scalars or arrays alike): HOLD with the target captured, or SAFE_STOP with the
    arm at rest (every joint command zero); the run ends stop_after_hold_s later."""
    return ((phase == HOLD) | (phase == SAFE_STOP)) & (captured | ((phase == SAFE_STOP) & stopped))


class PlannerIo:
    """An initialized planner FMU's inputs and outputs, a step at a time, moved and stepped by compiled
    code (grapple.fmi.pair_loop.StepLoop: one call per step). `extra_inputs` are inputs that readings
    do not carry (the HIL bridge's stop_request), given to `give` by name."""

    def __init__(self, fmu: PlannerFmu, outputs: tuple[str, ...] = COMMAND_OUTPUTS, extra_inputs: tuple[str, ...] = ()):
        self.fmu = fmu
        self.input_names, self.output_names = READING_INPUTS + extra_inputs, outputs
        self.loop = StepLoop(fmu, list(self.input_names), list(outputs))
        # (name, size) of each, in order: the columns of the rows take() gives (run.mcap's /fmu/steps metadata)
        self.input_variables, self.output_variables = ([(name, fmu.variables[name].size) for name in names]
                                                       for names in (self.input_names, outputs))
        values = self.loop.values
        self.given = {name: values[name] for name in self.input_names}
        self.got = {name: values[name] for name in outputs}
        self.times: list[float] = []
        self.rows: list[np.ndarray] = []  # each step's inputs, then its outputs, as the loop's row holds them
        self._sample = None  # the camera, global and grasp samples last given, by their counters

    def give(self, readings: Readings, **extra) -> None:
        """Readings to the inputs: joints and gyro every step, the camera's and global samples and the
        grasp signal when they change."""
        values = self.given
        for name in JOINT_AND_GYRO_INPUTS:
            values[name][:] = getattr(readings, name)
        sample = (readings.vision_seq, readings.global_seq, readings.grasp_confirmed)
        if sample != self._sample:
            self._sample = sample
            for name in HAND_EYE_INPUTS + GLOBAL_INPUTS:
                values[name][:] = getattr(readings, name)
            values["grasp_confirmed"][0] = readings.grasp_confirmed
        for name, value in extra.items():
            values[name][:] = value

    def step(self, t: float, h: float) -> dict[str, np.ndarray]:
        """One FMU step from t (FmuCallError if the FMU refuses it); the outputs after it, by name, and
        the step's inputs and outputs kept."""
        self.loop.step(h)
        return self.keep(t)

    def keep(self, t: float) -> dict[str, np.ndarray]:
        """The step from t just made (by `step`, or by compiled code through the loop's entry) kept for
        the records; the outputs after it, by name."""
        self.times.append(t)
        self.rows.append(self.loop.row.copy())
        return self.got

    def take(self) -> tuple[list[float], np.ndarray, np.ndarray]:
        """The steps kept since the last take: their times, and their inputs and outputs (a row each, the
        variables in the order of input_names and output_names)."""
        rows = np.array(self.rows).reshape(len(self.times), self.loop.row.size)
        split = self.loop.n_inputs
        taken = self.times, rows[:, :split], rows[:, split:]
        self.times, self.rows = [], []
        return taken

    def done(self, captured: bool) -> bool:
        """The finish rule on the outputs of the last step."""
        got = self.got
        phase = got["phase"][0]
        if phase not in _FINISHING:  # most steps: the rule's numpy costs as much as the FMU's step
            return False
        return bool(finished(int(phase), captured, not np.any(got["qd_cmd"])))


class ShadowStep:
    """A second instance of the planner FMU, stepped on the real one's latest inputs just before the
    real step and its outputs thrown away. Between two cycles of a 100 Hz loop this machine's caches
    lose the FMU's code: the rig's step takes about 100 us cold against 6 us in a tight loop, and 16 us
    right after the shadow's (bench/fmu_warm.py). The two instances share the FMU's binary, so the shadow's
    step leaves the real one's code in the caches; the real instance, its inputs and outputs are
    untouched. A shadow step that fails ends the warming, never the run."""

    def __init__(self, io: PlannerIo, parameters: dict, instance_name: str):
        self.fmu = PlannerFmu(io.fmu.path, instance_name=instance_name)
        self.fmu.initialize(0.0, parameters)
        self.loop = StepLoop(self.fmu, list(io.input_names), list(io.output_names))
        self.inputs = io.loop.row[:io.loop.n_inputs]  # the real instance's, as last given
        self.failed: str | None = None

    def step(self, h: float) -> None:
        if self.failed is None:
            self.loop.row[:self.loop.n_inputs] = self.inputs
            try:
                self.loop.step(h)
            except FmuCallError as exc:
                self.failed = str(exc)

    def close(self) -> None:
        self.fmu.close()
