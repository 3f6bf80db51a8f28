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
from pathlib import Path

import numpy as np
from fmpy import __file__ as _fmpy_file

from fmu_build.native import compiled_library
from grapple.fmi.fmu import FmuCallError, PlannerFmu

SOURCE = Path(__file__).with_name("pair_loop.c")
FMI_HEADERS = Path(_fmpy_file).parent / "c-code"
CFLAGS = ("-O2", "-std=c99", "-fPIC", "-Wall", "-Werror")
KINDS = {"real": 0, "integer": 1, "boolean": 2, "enumeration": 3}
FUNCTION_KINDS = {2: ("Real", "Integer", "Boolean", None), 3: ("Float64", "Int32", "Boolean", "Int64")}
CALLS = {1: "set inputs", 2: "doStep", 3: "get outputs"}
TERMINATED = 4


class _Group(ctypes.Structure):
    _fields_ = [("kind", ctypes.c_int), ("vrs", ctypes.POINTER(ctypes.c_uint)), ("n_vrs", ctypes.c_size_t),
                ("n_values", ctypes.c_size_t), ("row_index", ctypes.POINTER(ctypes.c_size_t))]


class _Fmu(ctypes.Structure):
    _fields_ = [("version", ctypes.c_int), ("instance", ctypes.c_void_p), ("do_step", ctypes.c_void_p),
                ("get", ctypes.c_void_p * 4), ("set", ctypes.c_void_p * 4),
                ("inputs", ctypes.POINTER(_Group)), ("n_inputs", ctypes.c_size_t),
                ("outputs", ctypes.POINTER(_Group)), ("n_outputs", ctypes.c_size_t), ("time", ctypes.c_double)]


class _Error(ctypes.Structure):
    _fields_ = [("fmu", ctypes.c_int), ("call", ctypes.c_int), ("status", ctypes.c_int), ("step", ctypes.c_long)]


def library_path() -> Path:
    """The compiled loop, built when missing."""
    return compiled_library(SOURCE, (*CFLAGS, f"-I{FMI_HEADERS}"), (FMI_HEADERS / "fmi3FunctionTypes.h",))


_library: ctypes.CDLL | None = None


def _load() -> ctypes.CDLL:
    global _library
    if _library is None:
        lib = ctypes.CDLL(str(library_path()))
        lib.pair_run.restype = ctypes.c_long
        lib.pair_run.argtypes = [ctypes.POINTER(_Fmu), ctypes.POINTER(_Fmu), ctypes.c_double, ctypes.c_long,
                                 ctypes.POINTER(ctypes.c_double), ctypes.c_size_t, ctypes.POINTER(ctypes.c_double),
                                 ctypes.POINTER(_Error)]
        lib.pair_step.restype = ctypes.c_int
        lib.pair_step.argtypes = [ctypes.POINTER(_Fmu), ctypes.c_double, ctypes.POINTER(ctypes.c_double),
                                  ctypes.POINTER(ctypes.c_int)]
        lib.pair_max_group_values.restype = ctypes.c_size_t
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


class PairLoop:
    """Planner and plant FMU connected name to name, stepped `run(n)` steps at a time.

    `row` has a slot for every output of either FMU that the loop moves; `slots[(side, name)]` is the
    slice of a variable's values in it (side 0 the first FMU, 1 the second). Each FMU's inputs are
    taken from the other's outputs as `connections[side]` says: {input name: output name of the other}.
    """

    def __init__(self, fmus: tuple[PlannerFmu, PlannerFmu], outputs: tuple[list[str], list[str]],
                 connections: tuple[dict[str, str], dict[str, str]]):
        lib = _load()
        self._lib, self.fmus = lib, fmus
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
        done = self._lib.pair_run(ctypes.byref(a), ctypes.byref(b), h, n_steps, self._row_ptr, self.width,
                                  log.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), ctypes.byref(self._error))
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
        struct, row, status = self._args
        self._struct.time = self.fmu.time
        call = self._lib.pair_step(struct, h, row, status)
        self.fmu.time = self._struct.time
        if call and call != TERMINATED:
            raise FmuCallError(f"{CALLS[call]} at t = {self.fmu.time:.6f} s failed with status {self._status.value}")
