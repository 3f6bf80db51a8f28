"""The HIL bridge: the same planner FMU (through fmpy) at wall-clock rate against the rig interface.

Each cycle waits for the drives' joint states of the rig's tick (the bus is the clock, as on the rig;
without them the cycle goes on at its own period), takes the newest camera, gyro and global-camera
samples from Zenoh, steps the FMU once, and sends the signed joint and gripper commands. When the
transport or a drive fails (silent drive, rejected or missing command frames, lagging drive, lost
emulator) the bridge sets the FMU's `stop_request` input: the FMU brakes to zero within its limits
and the drives hold. The run folder has the co-simulation's summary keys (the capture outcome from
the emulator's ground truth) plus loop timing and frame counters; the time series is written row by
row, so a crash loses nothing already written.
"""

from __future__ import annotations

import contextlib
import csv
import functools
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bus_adapters.frame_core import CommandCore
from bus_adapters.traffic import Traffic
from bus_adapters.transports import JointBus, PoseSource, SetupError, transport
from grapple.fmi.fmu import FmuCallError, PlannerFmu, check_parameters, file_sha256
from grapple.fmi.planner_io import SAFE_STOP, PlannerIo, ShadowStep, finished
from grapple.hil.cycle import CompiledCycle
from grapple.hil.rig_interface import rig_facts
from grapple.records.folders import run_folder_lock
from grapple.records.run_folder import RunWriter, WriterThread
from grapple.records.run_record import PHASES, StepStatistics, check_expectations
from grapple.records.summary import RunSummary
from grapple.spec.realtime import NOT_ASKED, loop_begins, loop_ends, stage_budget
from grapple.spec.scenario import MODES, Scenario
from grapple.spec.signals import StopOnSignal
from plants.description import describe
from plants.readings import Readings

OUTPUTS = ("qd_cmd", "qdd_cmd", "phase", "offset", "capture_error", "close_gripper", "safe_stop", "fault", "attempt",
           "abort_reason")
EMULATOR_LOST_S = 2.0  # no joint state for this long: the emulator is gone
RECORD_BLOCK_CYCLES = 10  # run.mcap takes the FMU steps and bus traffic of this many cycles at a time
WARMUP_CYCLES = 10  # left out of the loop statistics
# how fast the bridge's expectation of the rig's tick follows arrivals later than it (a route that got
# longer, the two clocks' drift: 200 ppm at 100 Hz); earlier ones it takes at once
TICK_CREEP_S = 2e-6
# the cycle's budget, stage by stage (summary.json timing.stages_us, bench/hil_latency.py's table)
STAGES = ("wait for the joint states", "warm the FMU (shadow step)", "wait for the tick's samples", "take the samples", "fill the FMU inputs",
          "FMU step and outputs", "make and sign the frames", "send the frames", "status and records")


