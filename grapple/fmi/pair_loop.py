"""FMUs stepped by compiled code: the master's inner loop when the plant is an FMU too (`PairLoop`),
and one FMU's step on its own (`StepLoop`: the planner's, in the HIL bridge and the stepped master).

Python instantiates and initialises the FMUs through fmpy (grapple.fmi.fmu.PlannerFmu), says which
output feeds which input, and then calls `PairLoop.run(n)` for a chunk of steps: pair_loop.c moves
the values and calls doStep, with no Python between the two FMUs, and hands back the row of every
step. Everything the row means (when the run is finished, contacts, records) stays in Python.
`StepLoop.step` is one FMU's inputs, doStep and outputs in one call, through the same row of doubles.

The loop is compiled once per source and compiler flags into the user's cache folder.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fmpy import __file__ as _fmpy_file

from fmu_build.locations import PACKAGES
from fmu_build.native import compiled_library
from grapple.fmi.fmu import FmuCallError, PlannerFmu
from grapple.fmi.ls_bus import CanTerminal, can_terminal

SOURCE = Path(__file__).with_name("pair_loop.c")
FMI_HEADERS = Path(_fmpy_file).parent / "c-code"
LS_BUS = PACKAGES / "fmu_src" / "ls_bus_can.c"  # the bus operations, as the network FMUs write them
CFLAGS = ("-O2", "-std=c99", "-fPIC", "-Wall", "-Werror")
KINDS = {"real": 0, "integer": 1, "boolean": 2, "enumeration": 3}
FUNCTION_KINDS = {2: ("Real", "Integer", "Boolean", None), 3: ("Float64", "Int32", "Boolean", "Int64")}
CALLS = {1: "set inputs", 2: "doStep", 3: "get outputs", 5: "the bus terminal's event"}
# a frame on the bus, as pair_loop.c's BusFrame holds it (sender 0: the first FMU)
BUS_FRAME_DTYPE = np.dtype([("t", "<f8"), ("id", "<u4"), ("sender", "u1"), ("dlc", "u1"), ("data", "u1", 8),
                            ("extended", "u1"), ("pad", "u1", 9)])
BUS_FAULT_KINDS = {"can_loss": 1, "can_corrupt": 2, "can_delay": 3, "drive_silent": 4}
BUS_COUNTERS = ("delivered", "lost", "corrupted", "delayed", "silenced", "overflow", "format_errors", "in_flight")
FRAMES_PER_STEP = 64  # room in a chunk's frame log
TERMINATED = 4


class _Group(ctypes.Structure):
    _fields_ = [("kind", ctypes.c_int), ("vrs", ctypes.POINTER(ctypes.c_uint)), ("n_vrs", ctypes.c_size_t),
                ("n_values", ctypes.c_size_t), ("row_index", ctypes.POINTER(ctypes.c_size_t))]


class _Fmu(ctypes.Structure):
    _fields_ = [("version", ctypes.c_int), ("instance", ctypes.c_void_p), ("do_step", ctypes.c_void_p),
                ("get", ctypes.c_void_p * 4), ("set", ctypes.c_void_p * 4),
                ("inputs", ctypes.POINTER(_Group)), ("n_inputs", ctypes.c_size_t),
                ("outputs", ctypes.POINTER(_Group)), ("n_outputs", ctypes.c_size_t), ("time", ctypes.c_double)]


class _Terminal(ctypes.Structure):  # pair_loop.c's BusTerminal
    _fields_ = [(name, ctypes.c_void_p) for name in ("enter_event_mode", "update_discrete_states", "enter_step_mode",
                                                      "get_clock", "set_clock", "get_binary", "set_binary")] + \
               [(name, ctypes.c_uint) for name in ("rx_data", "tx_data", "rx_clock", "tx_clock")]


def _terminal_struct(fmu: PlannerFmu, terminal: CanTerminal) -> _Terminal:
    t = _Terminal()
    for field, function in (("enter_event_mode", "EnterEventMode"), ("update_discrete_states", "UpdateDiscreteStates"),
                            ("enter_step_mode", "EnterStepMode"), ("get_clock", "GetClock"), ("set_clock", "SetClock"),
                            ("get_binary", "GetBinary"), ("set_binary", "SetBinary")):
        setattr(t, field, ctypes.cast(getattr(fmu.slave.dll, f"fmi3{function}"), ctypes.c_void_p).value)
    t.rx_data, t.tx_data, t.rx_clock, t.tx_clock = terminal.rx_data, terminal.tx_data, terminal.rx_clock, terminal.tx_clock
    return t


class _Error(ctypes.Structure):
    _fields_ = [("fmu", ctypes.c_int), ("call", ctypes.c_int), ("status", ctypes.c_int), ("step", ctypes.c_long)]


def library_path() -> Path:
    """The compiled loop, built when missing."""
    return compiled_library(SOURCE, (*CFLAGS, f"-I{FMI_HEADERS}", f"-I{LS_BUS.parent}"),
                            (FMI_HEADERS / "fmi3FunctionTypes.h", LS_BUS, LS_BUS.with_suffix(".h")))


_library: ctypes.CDLL | None = None


def _load() -> ctypes.CDLL:
    global _library
    if _library is None:
        lib = ctypes.CDLL(str(library_path()))
        lib.pair_run.restype = ctypes.c_long
        lib.pair_run.argtypes = [ctypes.POINTER(_Fmu), ctypes.POINTER(_Fmu), ctypes.POINTER(_Terminal), ctypes.c_void_p,
                                 ctypes.c_double, ctypes.c_long, ctypes.POINTER(ctypes.c_double), ctypes.c_size_t,
                                 ctypes.POINTER(ctypes.c_double), ctypes.POINTER(_Error)]
        lib.pair_step.restype = ctypes.c_int
        lib.pair_step.argtypes = [ctypes.POINTER(_Fmu), ctypes.c_double, ctypes.POINTER(ctypes.c_double),
                                  ctypes.POINTER(ctypes.c_int)]
        lib.pair_max_group_values.restype = ctypes.c_size_t
        lib.bus_new.restype = ctypes.c_void_p
        lib.bus_new.argtypes = [ctypes.c_int, ctypes.c_uint, ctypes.c_uint, ctypes.c_ulonglong]
        lib.bus_add_fault.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_double, ctypes.c_double,
                                      ctypes.c_double, ctypes.c_double]
        lib.bus_set_log.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long]
        lib.bus_logged.restype = ctypes.c_long
        lib.bus_logged.argtypes = [ctypes.c_void_p]
        lib.bus_counters.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_long)]
        lib.bus_free.argtypes = [ctypes.c_void_p]
        lib.bus_frame_size.restype = ctypes.c_size_t
        lib.bus_start.argtypes = [ctypes.POINTER(_Fmu), ctypes.POINTER(_Fmu), ctypes.POINTER(_Terminal), ctypes.c_void_p,
                                  ctypes.POINTER(ctypes.c_int)]
        if lib.bus_frame_size() != BUS_FRAME_DTYPE.itemsize:
            raise RuntimeError(f"{SOURCE.name} and {Path(__file__).name} disagree on a bus frame's layout")
        _library = lib
    return _library


def _groups(fmu: PlannerFmu, members: list[tuple[str, slice]], limit: int, keep: list):
    """The variables by type, each type one transfer (`keep` holds the ctypes arrays they point into)."""
    by_kind: dict[str, list[tuple[str, slice]]] = {}
    for name, slot in members:
        by_kind.setdefault(fmu.variables[name].kind, []).append((name, slot))
    groups = (_Group * max(1, len(by_kind)))()
    for g, (kind, items) in zip(groups, by_kind.items(), strict=False):
        vrs = [vr for name, _ in items for vr in fmu.variables[name].vrs]
        index = [i for _, slot in items for i in range(slot.start, slot.stop)]
        if len(index) > limit:
            raise ValueError(f"{fmu.path.name}: {len(index)} {kind} values in one transfer, the loop takes {limit}")
        c_vrs, c_index = (ctypes.c_uint * len(vrs))(*vrs), (ctypes.c_size_t * len(index))(*index)
        keep += [c_vrs, c_index]
        g.kind, g.vrs, g.n_vrs, g.n_values, g.row_index = KINDS[kind], c_vrs, len(vrs), len(index), c_index
    keep.append(groups)
    return groups, len(by_kind)


def _fmu_struct(fmu: PlannerFmu, ins: list[tuple[str, slice]], outs: list[tuple[str, slice]], limit: int,
                keep: list) -> _Fmu:
    """The C loop's view of one FMU: its instance, its FMI functions, and where its inputs and outputs sit in the row."""
    dll, prefix = fmu.slave.dll, f"fmi{fmu.version}"
    f = _Fmu()
    f.version, f.instance, f.time = fmu.version, fmu.slave.component, fmu.time
    f.do_step = ctypes.cast(getattr(dll, f"{prefix}DoStep"), ctypes.c_void_p).value
    for kind, name in enumerate(FUNCTION_KINDS[fmu.version]):
        name = name or "Integer"  # FMI 2 has no 64-bit integers: its enumerations are Integer
        f.get[kind] = ctypes.cast(getattr(dll, f"{prefix}Get{name}"), ctypes.c_void_p).value
        f.set[kind] = ctypes.cast(getattr(dll, f"{prefix}Set{name}"), ctypes.c_void_p).value
    f.inputs, f.n_inputs = _groups(fmu, ins, limit, keep)
    f.outputs, f.n_outputs = _groups(fmu, outs, limit, keep)
    return f


