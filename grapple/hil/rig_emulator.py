"""The rig emulator: a plant behind the rig's own interface, paced to wall-clock time.

Joint drives answer on CAN (bus_adapters.drives), the hand-eye camera, the gyros and the global
camera publish on Zenoh (bus_adapters.zenoh_topics), the gripper closes on command. The plant stands
still until the bridge enables the drives. Ground truth (contacts, capture, poses) goes to
`emulator_truth.jsonl` (one flushed line per 0.1 s, so a killed emulator loses nothing written) and to
the truth topic, from which the bridge takes the outcome. Ends at the scenario's duration, when the
bridge says it has finished, or on SIGINT/SIGTERM, cleanly in each case.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
import os
import threading
import time
from pathlib import Path

import can
import numpy as np

from bus_adapters import zenoh_topics as zt
from bus_adapters.can_link import CanLinkServer, load_or_create_key
from bus_adapters.can_protocol import drive_side
from bus_adapters.can_transport import BusConfig, open_bus
from bus_adapters.drives import DriveSet
from grapple.fmi.fmu_plant import make_any_plant
from grapple.records.folders import open_no_follow
from grapple.spec.scenario import Scenario
from grapple.spec.signals import StopOnSignal

TRUTH_PERIOD_S = 0.1
STATUS_EVERY_TICKS = 1000  # a status line every 10 s at 100 Hz
BRIDGE_LOST_S = 3.0  # no command frame for this long after the start: the bridge is gone, the run ends
TRUTH_FILE = "emulator_truth.jsonl"


def _faults(scenario: Scenario, kind: str) -> list[dict]:
    return [f for f in scenario.hil_faults if f["kind"] == kind]


def _active(faults: list[dict], t: float) -> bool:
    return any(f["start_s"] <= t < f["end_s"] for f in faults)


FLOOD_ID = 0x321  # an identifier of no node of the rig


class CanFlood:
    """The `can_flood` fault: another node on the rig's bus sending a foreign identifier at rate_hz
    within each window (of the run's time: `clock()`), in batches of a millisecond."""

    def __init__(self, can_config: BusConfig, faults: list[dict], clock) -> None:
        self.bus = open_bus(can_config)
        self.faults, self.clock = faults, clock
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="can-flood", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        frame = can.Message(arbitration_id=FLOOD_ID, data=b"flooding", is_extended_id=False, is_rx=True)
        # the frame goes straight into every other node's receive queue of the virtual channel: its own
        # send deep-copies each frame per receiver, which at 20k frames/s would load the emulator
        # itself far more than a real bus loads its nodes (they share the one immutable frame)
        queues = [q for q in self.bus.channel if q is not self.bus.queue]
        owed, last = 0.0, time.monotonic()
        while not self._stop.wait(0.001):
            now = time.monotonic()
            t = self.clock()
            active = next((f for f in self.faults if t is not None and f["start_s"] <= t < f["end_s"]), None)
            owed = owed + (now - last) * active["rate_hz"] if active else 0.0
            last = now
            while owed >= 1.0:
                for q in queues:
                    q.put_nowait(frame)
                self.sent += 1
                owed -= 1.0

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.bus.shutdown()


def run_emulator(scenario: Scenario, can: BusConfig, zenoh_config, out_dir: Path, serve_can: bool,
                 log=print) -> dict:
    """Serve the rig interface until the run ends; returns the final truth record."""
    with RigEmulator(scenario, out_dir, log) as emulator:
        emulator.open(can, zenoh_config, serve_can)
        while emulator.cycle():
            pass
        return emulator.close()


class RigEmulator:
    """The rig as an object: `open` (the plant, the drives on CAN, the cameras and gyro on Zenoh, the
    truth file), `cycle` (one tick of the rig: drive commands in, the plant advanced, joint states and
    samples out; False once the run is over) and `close` (the final truth record, to the bridge too)."""

    def __init__(self, scenario: Scenario, out_dir: Path, log=print):
        self.scenario, self.out_dir, self.log = scenario, out_dir, log
        self.hil, self.tick = scenario.hil, scenario.hil["control_period_s"]
        self.stack = contextlib.ExitStack()  # whatever opens is closed in reverse order, also when the start fails
        self.stop = self.stack.enter_context(StopOnSignal())

    def __enter__(self) -> RigEmulator:
        return self

    def __exit__(self, *exc) -> None:
        gc.enable()
        self.stack.close()

    def open(self, can: BusConfig, zenoh_config, serve_can: bool) -> None:
        scenario, hil, stack, tick = self.scenario, self.hil, self.stack, self.tick
        step = min(scenario.plant_config.physics_step_s, tick)
        config = dataclasses.replace(scenario.plant_config, physics_step_s=tick / max(1, round(tick / step)))
        self.plant = plant = make_any_plant(scenario.plant, scenario.plant_names)
        stack.callback(plant.close)
        plant.reset(config)
        secoc = hil["can_profile"] == "secoc"
        rig_key = load_or_create_key(can.key_file, create=True) if serve_can or secoc else None
        if not secoc:
            self.log("rig emulator: WARNING: CAN profile 'plain' (hil.can_profile): the drives accept any frame with a "
                     "right CRC")
        self.server = server = CanLinkServer(can.channel, hil["can_remote_port"], rig_key, profile=hil["can_profile"],
                                             log=self.log) if serve_can else None
        if server is not None:
            stack.callback(server.close)
        bus = open_bus(can)
        stack.callback(bus.shutdown)
        self.silent_faults = _faults(scenario, "drive_silent")
        qdd_max = np.array(scenario.controller["parameters"].get("qdd_max", _table_qdd_max(plant)))
        n = len(plant.robot.arm_joints)
        self.drives = DriveSet(bus, n, qdd_max, hil["drive_timeout_s"], qd_max=plant.robot.qd_max,
                               side=drive_side(hil["can_profile"], rig_key, n))
        session = zt.open_session(zenoh_config)
        stack.callback(session.close)
        keys = zt.Keys(hil["zenoh_prefix"])
        # express: each sample goes out at once instead of waiting to be batched (the samples are small, latency counts)
        self.pubs = {name: session.declare_publisher(getattr(keys, name), express=True)
                     for name in ("empty_frame", "marker_pose", "marker_twist", "imu", "global_pose", "truth")}
        for pub in self.pubs.values():
            stack.callback(pub.undeclare)
        self.bridge_finished = False

        def on_status(sample) -> None:
            try:
                self.bridge_finished = bool(zt.decode_status(sample.payload.to_bytes())[3].get("finished"))
            except Exception:  # a status payload we cannot read does not end the run
                pass

        status_sub = session.declare_subscriber(keys.status, on_status)
        stack.callback(status_sub.undeclare)
        self.crash = _faults(scenario, "emulator_crash")
        self.dropouts, self.stale = _faults(scenario, "pose_dropout"), _faults(scenario, "pose_stale")
        self.created = not self.out_dir.exists()
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.truth_file = stack.enter_context(os.fdopen(open_no_follow(
            self.out_dir / TRUTH_FILE, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), "w"))
        self.counts = {"ticks": 0, "overruns": 0, "poses_published": 0, "poses_dropped": 0, "poses_stale": 0,
                       "bridge_lost": False, "stopped_by_signal": False}
        self.seen_vision = self.seen_global = 0
        self.started = None
        floods = _faults(scenario, "can_flood")
        self.flood = CanFlood(can, floods, lambda: plant.time if self.started is not None else None) if floods else None
        if self.flood is not None:
            stack.callback(self.flood.close)
        self.wall0 = time.monotonic()
        self.next_tick = self.wall0
        self.next_truth = 0.0
        served = f" (served on 127.0.0.1:{server.port})" if server else ""
        self.log(f"rig emulator: {scenario.name} on the {scenario.plant} plant; CAN {can.describe()}{served}; "
                 f"Zenoh prefix {keys.prefix}")
        self.capture_time = None
        gc.collect()
        gc.disable()  # no collector pauses in the paced loop; back on in close

    def truth_record(self, final: bool = False) -> dict:
        plant, truth = self.plant, self.plant.truth()
        return {"t": round(plant.time, 6), "final": final, "started": self.started is not None,
                "captured": plant.captured, "contact_steps": plant.contact_count,
                "contact_before_capture": plant.contact_count > 0,
                "time_to_capture_s": self.capture_time, "ee": truth.ee.position.round(6).tolist(),
                "interface": truth.interface.position.round(6).tolist(),
                "interface_quat": truth.interface.quat.round(9).tolist(), "q": truth.q.round(6).tolist(),
                "drives": self.drives.counters.as_dict(), "camera": dataclasses.asdict(plant.sensors.counters),
                "flood_frames": self.flood.sent if self.flood is not None else 0,
                "link_frames_filtered": self.server.counters.frames_filtered if self.server is not None else 0,
                **self.counts}

    def cycle(self) -> bool:
        """One tick of the rig; False when the run is over (the bridge finished or went quiet, no bridge
        came, the duration passed, an operator's stop)."""
        plant, drives, hil, tick, counts, pubs = self.plant, self.drives, self.hil, self.tick, self.counts, self.pubs
        if self.stop.reason is not None:
            return False
        now = time.monotonic()
        drives.poll(now)
        if self.started is None:
            if drives.enabled:
                self.started = now
                self.log("rig emulator: drives enabled, the plant runs")
            elif now - self.wall0 > hil["startup_timeout_s"]:
                self.log(f"rig emulator: no bridge enabled the drives within {hil['startup_timeout_s']:g} s; giving up")
                return False
        t = plant.time
        drives.silent = {f["joint"] for f in self.silent_faults if f["start_s"] <= t < f["end_s"]}
        if self.started is not None:
            if _active(self.crash, t):
                self.truth_file.flush()
                os._exit(3)  # the rehearsal's "emulator dies": no cleanup, like a crash
            plant.command(drives.step(now, tick), drives.close_gripper)
            plant.advance(tick)
            if plant.captured and self.capture_time is None:
                self.capture_time = round(plant.time, 6)
        readings = plant.readings()
        truth = plant.truth()
        # the joint states first: CAN through the loopback server is the slower path, so they travel
        # while the Zenoh samples are published
        drives.publish(now, truth.q, truth.qd, truth.gripper_closed, readings.grasp_confirmed)
        self._publish_samples(readings, t)
        if self.started is not None and counts["ticks"] % STATUS_EVERY_TICKS == 0:
            self.log(f"rig emulator: t = {plant.time:6.1f} s, captured {plant.captured}, contact steps "
                     f"{plant.contact_count}, rejected frames {drives.counters.rejected.rejected}")
        if plant.time >= self.next_truth:
            self.next_truth += TRUTH_PERIOD_S
            record = self.truth_record()
            self.truth_file.write(json.dumps(record) + "\n")
            self.truth_file.flush()
            pubs["truth"].put(zt.encode_status("rig_emulator", 0, "running", record))
        counts["ticks"] += 1
        if self.bridge_finished or plant.time >= self.scenario.duration_s + hil["settle_s"]:
            return False
        if self.started is not None and now - max(drives.last_seen, self.started) > BRIDGE_LOST_S:
            self.log("rig emulator: the bridge has gone quiet; the drives hold and the run ends")
            counts["bridge_lost"] = True
            return False
        self.next_tick += tick
        delay = self.next_tick - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -tick:
            counts["overruns"] += 1
            self.next_tick = time.monotonic()
        return True

    def _publish_samples(self, readings, t: float) -> None:
        """The global camera's and the hand-eye camera's new samples (with the pose faults), then the
        gyro sample that closes the tick."""
        pubs, counts = self.pubs, self.counts
        stamp = time.time()
        if readings.global_seq != self.seen_global:
            self.seen_global = readings.global_seq
            pubs["global_pose"].put(zt.encode_pose(stamp, zt.BASE_FRAME, readings.global_pos_base,
                                                   readings.global_quat_base))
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
                        pubs["marker_twist"].put(zt.encode_twist(frame_stamp, zt.CAMERA_FRAME, readings.marker_vel_cam,
                                                                 readings.marker_omega_cam))
                    pubs["marker_pose"].put(zt.encode_pose(frame_stamp, zt.CAMERA_FRAME, readings.marker_pos_cam,
                                                           readings.marker_quat_cam))
                else:
                    pubs["empty_frame"].put(zt.encode_header(frame_stamp, zt.CAMERA_FRAME))
                counts["poses_published"] += 1
        # the gyro sample closes the tick on Zenoh: the bridge's cycle waits for it and for the joint
        # states, so the camera samples published before it are there when the cycle runs
        pubs["imu"].put(zt.encode_imu(stamp, readings.base_quat, readings.base_omega))

    def close(self) -> dict:
        """The final truth record, in the truth file and to the bridge; a rehearsal that never began
        (no bridge came) leaves nothing."""
        gc.enable()
        if self.started is None and self.stop.reason is None:
            self.truth_file.close()
            (self.out_dir / TRUTH_FILE).unlink()
            if self.created:
                self.out_dir.rmdir()
            return self.truth_record(final=True)
        if self.stop.reason is not None:
            self.counts["stopped_by_signal"] = True
            self.log(f"rig emulator: {self.stop.reason}; the drives hold")
        time.sleep(0.05)
        self.drives.poll(time.monotonic())  # the bridge's last frames, so the counts are complete
        final = self.truth_record(final=True)
        self.truth_file.write(json.dumps(final) + "\n")
        for _ in range(3):  # the bridge may be waiting for it; repeat in case one is missed
            self.pubs["truth"].put(zt.encode_status("rig_emulator", 0, "finished", final))
            time.sleep(0.02)
        self.log(f"rig emulator: ended at t = {self.plant.time:.2f} s; captured {self.plant.captured}, "
                 f"contact steps {self.plant.contact_count}")
        return final


def _table_qdd_max(plant) -> np.ndarray:
    """The drives' acceleration limits: the robot table's (the planner's default qdd_max)."""
    from plants.models.catalog import robot_entry

    return np.array([j["acceleration"] for j in robot_entry(plant.robot.ref)["joints"]])
