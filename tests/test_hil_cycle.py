"""The HIL bridge's compiled cycle (grapple/hil/cycle.c) against the bridge's Python path: the same
planner FMU steps on the same inputs, the same frames reach the rig over a real CAN link (in the
same order, with the gripper's and heartbeat frames), the same records, with and without a command
fault acting (which the compiled cycle leaves to the link's Python path)."""

from __future__ import annotations

import time

import can
import numpy as np
import pytest

from bus_adapters.bridge_io import JointLink, TransmitFaults
from bus_adapters.can_link import CanLinkBus, CanLinkServer, load_or_create_key
from bus_adapters.can_protocol import bridge_side
from bus_adapters.frame_core import RECORD
from bus_adapters.traffic import Traffic
from grapple.fmi.fmu import PlannerFmu
from grapple.fmi.planner_io import PlannerIo
from grapple.hil.cycle import CompiledCycle
from plants.readings import Readings
from tests.fmu_sequence import H, input_sequence

STEPS = 120


class _Side:
    """One bridge's FMU and CAN link, and the rig end that receives its frames."""

    def __init__(self, name: str, fmu_path, profile: str, key: bytes, faults: list[TransmitFaults]):
        self.server = CanLinkServer(f"cycle_{name}", 0, key, profile=profile)
        self.rig = can.Bus(interface="virtual", channel=f"cycle_{name}", receive_own_messages=False)
        self.bus = CanLinkBus(f"tcp://127.0.0.1:{self.server.port}", key=key, profile=profile)
        self.fmu = PlannerFmu(fmu_path, instance_name=name)
        self.fmu.initialize()
        self.io = PlannerIo(self.fmu, extra_inputs=("stop_request",))
        self.traffic = Traffic()
        self.link = JointLink(self.bus, self.fmu.n_joints, faults=faults, seed=3, side=bridge_side(profile, key, self.fmu.n_joints),
                              traffic=self.traffic)
        self.received: list[tuple[int, bytes]] = []

    def take_received(self, expected: int) -> None:
        deadline = time.monotonic() + 5
        while len(self.received) < expected and time.monotonic() < deadline:
            msg = self.rig.recv(0.05)
            if msg is not None:
                self.received.append((msg.arbitration_id, bytes(msg.data)))

    def close(self) -> None:
        self.fmu.close()
        self.bus.shutdown()
        self.rig.shutdown()
        self.server.close()


@pytest.mark.parametrize("profile", ["secoc", "plain"])
@pytest.mark.parametrize("fault", [None, TransmitFaults(loss=0.3)], ids=["no fault", "command frames lost"])
def test_the_compiled_cycle_steps_and_sends_what_the_python_path_does(fmus, tmp_path, profile, fault):
    key = load_or_create_key(tmp_path / "rig.key", create=True)
    faults = [fault] if fault else []
    compiled, python = (_Side(f"{profile}_{name}_{id(fault)}", fmus[("rig", 3)], profile, key, faults)
                        for name in ("compiled", "python"))
    try:
        cycle = CompiledCycle(compiled.io, compiled.link, compiled.link.n)
        written = []
        for k, inputs in enumerate(input_sequence(compiled.fmu.n_joints, STEPS)):
            readings = Readings(**{name: np.asarray(value) if isinstance(value, list) else value
                                   for name, value in inputs.items() if name != "stop_request"})
            close = k >= STEPS // 2  # the gripper's command: sent at the first cycle and when it changes
            for side in (compiled, python):
                side.io.give(readings, stop_request=inputs["stop_request"])
                # the heartbeat every 25 cycles on both sides alike, the gripper's command only when it
                # changes (their own refreshes follow the clock)
                side.link._heartbeat_sent_at = -np.inf if k % 25 == 0 else np.inf
                side.link._gripper_sent_at = np.inf
            y, done = cycle.run(k * H, H, time.monotonic())
            compiled.link.send_made(done.frames, close, done.made - done.stepped, done.written, done.handed_over)
            written.append(done.written)
            reference = python.io.step(k * H, H)
            python.link.send_commands(reference["qd_cmd"], reference["qdd_cmd"], close)
            for name, value in reference.items():
                np.testing.assert_array_equal(y[name], value, err_msg=f"{name} at step {k}")
        for side in (compiled, python):
            side.take_received(python.link.counters.frames_sent)
        assert compiled.received == python.received and len(python.received) == python.link.counters.frames_sent
        assert compiled.link.counters == python.link.counters
        steps_c, steps_p = compiled.io.take(), python.io.take()
        assert steps_c[0] == steps_p[0] and all(np.array_equal(a, b) for a, b in zip(steps_c[1:], steps_p[1:], strict=True))
        traffic_c, traffic_p = ([f[1:] for f in side.traffic.take()[0]] for side in (compiled, python))
        assert traffic_c == traffic_p  # the same frames recorded as sent, in order
        n = compiled.link.n
        if fault is None:  # every cycle wrote its commands from compiled code, whole
            assert written == [n * RECORD] * STEPS
        else:  # a command fault acts frame by frame: the link's Python path sent them
            assert written == [None] * STEPS and python.link.counters.injected_lost > 0
    finally:
        compiled.close()
        python.close()