@dataclass
class LoopTiming:
    period: float
    starts: list
    compute: list  # cycle start to last command frame handed over (s)
    latencies: list  # pose stamp to the command that used it (s), from cycle WARMUP_CYCLES on
    waits: list = field(default_factory=list)  # pose arrival to that command (s): the bridge's own share
    transport: list = field(default_factory=list)  # pose stamp to its arrival (s): Zenoh's share
    missed_syncs: int = 0
    # cycles that had their joint states but not their tick's gyro sample within FRAME_GRACE_S: they ran
    # on the last tick's samples (a camera frame of that tick reaches the FMU a period late)
    ticks_without_samples: int = 0
    stages: np.ndarray | None = None  # a row per cycle: the seconds of each of STAGES (preallocated)

    def stage_budget(self, cycles: int) -> dict:
        """Per stage of the cycle, p50 and p99 in microseconds, the first WARMUP_CYCLES left out."""
        return {} if self.stages is None else stage_budget(self.stages[:cycles], STAGES, WARMUP_CYCLES)

    def summary(self) -> dict:
        """Loop statistics; the first WARMUP_CYCLES cycles (first sends, first Zenoh routes) are left out."""
        starts = np.array(self.starts[WARMUP_CYCLES:])
        intervals = np.diff(starts) if len(starts) > 1 else np.zeros(1)
        jitter = np.abs(intervals - self.period)
        compute = np.array(self.compute[WARMUP_CYCLES:]) if len(self.compute) > WARMUP_CYCLES else np.zeros(1)
        lat = np.array(self.latencies) if self.latencies else np.full(1, np.nan)
        overruns, skipped = int(np.sum(compute > self.period)), int(np.sum(intervals > 2 * self.period))

        def ms(x) -> float:
            return round(float(x) * 1e3, 4)

        return {"cycles": len(self.starts), "warmup_cycles_excluded": WARMUP_CYCLES, "period_ms": ms(self.period),
                "period_jitter_p50_ms": ms(np.percentile(jitter, 50)), "period_jitter_p99_ms": ms(np.percentile(jitter, 99)),
                "period_jitter_max_ms": ms(jitter.max()), "compute_p99_ms": ms(np.percentile(compute, 99)),
                "compute_max_ms": ms(compute.max()),
                "pose_to_command_latency_p50_ms": ms(np.nanpercentile(lat, 50)),
                "pose_to_command_latency_p99_ms": ms(np.nanpercentile(lat, 99)),
                "pose_to_command_latency_max_ms": ms(np.nanmax(lat)), "pose_samples": len(self.latencies),
                "pose_arrival_to_command_p50_ms": ms(np.percentile(self.waits or [np.nan], 50)),
                "pose_arrival_to_command_p99_ms": ms(np.percentile(self.waits or [np.nan], 99)),
                "pose_transport_p50_ms": ms(np.percentile(self.transport or [np.nan], 50)),
                "pose_transport_p99_ms": ms(np.percentile(self.transport or [np.nan], 99)),
                # a miss is the bridge's own (its cycle longer than a period) or the tick's (two periods
                # or more between cycles: the rig's states late, or the loop kept from its CPU)
                "deadline_misses": overruns + skipped, "cycles_over_period": overruns, "gaps_over_two_periods": skipped,
                "missed_syncs": self.missed_syncs, "ticks_without_samples": self.ticks_without_samples,
                "stages_us": self.stage_budget(len(self.starts))}


def run_bridge(scenario: Scenario, fmu_file: Path, settings: dict, out_dir: Path, log=print, progress=None,
               realtime: dict | None = None, live_view: tuple[str, int, str] | None = None) -> dict:
    """Run the rehearsal from the bridge's side; returns summary.json's content. `settings`: each
    transport's (grapple.hil.rig_interface.configure_transports for BRIDGE). `progress(t, phase,
    stop_reason)` is called once per second of rehearsal. `realtime`: what grapple.spec.realtime
    granted this process, for the summary. `live_view`: (host, port, token) of a live view of the
    record (grapple.records.live_view), its URL said with `log`."""
    with HilBridge(scenario, fmu_file, out_dir, log, progress, realtime, live_view) as bridge:
        bridge.open(*open_rig_interface(scenario, settings, bridge.stack, log))
        while bridge.cycle():
            pass
        return bridge.close()


def open_rig_interface(scenario: Scenario, settings: dict, stack: contextlib.ExitStack,
                       log=print) -> tuple[JointBus, PoseSource, Traffic]:
    """The bridge's side of the scenario's transports (hil.joint_bus, hil.pose_source), both recording
    their traffic, closed by `stack`; the pose source first, so it is listening when the rig starts."""
    robot = describe(scenario.robot)
    traffic = Traffic()  # every frame and sample, for run.mcap
    rig = rig_facts(scenario, robot, np.zeros(len(robot.arm_joints)), stack, log=log, traffic=traffic)
    poses = transport("pose_source", scenario.hil["pose_source"]).open_bridge(settings["pose_source"], rig)
    joints = transport("joint_bus", scenario.hil["joint_bus"]).open_bridge(settings["joint_bus"], rig)
    return joints, poses, traffic