@dataclass(frozen=True)
class BusSettings:
    """How a PairLoop joins two network FMUs' CAN bus terminals (FMI-LS-BUS): directly, or through the
    bus simulation, with faults on it: (kind, joint, start_s, end_s, probability, delay_s), kind one of
    BUS_FAULT_KINDS (the first FMU's frames; drive_silent: the second's state frames of one joint,
    `state_base` + joint and `rate_base` + joint)."""

    simulated: bool = False
    state_base: int = 0x180  # the rig's JointState identifiers (bus_adapters/dbc.py)
    rate_base: int = 0x190  # its JointRate identifiers (the secoc profile's)
    seed: int = 0
    faults: tuple[tuple[str, int, float, float, float, float], ...] = ()


class PairLoop:
    """Planner and plant FMU connected name to name, stepped `run(n)` steps at a time.

    `row` has a slot for every output of either FMU that the loop moves; `slots[(side, name)]` is the
    slice of a variable's values in it (side 0 the first FMU, 1 the second). Each FMU's inputs are
    taken from the other's outputs as `connections[side]` says: {input name: output name of the other}.
    With `bus`, the two are network FMUs whose CAN bus terminals are joined too: `start_bus()` after
    both initialized, then each run's frames on the bus in `frames` (BUS_FRAME_DTYPE arrays).
    """

    def __init__(self, fmus: tuple[PlannerFmu, PlannerFmu], outputs: tuple[list[str], list[str]],
                 connections: tuple[dict[str, str], dict[str, str]], bus: BusSettings | None = None):
        lib = _load()
        self._lib, self.fmus = lib, fmus
        self._bus = None
        self.frames: list[np.ndarray] = []
        self.slots: dict[tuple[int, str], slice] = {}
        width = 0
        for side, names in enumerate(outputs):
            for name in names:
                size = fmus[side].variables[name].size
                self.slots[(side, name)] = slice(width, width + size)
                width += size
        self.width = width
        self.row = np.zeros(width)
        self._keep = []  # ctypes arrays the C structures point into
        self._structs = []
        for side, fmu in enumerate(fmus):
            outs = [(name, self.slots[(side, name)]) for name in outputs[side]]
            ins = []
            for name, source in connections[side].items():
                slot = self.slots.get((1 - side, source))
                if slot is None:
                    raise KeyError(f"{source!r} is not among the outputs the loop moves")
                if slot.stop - slot.start != fmu.variables[name].size:
                    raise ValueError(f"{name} takes {fmu.variables[name].size} values, {source} has {slot.stop - slot.start}")
                ins.append((name, slot))
            self._structs.append(_fmu_struct(fmu, ins, outs, lib.pair_max_group_values(), self._keep))
        self._error = _Error()
        self._row_ptr = self.row.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        if bus is not None:
            self._terminals = (_Terminal * 2)(*(_terminal_struct(f, can_terminal(f.path)) for f in fmus))
            self._bus = lib.bus_new(int(bus.simulated), bus.state_base, bus.rate_base, bus.seed)
            if not self._bus:
                raise MemoryError("the bus simulation's state")
            for kind, joint, start, end, probability, delay in bus.faults:
                if lib.bus_add_fault(self._bus, BUS_FAULT_KINDS[kind], joint, start, end, probability, delay):
                    raise ValueError(f"the bus simulation takes at most 8 faults, got {len(bus.faults)}")

    def start_bus(self) -> None:
        """The network FMUs' first exchange, both having left initialization (in event mode): after it
        both are in step mode."""
        status = ctypes.c_int(0)
        a, b = self._structs
        frames = np.zeros(FRAMES_PER_STEP, BUS_FRAME_DTYPE)
        self._lib.bus_set_log(self._bus, frames.ctypes.data, len(frames))
        failed = self._lib.bus_start(ctypes.byref(a), ctypes.byref(b), self._terminals, self._bus, ctypes.byref(status))
        self.frames.append(frames[: self._lib.bus_logged(self._bus)])
        if failed:
            raise FmuCallError(f"{self.fmus[failed - 1].path.name}: the bus terminal's first exchange failed with "
                               f"status {status.value}")

    def bus_counters(self) -> dict[str, int]:
        """What the bus did so far (delivered, lost, corrupted, ... frames)."""
        out = (ctypes.c_long * len(BUS_COUNTERS))()
        self._lib.bus_counters(self._bus, out)
        return dict(zip(BUS_COUNTERS, out, strict=True))

    def close(self) -> None:
        if self._bus:
            self._lib.bus_free(self._bus)
            self._bus = None

    def __del__(self) -> None:
        self.close()

    def read_outputs(self, side: int) -> None:
        """Fill the row with one FMU's current outputs (before the first step)."""
        fmu = self.fmus[side]
        for (s, name), slot in self.slots.items():
            if s == side:
                self.row[slot] = fmu.get([name])[name]

    def run(self, h: float, n_steps: int) -> tuple[np.ndarray, bool]:
        """Step both FMUs n_steps times; the rows after each step (n x width), and whether an FMU asked
        to terminate. A failed FMI call raises FmuCallError."""
        log = np.empty((n_steps, self.width))
        a, b = self._structs
        log_ptr = log.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        if self._bus:
            frames = np.zeros(n_steps * FRAMES_PER_STEP, BUS_FRAME_DTYPE)
            self._lib.bus_set_log(self._bus, frames.ctypes.data, len(frames))
        done = self._lib.pair_run(ctypes.byref(a), ctypes.byref(b), self._terminals if self._bus else None, self._bus,
                                  h, n_steps, self._row_ptr, self.width, log_ptr, ctypes.byref(self._error))
        if self._bus:
            self.frames.append(frames[: self._lib.bus_logged(self._bus)])
        for fmu, struct in zip(self.fmus, self._structs, strict=True):
            fmu.time = struct.time
        err = self._error
        if err.call and err.call != TERMINATED:
            fmu = self.fmus[err.fmu]
            raise FmuCallError(f"{fmu.path.name}: {CALLS[err.call]} at t = {fmu.time:.6f} s failed with status {err.status}")
        return log[:done], err.call == TERMINATED


