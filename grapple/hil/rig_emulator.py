"""The rig emulator: a plant behind the rig's own interface, paced to wall-clock time.

Joint drives answer on CAN (bus_adapters.drives), the hand-eye camera, the gyros and the global
camera publish on Zenoh (bus_adapters.zenoh_topics), the gripper closes on command. The plant stands
still until the bridge enables the drives. Ground truth (contacts, capture, poses) goes to
`emulator_truth.jsonl` (a line per 0.1 s, flushed when written, so a killed emulator loses at most the
line of its last tick) and to the truth topic, from which the bridge takes the outcome; a thread of
its own writes and puts them, off the tick. Ends at the scenario's duration, when the
bridge says it has finished, or on SIGINT/SIGTERM, cleanly in each case.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from bus_adapters.transports import RigDrives, RigSensors, transport
from grapple.fmi.fmu_plant import make_any_plant
from grapple.hil.rig_interface import rig_facts
from grapple.records.folders import open_no_follow
from grapple.records.run_folder import WriterThread
from grapple.spec.realtime import NOT_ASKED, loop_begins, loop_ends, stage_budget, wait_until
from grapple.spec.scenario import Scenario
from grapple.spec.signals import StopOnSignal

TRUTH_PERIOD_S = 0.1
STATUS_EVERY_TICKS = 1000  # a status line every 10 s at 100 Hz
BRIDGE_LOST_S = 3.0  # no command frame for this long after the start: the bridge is gone, the run ends
TRUTH_FILE = "emulator_truth.jsonl"
# the drives take the commands and make the next instant's states this long before it (s), at most this
# share of the tick: the bridge's commands of the last period came long before
PREPARE_LEAD_S, PREPARE_LEAD_SHARE = 0.002, 0.25
STALLED_SHARE = 0.5  # of a tick: frames made this long before their instant were made before a stall


def _faults(scenario: Scenario, kind: str) -> list[dict]:
    return [f for f in scenario.hil_faults if f["kind"] == kind]


def _active(faults: list[dict], t: float) -> bool:
    return any(f["start_s"] <= t < f["end_s"] for f in faults)


# the tick's instant, stage by stage (the final truth record's tick_stages_us, bench/hil_latency.py's
# table): how late the tick began its sends, then each transport's send, as the rig's own share of
# the bridge's pose-to-command latency; then the work after them up to the tick's sleep, which must fit
# in a period less the drives' lead (1.5 ms at 500 Hz)
TICK_STAGES = ("late at the instant", "send the joint states", "put the samples and yield",
               "the tick's work (physics, next samples, truth)")
WARMUP_TICKS = 10  # left out of the tick statistics, as the bridge leaves out its first cycles


def run_emulator(scenario: Scenario, settings: dict, out_dir: Path, log=print, realtime: dict | None = None) -> dict:
    """Serve the rig interface until the run ends; returns the final truth record. `settings`: each
    transport's, from grapple.hil.rig_interface.configure_transports(..., RIG); `realtime`: what
    grapple.spec.realtime granted this process, for the truth record."""
    with RigEmulator(scenario, out_dir, log, realtime) as emulator:
        emulator.open(settings)
        while emulator.cycle():
            pass
        return emulator.close()


class RigEmulator:
    """The rig as an object: `open` (the plant, the drives on CAN, the cameras and gyro on Zenoh, the
    truth file), `cycle` (one tick of the rig: drive commands in, the plant advanced, joint states and
    samples out; False once the run is over) and `close` (the final truth record, to the bridge too)."""

    def __init__(self, scenario: Scenario, out_dir: Path, log=print, realtime: dict | None = None):
        self.scenario, self.out_dir, self.log = scenario, out_dir, log
        self.realtime = realtime or NOT_ASKED
        self.hil, self.tick = scenario.hil, scenario.hil["control_period_s"]
        self.stack = contextlib.ExitStack()  # whatever opens is closed in reverse order, also when the start fails
        self.stop = self.stack.enter_context(StopOnSignal())

    def __enter__(self) -> RigEmulator:
        return self

    def __exit__(self, *exc) -> None:
        loop_ends()
        self.stack.close()

    def open(self, settings: dict) -> None:
        """The plant, then the rig's side of each transport (`settings`: configure_transports' for the rig)."""
        scenario, hil, stack, tick = self.scenario, self.hil, self.stack, self.tick
        step = min(scenario.plant_config.physics_step_s, tick)
        config = dataclasses.replace(scenario.plant_config, physics_step_s=tick / max(1, round(tick / step)))
        self.plant = plant = make_any_plant(scenario.plant, scenario.plant_names)
        stack.callback(plant.close)
        plant.reset(config)
        self.silent_faults = _faults(scenario, "drive_silent")
        qdd_max = np.array(scenario.controller["parameters"].get("qdd_max", _table_qdd_max(plant)))
        self.started = None  # when the bridge enabled the drives (the transports' clock starts there)
        rig = rig_facts(scenario, plant.robot, qdd_max, stack, log=self.log,
                        clock=lambda: plant.time if self.started is not None else None)
        self.drives: RigDrives = transport("joint_bus", hil["joint_bus"]).open_rig(settings["joint_bus"], rig)
        self.sensors: RigSensors = transport("pose_source", hil["pose_source"]).open_rig(settings["pose_source"], rig)
        self.crash = _faults(scenario, "emulator_crash")
        self.dropouts, self.stale = _faults(scenario, "pose_dropout"), _faults(scenario, "pose_stale")
        self.truth_file = None  # opened when the bridge enables the drives: a rehearsal that never began keeps the last one's
        if os.path.lexists(self.out_dir / TRUTH_FILE):  # but a link planted in its place is refused now, not then
            os.close(open_no_follow(self.out_dir / TRUTH_FILE, os.O_RDONLY))
        self.counts = {"ticks": 0, "overruns": 0, "poses_published": 0, "poses_dropped": 0, "poses_stale": 0,
                       "bridge_lost": False, "stopped_by_signal": False, "truth_records_dropped": 0}
        self.started_tick = 0
        # a row per tick from the drives' enabling on: the seconds of each of TICK_STAGES (preallocated)
        self.tick_stages = np.zeros((int((scenario.duration_s + hil["settle_s"]) / tick * 1.2) + 100, len(TICK_STAGES)))
        self.seen_vision = self.seen_global = 0
        self.wall0 = time.monotonic()
        self.next_tick = self.wall0
        self.next_truth = 0.0
        self.log(f"rig emulator: {scenario.name} on the {scenario.plant} plant; {self.drives.describe()}; "
                 f"{self.sensors.describe()}")
        self.capture_time = self.capture_wall = None
        # the loop's lines are printed by a thread of their own: a console line costs 0.7 ms (9 the
        # first), a third of a 500 Hz tick, and once delayed the drives' echoes past the bridge's limit
        self.printer = WriterThread(capacity=64, name="rig-status")
        self.stack.callback(self.printer.drain)
        # the truth records' encoding (JSON, CDR) and put cost 0.3 ms, a sixth of a 500 Hz tick: a thread
        # of their own writes them. Started here: a thread's start in the loop cost 5 ms (its stack locked)
        self.truth_writer = WriterThread(capacity=16, name="rig-truth")
        self.stack.callback(self.truth_writer.drain)
        self._prepare(self.wall0)  # what the rig measures at its first tick
        self._prepare_drives()
        loop_begins()  # until close

    def _open_truth_file(self) -> None:
        """emulator_truth.jsonl, replacing the last rehearsal's now that this one has begun."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.truth_file = self.stack.enter_context(os.fdopen(open_no_follow(
            self.out_dir / TRUTH_FILE, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), "w"))
        self.stack.callback(self.truth_writer.drain)  # before the file closes

    def _write_truth(self, message: str, record: dict) -> None:
        """On the truth thread: the record's line in the truth file, flushed, and on the truth topic."""
        self.truth_file.write(json.dumps(record) + "\n")
        self.truth_file.flush()
        self.sensors.truth(message, record)

    def truth_record(self, final: bool = False) -> dict:
        plant, truth = self.plant, self.plant.truth()
        return {"t": round(plant.time, 6), "final": final, "started": self.started is not None,
                "captured": plant.captured, "contact_steps": plant.contact_count,
                "contact_before_capture": plant.contact_count > 0,
                "time_to_capture_s": self.capture_time, "time_to_capture_wall_s": self.capture_wall, "ee": truth.ee.position.round(6).tolist(),
                "interface": truth.interface.position.round(6).tolist(),
                "interface_quat": truth.interface.quat.round(9).tolist(), "q": truth.q.round(6).tolist(),
                "drives": self.drives.counters.as_dict(), "camera": dataclasses.asdict(plant.sensors.counters),
                **self.drives.extra_counts(), **self.counts, "realtime": self.realtime,
                **({"tick_stages_us": self._tick_budget()} if final else {})}

    def _tick_budget(self) -> dict:
        ticks = self.counts["ticks"] - self.started_tick if self.started is not None else 0
        return stage_budget(self.tick_stages[:max(ticks, 0)], TICK_STAGES, WARMUP_TICKS)

    def cycle(self) -> bool:
        """One tick of the rig; False when the run is over (the bridge finished or went quiet, no bridge
        came, the duration passed, an operator's stop)."""
        plant, drives, hil, tick, counts = self.plant, self.drives, self.hil, self.tick, self.counts
        if self.stop.reason is not None:
            return False
        now = time.monotonic()
        if now - self.drives_prepared > STALLED_SHARE * tick:  # stalled since the drives made their frames:
            self._prepare_drives()  # made again, echoing the commands that came meanwhile, as a drive's would
        # the tick's instant: what was made before it goes out, the drives' state frames (of the plant as
        # the last tick left it, echoing the last command accepted) and then the samples, the longer route:
        # the bridge takes the states while the samples are on their way; the physics runs after, off their path
        drives.send_prepared()
        states_sent = time.monotonic()
        self.sensors.send_prepared()
        samples_put = time.monotonic()
        row = counts["ticks"] - self.started_tick if self.started is not None else -1
        if 0 <= row < len(self.tick_stages):
            self.tick_stages[row, :3] = (now - self.next_tick, states_sent - now, samples_put - states_sent)
        if self.started is None:
            if drives.enabled:
                self.started, self.started_tick = now, counts["ticks"] + 1  # this tick's sends were before it
                self._open_truth_file()
                self.printer.submit(self.log, "rig emulator: drives enabled, the plant runs")
            elif now - self.wall0 > hil["startup_timeout_s"]:
                self.printer.submit(self.log, f"rig emulator: no bridge enabled the drives within "
                                    f"{hil['startup_timeout_s']:g} s; giving up")
                return False
        t = plant.time
        drives.silent = {f["joint"] for f in self.silent_faults if f["start_s"] <= t < f["end_s"]}
        if self.started is not None:
            if _active(self.crash, t):
                self.truth_writer.drain()  # what the emulator wrote before it died is in the file
                os._exit(3)  # the rehearsal's "emulator dies": no cleanup, like a crash
            plant.command(drives.step(now, tick), drives.close_gripper)
            plant.advance(tick)
            if plant.captured and self.capture_time is None:
                self.capture_time = round(plant.time, 6)  # on the plant's clock
                # and on the rehearsal's, which the bridge keeps too: wall time since the drives were enabled
                self.capture_wall = round(time.monotonic() - self.started, 6)
        self.next_tick += tick
        self._prepare(self.next_tick)
        if self.started is not None and counts["ticks"] % STATUS_EVERY_TICKS == 0:
            self.printer.submit(self.log, f"rig emulator: t = {plant.time:6.1f} s, captured {plant.captured}, contact steps "
                     f"{plant.contact_count}, rejected frames {drives.rejected_frames()}")
        if self.truth_file is not None and plant.time >= self.next_truth:
            self.next_truth += TRUTH_PERIOD_S
            self.truth_writer.submit(self._write_truth, "running", self.truth_record())
        counts["ticks"] += 1
        if self.sensors.bridge_finished or plant.time >= self.scenario.duration_s + hil["settle_s"]:
            return False
        if self.started is not None and now - max(drives.last_seen, self.started) > BRIDGE_LOST_S:
            self.printer.submit(self.log, "rig emulator: the bridge has gone quiet; the drives hold and the run ends")
            counts["bridge_lost"] = True
            return False
        if 0 <= row < len(self.tick_stages):
            self.tick_stages[row, 3] = time.monotonic() - samples_put
        if (early := self.next_tick - min(PREPARE_LEAD_S, PREPARE_LEAD_SHARE * tick) - time.monotonic()) > 0:
            time.sleep(early)
        self._prepare_drives()
        delay = self.next_tick - time.monotonic()
        if delay > 0:
            wait_until(self.next_tick, hil["tick_lead_s"])  # the instant itself: what goes out at it is stamped with it
        elif delay < -tick:
            # late by a tick or more: counted from the drives' enabling on (before it, the bridge's
            # connecting made one or two in every rehearsal), as the tick statistics are
            counts["overruns"] += self.started is not None
            self.next_tick = time.monotonic()
        return True

    def _prepare_drives(self) -> None:
        """Shortly before the next instant, the drives take the commands that came (the bridge sent them
        a period ago) and make that instant's state frames, so the instant only sends them."""
        self.drives_prepared = time.monotonic()  # before the poll: a stall after it leaves the echoes old
        self.drives.poll(self.drives_prepared)
        self.drives.prepare(*self.measured)

    def _prepare(self, instant: float) -> None:
        """What the rig measures at the tick starting at `instant` (monotonic s): the plant as it is now
        (the samples made now, the drives' states kept for that instant)."""
        readings, truth = self.plant.readings(), self.plant.truth()
        self.measured = (instant, truth.q, truth.qd, truth.gripper_closed, readings.grasp_confirmed)
        self._prepare_samples(readings, self.plant.time, stamp=time.time() + instant - time.monotonic())

    def _prepare_samples(self, readings, t: float, stamp: float) -> None:
        """The global camera's and the hand-eye camera's new samples (with the pose faults), then the
        gyro sample that closes the tick; all stamped with the tick's instant (wall-clock s)."""
        sensors, counts = self.sensors, self.counts
        if readings.global_seq != self.seen_global:
            self.seen_global = readings.global_seq
            sensors.global_pose(stamp, readings.global_pos_base, readings.global_quat_base)
        if readings.vision_seq != self.seen_vision:
            self.seen_vision = readings.vision_seq
            if _active(self.dropouts, t):
                counts["poses_dropped"] += 1
            else:
                frame_stamp = stamp
                if _active(self.stale, t):
                    frame_stamp = stamp - 1.0  # the driver republishes with an old stamp
                    counts["poses_stale"] += 1
                if readings.vision_valid:
                    if readings.twist_valid:
                        sensors.marker_twist(frame_stamp, readings.marker_vel_cam, readings.marker_omega_cam)
                    sensors.marker_pose(frame_stamp, readings.marker_pos_cam, readings.marker_quat_cam)
                else:
                    sensors.empty_frame(frame_stamp)
                counts["poses_published"] += 1
        # the gyro sample closes the tick: the bridge's cycle waits for it and for the joint states, so
        # the camera samples published before it are there when the cycle runs
        sensors.imu(stamp, readings.base_quat, readings.base_omega)

    def close(self) -> dict:
        """The final truth record, in the truth file and to the bridge; a rehearsal that never began
        (no bridge came) leaves nothing."""
        loop_ends()
        self.printer.drain()  # the loop's lines, before these
        if self.started is None and self.stop.reason is None:
            return self.truth_record(final=True)
        if self.stop.reason is not None:
            self.counts["stopped_by_signal"] = True
            self.log(f"rig emulator: {self.stop.reason}; the drives hold")
        time.sleep(0.05)
        self.drives.poll(time.monotonic())  # the bridge's last frames, so the counts are complete
        if self.truth_file is not None:
            self.truth_writer.drain()  # the running records, before the final one
            self.counts["truth_records_dropped"] = self.truth_writer.dropped
        final = self.truth_record(final=True)
        if self.truth_file is not None:
            self.truth_file.write(json.dumps(final) + "\n")
        for _ in range(3):  # the bridge may be waiting for it; repeat in case one is missed
            self.sensors.truth("finished", final)
            time.sleep(0.02)
        self.log(f"rig emulator: ended at t = {self.plant.time:.2f} s; captured {self.plant.captured}, "
                 f"contact steps {self.plant.contact_count}")
        return final


def _table_qdd_max(plant) -> np.ndarray:
    """The drives' acceleration limits: the robot table's (the planner's default qdd_max)."""
    from plants.models.catalog import robot_entry

    return np.array([j["acceleration"] for j in robot_entry(plant.robot.ref)["joints"]])