class HilBridge:
    """The bridge as an object: `open` (the FMU, the rig interface, the records), `cycle` (one control
    period: readings in, one FMU step, commands out; False once the run is over) and `close` (the
    summary and every record). The transports come in through `open` as a JointBus and a PoseSource."""

    def __init__(self, scenario: Scenario, fmu_file: Path, out_dir: Path, log=print, progress=None,
                 realtime: dict | None = None, live_view: tuple[str, int, str] | None = None):
        self.scenario, self.fmu_file, self.out_dir, self.log, self.progress = scenario, fmu_file, out_dir, log, progress
        self.realtime = realtime or NOT_ASKED
        self.live_view = live_view
        # a live view gets each cycle's records as the cycle ends, rather than a block of cycles later
        self.block_cycles = 1 if live_view is not None else RECORD_BLOCK_CYCLES
        self.hil, self.period = scenario.hil, scenario.hil["control_period_s"]
        # whatever opens is closed in reverse order, also when the start fails (no rig, no bus)
        self.stack = contextlib.ExitStack()
        self.stack.enter_context(run_folder_lock(out_dir))
        self.fmu = PlannerFmu(fmu_file, instance_name=f"hil_{scenario.name}")
        self.stack.callback(self.fmu.close)
        check_parameters(scenario, fmu_file)

    def __enter__(self) -> HilBridge:
        return self

    def __exit__(self, *exc) -> None:
        loop_ends()
        self.stack.close()

    def open(self, link: JointBus, inbox: PoseSource, traffic: Traffic) -> None:
        """Initialize the FMU, wait for the rig's first joint states, open the records, enable the drives."""
        scenario, fmu, hil, n = self.scenario, self.fmu, self.hil, self.fmu.n_joints
        self.link, self.inbox, self.traffic = link, inbox, traffic
        fmu.initialize(0.0, scenario.fmu_parameters())
        self.io = PlannerIo(fmu, OUTPUTS, ("stop_request",))
        self.shadow = None
        if hil["tick_lead_s"]:  # stepped each cycle hil.tick_lead_s before the rig's tick, which then finds the FMU warm
            self.shadow = ShadowStep(self.io, scenario.fmu_parameters(), f"hil_{scenario.name}_shadow")
            self.stack.callback(self.shadow.close)
        # from the FMU's step to the commands on the wire in one compiled call, where the link can make them
        self.compiled = CompiledCycle(self.io, link, link.n) if isinstance(getattr(link, "commands", None), CommandCore) else None
        self.readings = Readings(q=np.zeros(n), qd=np.zeros(n))  # the rig's, as its transports last told them
        self.qd_max, self.qdd_max = (np.asarray(fmu.get([k])[k]) for k in ("qd_max", "qdd_max"))
        if not link.wait_for_states(-np.inf, time.monotonic() + hil["startup_timeout_s"]):
            if link.transport_error is not None:
                raise ConnectionError(f"the rig's CAN bus failed at the start ({link.transport_error})")
            if link.profile_mismatch is not None:
                raise SetupError(link.profile_mismatch)
            raise ConnectionError(f"no joint states from the rig within {hil['startup_timeout_s']:g} s "
                                  f"({link.describe()}): is the rig emulator running?")
        # the drives start the FMU's clock, and its stale-camera stops with it: the pose route must be up
        # first (a peer link still retrying its connection loses the first seconds of samples)
        if not inbox.wait_for_tick(-np.inf, timeout_s=hil["startup_timeout_s"]):
            raise ConnectionError(f"no gyro sample from the rig within {hil['startup_timeout_s']:g} s "
                                  f"({inbox.describe()}): are the rig's pose publishers running?")
        self.log(f"HIL bridge: {self.fmu_file.name} on the rig ({link.describe()}; {inbox.describe()})")
        # the run folder, streamed (published once every record is written): the time series a row a
        # cycle, run.mcap a block of cycles at a time with the bus traffic
        self.writer = RunWriter(self.out_dir, ["t", "fmu_t", "phase", "fault", "stop_request", "vision_seq", "vision_valid"]
                                + [f"q{i + 1}" for i in range(n)] + [f"qd{i + 1}" for i in range(n)]
                                + [f"qd_cmd{i + 1}" for i in range(n)] + ["offset_fmu_m", "close_gripper", "compute_ms"],
                                compression="lz4")  # the record thread shares the interpreter with the loop
        self.stack.callback(self.writer.close)
        # every record write happens on this thread, off the control loop (a full queue drops and counts)
        self.records = WriterThread()
        self.stack.callback(self.records.drain)
        robot = describe(scenario.robot)
        self.writer.mcap.open_step_topics(list(robot.arm_joints), self.io.input_variables,
                                          self.io.output_variables, MODES[scenario.mode])
        self.writer.mcap.open_traffic_topics()
        # the step topics go out live too, as written, and the models with the camera's mount, latched (a
        # pose source with ROS 2 topics: hil.ros2)
        if (publish_latched := getattr(inbox, "publish_latched", None)) is not None:
            mount = tuple(np.asarray(fmu.get([k])[k], dtype=float) for k in ("cam_pos_ee", "cam_quat_ee"))
            publish_latched(robot.urdf.read_text(), robot.target_urdf.read_text(), (robot.ee_link, robot.camera_link, *mount))
        if (publish_steps := getattr(inbox, "publish_steps", None)) is not None:
            self.writer.mcap.mirrors.update({channel: functools.partial(publish_steps, channel)
                                             for channel in ("joints", "commands", "status")})
        self.live = None
        if self.live_view is not None:
            from grapple.records.live_view import LiveView

            self.live = LiveView(f"grapple hil {scenario.name}", *self.live_view)
            self.stack.callback(self.live.close)
            self.writer.mcap.show_live(self.live)
            self.log(f"HIL bridge: live view (Foxglove, open connection > Foxglove WebSocket) at {self.live.url}")
        self.writer.mcap.prepare_step_layouts(self.block_cycles)
        self.timing = LoopTiming(self.period, [], [], [])
        # rows for every cycle the run can have, and some (late cycles) made before the loop starts
        self.timing.stages = np.zeros((int(scenario.duration_s / self.period * 1.2) + 100, len(STAGES)))
        self._fmu_stages = (0.0, 0.0)
        self.stop_reason = None
        self.emulator_lost = False
        self.fmu_error = None  # once the FMU fails, the bridge brakes the joints itself
        self.health_limits = (hil["drive_timeout_s"], hil["max_echo_lag"], hil["max_command_errors_per_s"],
                              hil["max_state_errors_per_s"])
        self.wall0 = time.monotonic()
        self.operator = self.stack.enter_context(StopOnSignal(
            lambda reason: self.log(f"HIL bridge: {reason}: braking to a safe stop (send it again to abort)")))
        link.enable(True)
        # the rehearsal's one clock: wall time since the drives were enabled (the emulator starts its
        # plant, and counts its capture time, from the same moment); the FMU's time is k * period
        self.enabled_at = time.monotonic()
        loop_begins()  # until close
        self.last_start = time.monotonic()
        self.states_due: float | None = None  # monotonic s (_expect_next_tick)
        self.transport_from = 0  # the first of inbox.transport_delays in the statistics
        self.seen_seq = 0
        self.motion = StepStatistics(self.period, self.qd_max, self.qdd_max, link.velocities())
        # the cycles' joint rates, phases, offsets and faults, folded into the statistics a block at a time
        # (on one row, StepStatistics.add costs ~0.3 ms: a third of the loop's own work)
        self.motion_block = (np.empty((RECORD_BLOCK_CYCLES, n)), *(np.empty(RECORD_BLOCK_CYCLES) for _ in range(3)))
        self.t_done = self.rehearsed_s = None
        self.k = 0
        self.y = self.io.got

    def cycle(self) -> bool:
        """One control period; False when the run is over (its duration, the finish rule, a lost rig)."""
        k, period, link, inbox, timing = self.k, self.period, self.link, self.inbox, self.timing
        if time.monotonic() - self.enabled_at >= self.scenario.duration_s:
            return self._ended()
        began = time.perf_counter()
        # asleep on the bus until hil.tick_lead_s before the rig's next tick (when its states are due),
        # then the shadow FMU step and polling: neither a cold FMU nor a wake-up's latency is on the tick's path
        warm_s = 0.0
        lead = self.hil["tick_lead_s"]
        due = self.states_due if self.states_due is not None else self.last_start + period
        synced = link.wait_for_states(self.last_start, due - lead if lead else self.last_start + 1.5 * period)
        if not synced and lead:  # the usual case: the states were not early
            warming = time.perf_counter()
            self.shadow.step(period)
            warm_s = time.perf_counter() - warming
            synced = link.wait_for_states(self.last_start, self.last_start + 1.5 * period, poll=True)
        states_in = time.perf_counter()
        start = time.monotonic()
        t = start - self.enabled_at
        if synced:
            self._expect_next_tick(start)
        else:
            timing.missed_syncs += 1
            self.states_due = None  # learnt again from the next states that come
        timing.starts.append(start)
        self.last_start = start
        if not inbox.wait_for_tick(start - 0.5 * period) and synced:
            timing.ticks_without_samples += 1
        samples_in = time.perf_counter()
        vision, vision_seq, imu, global_pose, global_seq, truth = inbox.snapshot()
        reason = link.health(start, *self.health_limits) or self.operator.reason
        if reason and self.stop_reason is None:
            self.stop_reason = reason
            self.log(f"HIL bridge: safe stop requested at t = {t:.2f} s: {reason}")
        r = self.readings
        r.q, r.qd = link.positions(), link.velocities()
        if imu is not None:
            r.base_quat, r.base_omega = imu[1], imu[2]
        if vision is not None:
            r.marker_pos_cam, r.marker_quat_cam = vision.position, vision.quat
            r.marker_vel_cam, r.marker_omega_cam = vision.velocity, vision.omega
            r.vision_valid, r.twist_valid = bool(vision.valid), bool(vision.twist_valid)
        r.vision_seq = vision_seq
        if global_pose is not None:
            r.global_pos_base, r.global_quat_base, r.global_valid = global_pose[1], global_pose[2], True
        r.global_seq = global_seq
        r.grasp_confirmed = bool(link.grasped)
        taken = time.perf_counter()
        y, stepped, sent = self._step_and_send(r, k)
        handed_over = time.perf_counter()
        if vision is not None and vision_seq != self.seen_seq and k >= WARMUP_CYCLES:
            timing.latencies.append(time.time() - vision.stamp - (time.monotonic() - sent))
            timing.waits.append(sent - vision.received_at)
        if k == WARMUP_CYCLES:  # the poses' transport delays from here on, as the latencies (the routes' set-up left out)
            self.transport_from = len(inbox.transport_delays)
        self.seen_seq = vision_seq
        timing.compute.append(sent - start)
        phase = int(y["phase"][0])
        row = k % RECORD_BLOCK_CYCLES
        for block, value in zip(self.motion_block, (r.qd, y["phase"][0], y["offset"][0], y["fault"][0]), strict=True):
            block[row] = value
        if row == RECORD_BLOCK_CYCLES - 1:
            self._fold_motion(RECORD_BLOCK_CYCLES)
        self.records.submit(self.writer.rows, [(
            round(t, 6), round(k * period, 6), phase, int(y["fault"][0]), int(self.stop_reason is not None), vision_seq,
            int(r.vision_valid), *r.q, *r.qd, *y["qd_cmd"], float(y["offset"][0]), int(y["close_gripper"][0]),
            round((sent - start) * 1e3, 4))], k % 10 == 0)
        if k % self.block_cycles == self.block_cycles - 1:
            self._record_block(start)
        error = self.writer.error
        if error is not None and self.stop_reason is None:  # a full disk: brake first, say so after
            self.stop_reason = f"records cannot be written ({error.strerror})"
            self.log(f"HIL bridge: {self.stop_reason}: braking to a safe stop")
        if self.progress is not None and k % 100 == 0:
            self.progress(t, phase, self.stop_reason)
        if k % 10 == 0:
            inbox.publish_status(2 if phase == SAFE_STOP else 0, PHASES[phase],
                                 {"t": round(t, 3), "phase": phase, "fault": int(y["fault"][0]), "finished": False})
        if k < len(timing.stages):
            timing.stages[k] = (states_in - began - warm_s, warm_s, samples_in - states_in, taken - samples_in, *self._fmu_stages,
                                link.encoding_s, handed_over - stepped - link.encoding_s, time.perf_counter() - handed_over)
        self.k = k = k + 1
        if link.transport_error or start - link.last_received() > EMULATOR_LOST_S:
            self.emulator_lost = True
            self.stop_reason = self.stop_reason or link.health(start, *self.health_limits) or "emulator lost"
        at_rest = not np.any(y["qd_cmd"])
        if self.t_done is None and finished(phase, bool(truth.get("captured")), at_rest):
            self.t_done = t
        if (self.t_done is not None and t - self.t_done >= self.hil["settle_s"]) or (
                self.emulator_lost and phase == SAFE_STOP and at_rest):
            return self._ended()
        if (delay := start + period - time.monotonic()) > 0 and not synced:
            time.sleep(delay)  # no rig clock this cycle: keep our own period
        return True

    def _expect_next_tick(self, arrived: float) -> None:
        """When the rig's next states are due: a period after the earliest arrival of the recent ticks'
        states. Anchored on the last arrival alone, one late arrival (a slow route that tick) made the
        bridge sleep past the lead of the next, which came on time, and skip its shadow step."""
        period = self.period
        if self.states_due is None:
            self.states_due = arrived + period
            return
        due = self.states_due
        due += round((arrived - due) / period) * period  # ticks the bridge did not see, or a rig that re-phased
        due = arrived if arrived < due else due + min(arrived - due, TICK_CREEP_S)
        self.states_due = due + period

    def _fold_motion(self, rows: int) -> None:
        self.motion.add(*(block[:rows] for block in self.motion_block))

    def _ended(self) -> bool:
        """The run is over: its length on the rehearsal's clock is kept for the summary."""
        self.rehearsed_s = time.monotonic() - self.enabled_at
        return False

    def _record_block(self, cycle_start: float | None = None) -> None:
        """The FMU steps and bus traffic since the last block, handed to the record thread for run.mcap
        (`cycle_start`: time.monotonic() at the start of the block's last cycle, for the live view)."""
        self.records.submit(self._write_block, self.io.take(), self.traffic.take(), cycle_start)

    def _write_block(self, steps: tuple, traffic: tuple, cycle_start: float | None) -> None:
        if self.live is not None:
            self.live.block_began = cycle_start
        self.writer.steps(*steps)
        self.writer.traffic(*traffic)

    def _step_and_send(self, readings: Readings, k: int) -> tuple[dict, float, float]:
        """One FMU step on these readings, kept for run.mcap, and its commands sent: by the compiled
        cycle from the step to the hand-over where the link has one; once the FMU has failed, the
        bridge's own braking. Returns the outputs, when the step ended and when the joint commands
        were handed over (monotonic s)."""
        link = self.link
        if self.fmu_error is None:
            try:
                began = time.perf_counter()
                self.io.give(readings, stop_request=self.stop_reason is not None)
                given = time.perf_counter()
                if self.compiled is not None:
                    self.y, done = self.compiled.run(k * self.period, self.period, given)
                    self._fmu_stages = (given - began, done.stepped - given)
                    sent = link.send_made(done.frames, bool(self.y["close_gripper"][0]), done.made - done.stepped,
                                          done.written, done.handed_over)
                    return self.y, done.stepped, sent
                self.y = self.io.step(k * self.period, self.period)
                self._fmu_stages = (given - began, time.perf_counter() - given)
            except FmuCallError as exc:
                self.fmu_error = str(exc)
                self.stop_reason = self.stop_reason or f"FMU error: {self.fmu_error}"
                self.log(f"HIL bridge: the FMU failed at t = {time.monotonic() - self.enabled_at:.2f} s ({self.fmu_error}): "
                         "the bridge brakes the joints")
                self.y = braking_outputs(self.io.got, self.period, self.qdd_max)
        else:
            self.y = braking_outputs(self.y, self.period, self.qdd_max)
        stepped, y = time.perf_counter(), self.y
        return y, stepped, link.send_commands(y["qd_cmd"], y["qdd_cmd"], bool(y["close_gripper"][0]))

    def close(self) -> dict:
        """End the run: the drives disabled, the emulator told, the summary and every record written
        (run folder published whole); returns summary.json's content."""
        loop_ends()  # the records and figures compete with nothing
        scenario, fmu, link, inbox = self.scenario, self.fmu, self.link, self.inbox
        sim_time = self.rehearsed_s if self.rehearsed_s is not None else time.monotonic() - self.enabled_at
        wall = time.monotonic() - self.wall0
        self.timing.transport = list(inbox.transport_delays[self.transport_from:])
        link.enable(False)  # the last frame, before the emulator is told: it is counted like every other
        for _ in range(3):
            inbox.publish_status(0, "finished", {"finished": True})
            time.sleep(0.05)
        truth = _final_truth(inbox, timeout_s=0.0 if self.emulator_lost else 2.0)
        if self.k % RECORD_BLOCK_CYCLES:
            self._fold_motion(self.k % RECORD_BLOCK_CYCLES)  # the cycles since the last full block
        motion, phases = self.motion, self.motion.phases
        summary = RunSummary(
            scenario=scenario.name, plant=scenario.plant, robot=scenario.robot_name, mode=scenario.mode,
            limiter=scenario.controller["limiter"], seed=scenario.seed, fmi_version=scenario.fmi_version,
            captured=bool(truth.get("captured", False)),
            contact_before_capture=bool(truth.get("contact_before_capture", False)),
            time_to_capture_s=truth.get("time_to_capture_wall_s"), max_offset_in_entry_m=motion.max_offset_entry,
            max_joint_rate_ratio=motion.rate_ratio, max_joint_accel_ratio=motion.accel_ratio,
            max_joint_accel_ratio_before_capture=motion.accel_before, max_joint_accel_ratio_after_capture=motion.accel_after,
            safe_stop=SAFE_STOP in phases, fault=motion.fault, stop_reason=self.stop_reason,
            fmu_error=self.fmu_error, final_phase=PHASES[phases[-1]] if phases else None,
            phases=[PHASES[p] for p in phases],
            sim_time_s=round(sim_time, 6), wall_time_s=wall, realtime_factor=sim_time / wall if wall else None,
            emulator_lost=self.emulator_lost, emulator_truth_final=bool(truth.get("final", False)),
            timing=self.timing.summary(), can=link.counters.as_dict(), drives=truth.get("drives", {}),
            zenoh=inbox.counters.as_dict(),
            emulator={k: truth.get(k) for k in ("ticks", "overruns", "poses_published", "poses_dropped", "poses_stale",
                                                "tick_stages_us")},
        ).to_dict()
        summary["expectations"] = check_expectations(scenario.expect, summary)
        self._record_block()  # the last steps, and the final frames
        self.records.drain()
        summary["timing"]["record_writes_dropped"] = self.records.dropped  # a full queue: the loop did not wait
        summary["timing"]["realtime"] = self.realtime
        if self.live is not None:
            summary["live_view"] = self.live.summary()
        self.writer.fmu_metadata(str(fmu.path), file_sha256(fmu.path), self.period, scenario.fmu_parameters())
        geometry = {name: fmu.get([name])[name].tolist() for name in ("capture_point_T", "tracking_point_T")}
        geometry |= {name: float(fmu.get([name])[name][0]) for name in ("corridor_L", "capture_radius")}
        # a failed write removes the folder (the joints are at rest; nothing half-written stays) and is raised
        self.writer.finish(summary, scenario.raw, lambda folder: _write_figures(summary, folder, inbox.truth_history, geometry))
        return summary


