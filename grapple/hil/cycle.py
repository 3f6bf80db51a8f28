"""The HIL bridge's cycle from the FMU's inputs to the joint commands on the wire in one compiled call
(cycle.c): the planner's step (grapple.fmi.pair_loop's pair_step), the commands made from its rate and
acceleration outputs (the link's frame core, bus_adapters.frame_core.CommandCore) and, where the link
takes them directly (the CAN link, no command fault acting), sealed and written. No Python runs
between the step and the hand-over; before it the bridge gives the FMU its inputs, after it the
records keep the step and the link counts the frames and sends the gripper's and heartbeat frames.

The compiled code makes the same frames from the same store as the link's own send_commands, which
takes every cycle the compiled one does not (a failed FMU's braking, python-can transports' writes)."""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fmu_build.native import compiled_library
from grapple.fmi.planner_io import PlannerIo

SOURCE = Path(__file__).with_name("cycle.c")
CFLAGS = ("-O2", "-std=c99", "-fPIC", "-Wall", "-Werror")


class _Cycle(ctypes.Structure):
    _fields_ = [("step", ctypes.c_void_p), ("fmu", ctypes.c_void_p), ("row", ctypes.c_void_p), ("status", ctypes.c_void_p),
                ("commands", ctypes.c_void_p), ("commands_table", ctypes.c_void_p), ("n_joints", ctypes.c_long),
                ("rate_at", ctypes.c_long), ("accel_at", ctypes.c_long), ("frames", ctypes.c_void_p),
                ("send", ctypes.c_void_p), ("sealer", ctypes.c_void_p), ("records", ctypes.c_void_p),
                ("fd", ctypes.c_int), ("pad", ctypes.c_int), ("call", ctypes.c_long), ("sent", ctypes.c_long),
                ("stepped", ctypes.c_double), ("made", ctypes.c_double), ("handed_over", ctypes.c_double)]


_library: ctypes.CDLL | None = None


def _load() -> ctypes.CDLL:
    global _library
    if _library is None:
        lib = ctypes.CDLL(str(compiled_library(SOURCE, CFLAGS)))
        lib.hil_cycle_size.restype = ctypes.c_size_t
        if lib.hil_cycle_size() != ctypes.sizeof(_Cycle):
            raise RuntimeError(f"{SOURCE.name} and {Path(__file__).name} disagree on the cycle's structure")
        lib.hil_cycle_run.argtypes = [ctypes.POINTER(_Cycle), ctypes.c_double]
        _library = lib
    return _library


@dataclass
class CycleResult:
    """One compiled cycle: the joint commands made (the frame core's buffer, valid until the next
    cycle), the bytes of their records written (None: not written, the link sends them), and when
    the step, the frames and the hand-over ended (time.monotonic()'s clock)."""

    frames: np.ndarray
    written: int | None
    stepped: float
    made: float
    handed_over: float


def _offset(row: np.ndarray, view: np.ndarray) -> int:
    return (view.__array_interface__["data"][0] - row.__array_interface__["data"][0]) // row.itemsize


class CompiledCycle:
    """The compiled cycle of one planner FMU (through `io`, its rows kept for the records) and one
    joint link (bus_adapters.bridge_io.JointLink: its frame core and, where it has one, its direct send)."""

    def __init__(self, io: PlannerIo, link, n_joints: int):
        self._lib, self.io, self.link, c = _load(), io, link, _Cycle()
        loop = io.loop
        c.step, c.fmu, c.row, c.status = loop.entry()
        core = link.commands
        c.commands, c.commands_table, c.frames = core.entry()
        c.n_joints = n_joints
        c.rate_at, c.accel_at = (_offset(loop.row, loop.values[name]) for name in ("qd_cmd", "qdd_cmd"))
        self.frames = core.out[:n_joints]
        self.direct = link.direct_send()
        if self.direct is not None:
            self._send, c.sealer, c.records, c.fd = self.direct
        self.c = c

    def run(self, t: float, h: float, now: float) -> tuple[dict[str, np.ndarray], CycleResult]:
        """The FMU's step from t by h (its inputs given), its commands made and, where the link takes
        them at `now`, written; the outputs by name. FmuCallError if the FMU refused the step."""
        c, loop = self.c, self.io.loop
        c.send = self._send if self.direct is not None and self.link.sends_directly(now) else None
        loop.before_step()
        self._lib.hil_cycle_run(c, h)
        loop.after_step(c.call)
        return self.io.keep(t), CycleResult(self.frames, c.sent if c.send else None, c.stepped, c.made, c.handed_over)
