"""The co-simulation master: steps the planner FMU (through fmpy) alongside a plant.

It is the only place that knows both sides: plant readings go to FMU inputs by name and FMU joint
commands go back to the plant (grapple.fmi.planner_io, which the HIL bridge uses too), and a Recorder
keeps what the run folder needs. Deterministic for
a scenario and seed; as fast as possible unless the scenario (or --realtime) asks for wall-clock pace.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from grapple.cosim.pair import run_pair
from grapple.fmi.fmu import PlannerFmu, check_parameters
from grapple.fmi.fmu_plant import FmuPlant, PlantFmuError, make_any_plant
from grapple.fmi.ls_bus import initialize_fmu, network_setup
from grapple.fmi.planner_io import COMMAND_OUTPUTS, READING_INPUTS, PlannerIo
from grapple.records.folders import run_folder_lock
from grapple.records.run_folder import write_run
from grapple.records.run_record import FmuIo, Progress, Recorder, RunRecord
from grapple.spec.scenario import Scenario, ScenarioError
from plants.base import Plant


class CoSimulation:
    """One run: a scenario, its FMU and its plant."""

    def __init__(self, scenario: Scenario, fmu_file: Path, plant: Plant | None = None):
        self.scenario = scenario
        self.fmu = PlannerFmu(fmu_file, instance_name=f"planner_{scenario.name}",
                              event_mode=scenario.bus_terminal is not None)
        network = network_setup(scenario)
        params = scenario.fmu_parameters()
        try:
            check_parameters(scenario, fmu_file)
        except ScenarioError:
            self.fmu.close()
            raise
        try:
            self.plant = plant or make_any_plant(scenario.plant, scenario.plant_names, Path(fmu_file).parent,
                                                 scenario.robot, scenario.fmi_version, network)
            self.plant.reset(scenario.plant_config)
        except PlantFmuError as exc:
            self.fmu.close()
            raise ScenarioError(f"scenario.plant: {exc}") from None
        initialize_fmu(self.fmu, params, network)
        # on a bus, the pair loop moves the planner's values (its bus-fed readings are outputs of it then)
        self.io = PlannerIo(self.fmu) if scenario.bus_terminal is None else None
        self.input_variables = [(name, self.fmu.variables[name].size) for name in READING_INPUTS]
        self.output_variables = [(name, self.fmu.variables[name].size) for name in COMMAND_OUTPUTS]
        self.parameters = {n: self.fmu.get([n])[n] for n in ("qd_max", "qdd_max", "capture_point_T",
                                                             "tracking_point_T", "corridor_L", "capture_radius", "q_min", "q_max",
                                                             "cam_pos_ee", "cam_quat_ee")}
        self.fmu_parameters = params

    def fmu_io(self, input_rows: list | np.ndarray, output_rows: list | np.ndarray) -> FmuIo:
        """The planner FMU's inputs and outputs of every step, for run.mcap and replays."""
        return FmuIo.of(self.fmu, self.scenario.timing["communication_step_s"], self.fmu_parameters, self.input_variables,
                        self.output_variables, input_rows, output_rows)

    def run(self, progress: Callable[[Progress], None] | None = None, realtime: bool | None = None,
            on_step: Callable[[float, dict], None] | None = None,
            stop: Callable[[], str | None] | None = None) -> RunRecord:
        """`on_step(t, inputs)` sees the FMU's inputs (name -> values, as written) before each step;
        `stop()`, asked after each step, ends the run early when it returns a reason (the record up to
        there is kept, with summary.stop_reason)."""
        sc, plant = self.scenario, self.plant
        h = sc.timing["communication_step_s"]
        pace = sc.timing["realtime"] if realtime is None else realtime
        if sc.bus_terminal is not None and (pace or on_step is not None):
            raise ScenarioError("scenario.bus: a run on FMI-LS-BUS is stepped by the compiled pair loop only: "
                                "drop timing.realtime (--realtime)")
        if isinstance(plant, FmuPlant) and not pace and on_step is None:
            return run_pair(self, progress, stop)  # both sides are FMUs: the compiled loop
        steps = int(round(sc.duration_s / h))
        recorder = Recorder(sc, plant, self.parameters, h)
        io = self.io
        settle = sc.timing["stop_after_hold_s"]
        t_done = stop_reason = None
        # the loop makes no reference cycles, and a collector pass over the growing record costs ~10 %; nor is
        # there a gc.collect() first: over a campaign worker's heap it cost a third of a kinematic-fmu run
        gc.disable()
        try:
            wall0 = time.perf_counter()
            next_report = 0.0
            for k in range(steps):
                t = k * h
                readings = plant.readings()
                io.give(readings)
                if on_step is not None:
                    on_step(t, io.given)
                out = io.step(t, h)
                recorder.step(t, readings, out)
                plant.command(out["qd_cmd"], bool(out["close_gripper"][0]))
                plant.advance(h)
                if pace:
                    lag = (t + h) - (time.perf_counter() - wall0)
                    if lag > 0:
                        time.sleep(lag)
                if progress is not None and t >= next_report:
                    progress(Progress(t, sc.duration_s, int(out["phase"][0])))
                    next_report += 1.0
                if t_done is None and io.done(plant.captured):
                    t_done = t
                if t_done is not None and t - t_done >= settle:
                    break
                if stop is not None and (stop_reason := stop()):
                    break
        finally:
            gc.enable()
        wall = time.perf_counter() - wall0
        record = recorder.finish(plant.time, wall, stop_reason)
        _, inputs_log, outputs_log = io.take()
        record.fmu_io = self.fmu_io(inputs_log, outputs_log)
        if progress is not None:
            progress(Progress(plant.time, sc.duration_s, int(io.got["phase"][0])))
        return record

    def close(self) -> None:
        self.fmu.close()
        self.plant.close()

    def __enter__(self) -> CoSimulation:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_and_write(scenario: Scenario, fmu_file: Path, out_dir: Path, progress: Callable[[Progress], None] | None = None,
                  stop: Callable[[], str | None] | None = None, realtime: bool = False, figures: bool = True) -> RunRecord:
    """One run and its run folder, holding the folder's lock throughout (a second run on the same
    folder is refused); `stop` and `progress` as for CoSimulation.run."""
    with run_folder_lock(out_dir), CoSimulation(scenario, fmu_file) as cosim:
        record = cosim.run(progress=progress, realtime=realtime or None, stop=stop)
        write_run(record, out_dir, figures=figures)
    return record