def braking_outputs(last: dict, h: float, qdd_max: np.ndarray) -> dict:
    """The bridge's own safe stop, after the FMU failed: every joint rate toward zero by at most
    qdd_max h per cycle from the last command, fingers as they were, phase SAFE_STOP."""
    qd = np.asarray(last["qd_cmd"], dtype=float)
    step = np.clip(qd, -qdd_max * h, qdd_max * h)
    return {"qd_cmd": qd - step, "qdd_cmd": -step / h, "phase": np.array([SAFE_STOP]), "fault": np.array(last["fault"]),
            "offset": np.array([0.0]), "close_gripper": np.array(last["close_gripper"]), "safe_stop": np.array([1.0])}


def _final_truth(inbox: PoseSource, timeout_s: float) -> dict:
    """The emulator's last truth record: wait for its final one, else take the newest."""
    deadline = time.monotonic() + timeout_s
    while True:
        truth = inbox.snapshot()[5]
        if truth.get("final") or time.monotonic() >= deadline:
            return truth
        time.sleep(0.02)


def _write_figures(summary: dict, out_dir: Path, truth: list[dict], geometry: dict) -> list[Path]:
    from grapple.records.figures import hil_figure, hil_path_figure

    written = [hil_path_figure(truth, summary, geometry, out_dir / "path_xy.png")]
    with open(out_dir / "timeseries.csv") as f:
        rows = list(csv.reader(f))
    if len(rows) > 2:
        data = np.array(rows[1:], dtype=float)
        written.append(hil_figure({name: data[:, i] for i, name in enumerate(rows[0])}, summary, out_dir / "hil_timing.png"))
    return written


