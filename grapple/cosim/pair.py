"""The co-simulation loop when the plant is an FMU too: both FMUs stepped by compiled code
(grapple.fmi.pair_loop) one simulated second at a time, and the run's records made from the logged rows
in bulk, with the same values, finish rule and contact count as CoSimulation's step-by-step loop
(tests/test_cosim_pair.py holds them equal).
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable

import numpy as np

from grapple.fmi.fmu_plant import FmuPlant
from grapple.fmi.ls_bus import BUS_FAULT_REASONS, NETWORK_PLANNER_READINGS, TERMINAL_COUNTERS
from grapple.fmi.pair_loop import BusSettings, PairLoop
from grapple.fmi.planner_io import COMMAND_OUTPUTS, READING_INPUTS, finished
from grapple.records.run_record import STEP_COLUMNS, Progress, Recorder, RunRecord, capture_gaps, closing_steps
from grapple.spec.plant_names import MOMENTUM_OUTPUTS, TRUTH
from grapple.spec.scenario import BUS_FAULT_KINDS
from plants.geometry import quat_rotations
from plants.readings import PLANNER_READINGS

CHUNK_S = 1.0  # simulated time per call into the loop: the finish rule and progress run between calls


def run_pair(cosim, progress: Callable[[Progress], None] | None = None,
             stop: Callable[[], str | None] | None = None) -> RunRecord:
    """Run a CoSimulation whose plant is an FmuPlant (see CoSimulation.run; `stop` is asked between chunks)."""
    sc, plant, fmu = cosim.scenario, cosim.plant, cosim.fmu
    assert isinstance(plant, FmuPlant)
    h = sc.timing["communication_step_s"]
    steps = int(round(sc.duration_s / h))
    settle = sc.timing["stop_after_hold_s"]
    recorder = Recorder(sc, plant, cosim.parameters, h)
    name = plant.fmu_name
    plant_outputs = [name(c) for c in (*PLANNER_READINGS, *TRUTH)]
    if sc.bus_terminal is None:
        loop = PairLoop((fmu, plant.fmu), (list(COMMAND_OUTPUTS), plant_outputs),
                        ({r: name(r) for r in READING_INPUTS}, {name("qd_cmd"): "qd_cmd", name("close_gripper"): "close_gripper"}))
        loop.read_outputs(1)
    else:
        loop = _bus_loop(cosim, plant_outputs)
    first_row = loop.row.copy()
    gc.disable()  # as in the step-by-step loop: no reference cycles are made, and a pass costs a run's worth
    wall0 = time.perf_counter()
    try:
        rows, stop_reason = _steps(loop, sc, h, steps, settle, name("captured"), progress, stop)
        after = np.vstack([first_row[None], rows])  # the plant's outputs at t_0 .. t_K, the planner's inputs at k < K
        _records(recorder, plant, loop, after, rows, h)
        wall = time.perf_counter() - wall0
    finally:
        gc.enable()
    record = recorder.finish(plant.time, wall, stop_reason)
    fed = NETWORK_PLANNER_READINGS if sc.bus_terminal else ()  # a network planner's readings from the bus: its outputs
    record.fmu_io = cosim.fmu_io(np.hstack([rows[:, loop.slots[(0, r)]] if r in fed else after[:-1, loop.slots[(1, name(r))]]
                                            for r in READING_INPUTS]),
                                 np.hstack([rows[:, loop.slots[(0, c)]] for c in COMMAND_OUTPUTS]))
    if sc.bus_terminal is not None:
        _bus_records(record, loop, rows, h, sc.bus)
    loop.close()
    if progress is not None:
        progress(Progress(plant.time, sc.duration_s, int(record.steps[-1, 1])))
    return record


BUS_OUTPUTS = ("bus_fault", *TERMINAL_COUNTERS)


def _bus_loop(cosim, plant_outputs: list[str]) -> PairLoop:
    """Planner and plant as network FMUs on FMI-LS-BUS: the double connections less what the bus carries
    (joint states and the grasp signal one way, the commands the other), their terminals joined as
    scenario.bus says, and their first exchange made."""
    sc, plant = cosim.scenario, cosim.plant
    name, fed = plant.fmu_name, NETWORK_PLANNER_READINGS
    every = ("can_delay", "drive_silent")  # as in HIL: these hit every frame in their window
    faults = tuple((f["kind"], f["joint"], f["start_s"], f["end_s"], 1.0 if f["kind"] in every else f["probability"],
                    f["delay_s"]) for f in sc.hil_faults if f["kind"] in BUS_FAULT_KINDS)
    settings = BusSettings(simulated=sc.bus["connection"] == "simulated", seed=sc.seed, faults=faults)
    loop = PairLoop((cosim.fmu, plant.fmu), ([*COMMAND_OUTPUTS, *fed, *BUS_OUTPUTS],
                                             [*plant_outputs, name("qd_cmd"), name("close_gripper"),
                                              *TERMINAL_COUNTERS]),
                    ({r: name(r) for r in READING_INPUTS if r not in fed}, {}), bus=settings)
    loop.start_bus()
    loop.read_outputs(0)
    loop.read_outputs(1)
    return loop


def _bus_records(record, loop: PairLoop, rows: np.ndarray, h: float, bus: dict) -> None:
    """The bus's share of the record: every frame on it up to the run's last step (run.mcap's
    /can/frames, the planner's as transmitted), and summary.bus: the frames, the bus's counters (which
    run to the end of the loop's last chunk, at most CHUNK_S past the record), each FMU's, and why the
    bus stopped the run."""
    frames = np.concatenate(loop.frames)
    frames = frames[frames["t"] <= len(rows) * h + 1e-9]
    record.bus_frames = [(float(f["t"]), int(f["id"]), bool(f["extended"]), f["sender"] == 0, bytes(f["data"][: f["dlc"]]))
                         for f in frames]
    last = rows[-1] if len(rows) else loop.row
    side = {0: "planner", 1: "plant"}
    fault = int(last[loop.slots[(0, "bus_fault")]][0])
    record.summary["bus"] = {
        "connection": bus["connection"], "profile": bus["profile"], "frames_logged": len(frames),
        **{f"bus_{k}": v for k, v in loop.bus_counters().items() if k != "delivered"}, "bus_delivered": len(frames),
        **{f"{side[s]}_{c}": int(last[loop.slots[(s, c)]][0]) for s in (0, 1) for c in TERMINAL_COUNTERS},
        "fault": fault, "fault_reason": BUS_FAULT_REASONS.get(fault)}
    if fault and record.summary.get("stop_reason") is None:  # a transport fault, as HIL's bridge names its safe stops
        record.summary["stop_reason"] = f"CAN bus: {BUS_FAULT_REASONS.get(fault, f'bus fault {fault}')}"


def _steps(loop: PairLoop, sc, h: float, steps: int, settle: float, captured_name: str, progress,
           stop) -> tuple[np.ndarray, str | None]:
    """Chunks of steps until the finish rule says the run is over (or `stop` gives a reason): the rows
    of the steps the run keeps, and the stop's reason."""
    chunk = max(1, int(round(CHUNK_S / h)))
    logs, kept, t_done, stop_reason = [], None, None, None
    done = 0
    while done < steps and kept is None:
        log, terminated = loop.run(h, min(chunk, steps - done))
        logs.append(log)
        k = done + np.arange(len(log))
        phase = log[:, loop.slots[(0, "phase")]][:, 0]
        captured = log[:, loop.slots[(1, captured_name)]][:, 0] > 0.5
        stopped = ~log[:, loop.slots[(0, "qd_cmd")]].any(axis=1)
        if t_done is None:
            hits = np.flatnonzero(finished(phase, captured, stopped))
            t_done = float(k[hits[0]] * h) if hits.size else None
        if t_done is not None:
            over = np.flatnonzero(k * h - t_done >= settle)
            kept = int(k[over[0]]) + 1 if over.size else None
        done += len(log)
        if terminated and kept is None:
            kept = done
        if progress is not None:
            progress(Progress(float(k[-1] * h), sc.duration_s, int(phase[-1])))
        if kept is None and stop is not None and (stop_reason := stop()):
            kept = done
    return np.concatenate(logs)[: kept or done], stop_reason


def _records(recorder: Recorder, plant: FmuPlant, loop: PairLoop, after: np.ndarray, rows: np.ndarray,
             h: float) -> None:
    """Contacts, plant state and the recorder's tables from the logged rows (row k: the planner's outputs
    of step k, the plant's outputs after it; `after`: the rows behind the row before step 0, so its
    row k holds the plant's outputs at t_k)."""
    n_steps = len(rows)
    slots, name = loop.slots, plant.fmu_name

    def planner(var: str) -> np.ndarray:
        return rows[:, slots[(0, var)]]

    def at(var: str, upto: int = n_steps) -> np.ndarray:
        """A plant output at t_0 .. t_{upto - 1}."""
        return after[:upto, slots[(1, name(var))]]

    def outputs_at(k: int) -> dict[str, np.ndarray]:
        return {var: after[k, slot] for (side, var), slot in slots.items() if side == 1 and var in plant.outputs.values}

    n = len(plant.robot.arm_joints)
    qd_cmd = planner("qd_cmd")
    # the kinematic plant's joint rates: last step's command as it applied it (a network FMU's drives: as
    # the bus carried it, or held)
    applied = rows[:, slots[(1, name("qd_cmd"))]] if (1, name("qd_cmd")) in slots else qd_cmd
    qd = np.vstack([np.zeros((1, n)), applied[:-1]])
    captured_all = at("captured", n_steps + 1)[:, 0] > 0.5
    fingers = np.repeat(at("finger_position", n_steps + 1), len(plant.robot.finger_joints), axis=1)
    states = np.hstack([at("base_position", n_steps + 1), at("base_orientation", n_steps + 1),
                        at("q_true", n_steps + 1), fingers, at("target_position", n_steps + 1),
                        at("target_orientation", n_steps + 1)])
    row_steps = np.arange(0, n_steps, recorder.every)
    before_capture = ~captured_all
    before_capture[0] = False  # contacts count after each step
    ee_poses = np.hstack([at("ee_position", n_steps + 1), at("ee_orientation", n_steps + 1)])
    touching, clearance = plant.clearances.series(states, row_steps, before_capture, ee_poses)
    contacts = np.concatenate([[0], np.cumsum(touching[1:] & ~captured_all[1:])])  # contact steps up to t_k

    pos = {f: at(f"{f}_position") for f in ("ee", "interface", "target", "base", "camera")}
    quat = {f: at(f"{f}_orientation") for f in ("ee", "interface", "target", "base", "camera")}
    gap = capture_gaps(pos["ee"], quat_rotations(quat["ee"]), pos["interface"], plant.robot.capture_offset)
    t = np.arange(n_steps) * h
    vision_valid = at("vision_valid")[:, 0]
    captured = captured_all[:n_steps].astype(float)
    step_columns = {"t": t, "phase": planner("phase")[:, 0], "fault": planner("fault")[:, 0],
                    "safe_stop": planner("safe_stop")[:, 0], "vision_valid": vision_valid, "captured": captured,
                    "offset_fmu": planner("offset")[:, 0], "close_gripper": planner("close_gripper")[:, 0],
                    "attempt": planner("attempt")[:, 0], "abort_reason": planner("abort_reason")[:, 0],
                    "capture_error_fmu": planner("capture_error")[:, 0]}
    step_table = np.column_stack([*(step_columns[c] for c in STEP_COLUMNS), at("q_true"), qd, qd_cmd])

    seq = at("vision_seq")[:, 0]
    new = np.concatenate([[True], seq[1:] != seq[:-1]]) & (vision_valid > 0.5)
    marker_pos, marker_quat = at("marker_pos_cam"), at("marker_quat_cam")
    samples = [(float(t[k]), marker_pos[k].copy(), marker_quat[k].copy()) for k in np.flatnonzero(new)]

    r = row_steps
    momentum = np.full((len(r), 6), np.nan)
    for i, k in enumerate(r):
        if k % recorder.momentum_every == 0:
            momentum[i] = np.concatenate(plant.momentum_of({c: after[k, slots[(1, name(c))]] for c in MOMENTUM_OUTPUTS}, qd[k]))
    row_inputs = {"t": t[r], "phase": step_columns["phase"][r], "fault": step_columns["fault"][r],
                  "vision_valid": vision_valid[r], "marker_in_view": at("marker_in_view")[r, 0],
                  "offset_fmu_m": step_columns["offset_fmu"][r], "capture_error_fmu_m": step_columns["capture_error_fmu"][r],
                  "reach_left_fmu_m": planner("reach_left")[r, 0], "in_corridor": planner("in_corridor")[r, 0],
                  "close_gripper": step_columns["close_gripper"][r], "safe_stop": step_columns["safe_stop"][r],
                  "captured": captured[r], "clearance_m": clearance, "contact_steps": contacts[r],
                  **{f"{f}_position": pos[f][r] for f in pos}, **{f"{f}_quat": quat[f][r] for f in quat},
                  "q": at("q_true")[r], "qd": qd[r], "qd_cmd": qd_cmd[r], "interface_pos_est": planner("interface_pos_est")[r],
                  "marker_pos_cam": marker_pos[r], "momentum": momentum}
    recorder.load(step_table, row_inputs, samples, gap[closing_steps(step_columns["close_gripper"])].tolist())

    # the plant as the step-by-step loop leaves it: counters as last read, state after the last step
    plant.show(outputs_at(n_steps - 1), qd[-1])
    plant.readings()
    plant.show(outputs_at(n_steps), qd_cmd[-1])
    for _ in range(n_steps):
        plant.time += h  # summed step by step, as the other loop does
    plant.captured = bool(captured_all[-1])
    plant.contact_count = int(contacts[-1])