class StepLoop:
    """One initialized FMU stepped by the compiled loop: `row` holds its inputs (in `inputs`' order)
    and then its outputs (in `outputs`' order); `values[name]` is a variable's view into it. The
    caller fills the inputs' views, `step(h)` transfers them, steps and reads every output back."""

    def __init__(self, fmu: PlannerFmu, inputs: list[str], outputs: list[str]):
        lib = _load()
        self._lib, self.fmu = lib, fmu
        slots, width = {}, 0
        for name in [*inputs, *outputs]:
            size = fmu.variables[name].size
            slots[name] = slice(width, width + size)
            width += size
        self.n_inputs = slots[outputs[0]].start if outputs else width
        self.row = np.zeros(width)
        self.values = {name: self.row[slot] for name, slot in slots.items()}
        for name in outputs:  # before the first step: the outputs as initialized
            self.values[name][:] = fmu.get([name])[name]
        self._keep: list = []
        self._struct = _fmu_struct(fmu, [(n, slots[n]) for n in inputs], [(n, slots[n]) for n in outputs],
                                   lib.pair_max_group_values(), self._keep)
        self._status = ctypes.c_int(0)
        self._args = (ctypes.byref(self._struct), self.row.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
                      ctypes.byref(self._status))

    def step(self, h: float) -> None:
        """Inputs, doStep by h, outputs; a failed FMI call raises FmuCallError (a warning does not)."""
        self.before_step()
        self.after_step(self._lib.pair_step(*self._args[:1], h, *self._args[1:]))

    def entry(self) -> tuple[int, int, int, int]:
        """For compiled code that steps the FMU itself: the addresses of pair_step and of its FMU, row
        and status arguments; call before_step first and after_step with what pair_step returned."""
        return (ctypes.cast(self._lib.pair_step, ctypes.c_void_p).value, ctypes.addressof(self._struct),
                self.row.ctypes.data, ctypes.addressof(self._status))

    def before_step(self) -> None:
        self._struct.time = self.fmu.time

    def after_step(self, call: int) -> None:
        """The FMU's time after a pair_step that returned `call`; FmuCallError if it failed."""
        self.fmu.time = self._struct.time
        if call and call != TERMINATED:
            raise FmuCallError(f"{CALLS[call]} at t = {self.fmu.time:.6f} s failed with status {self._status.value}")
