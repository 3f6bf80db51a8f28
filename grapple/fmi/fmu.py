"""The planner FMU as seen by an FMI tool, through fmpy: named, array-valued inputs and outputs for
either FMI version. The master, the HIL bridge, the tests and the benchmarks all drive it this way.
"""

from __future__ import annotations

import ctypes
import functools
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave, defaultCallbacks, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
from fmpy.fmi3 import FMU3Slave
from fmpy.logging import addLoggerProxy

from fmu_build.locations import (
    cache_root,
    fmu_path,  # noqa: F401 (the file names of the FMUs; grapple.fmi.fmu is where the master looks)
)
from grapple.spec.scenario import Problems, Scenario


@dataclass(frozen=True)
class FmuVariable:
    name: str
    causality: str
    kind: str  # "real", "integer", "boolean", "enumeration" (FMI 3 only: FMI 2 reads them as integers)
    vrs: tuple[int, ...]  # one per scalar (FMI 2) or one for the whole array (FMI 3)
    size: int
    minimum: float | None = None  # the declared range (min, max), where there is one
    maximum: float | None = None
    unit: str | None = None


_KINDS = {"Real": "real", "Float64": "real", "Integer": "integer", "Int32": "integer", "Boolean": "boolean"}


def variables_of(md) -> dict[str, FmuVariable]:
    """An FMU's variables by base name (FMI 2 scalars `q[1]`.. grouped into `q`), with kind and size."""
    return _variables(md)


@functools.lru_cache(maxsize=64)  # by the description object: model_description hands out the same one
def _variables(md) -> dict[str, FmuVariable]:
    grouped: dict[str, list] = {}
    for v in md.modelVariables:
        if v.causality == "independent" or v.type in ("Binary", "Clock"):  # a bus terminal's: grapple.fmi.ls_bus
            continue
        base = v.name.split("[")[0]
        grouped.setdefault(base, []).append(v)
    out = {}
    for base, members in grouped.items():
        first = members[0]
        fmi2 = md.fmiVersion.startswith("2")
        size = len(members) if fmi2 else int(np.prod([int(d.start) for d in first.dimensions]) or 1)
        # an enumeration is an integer to FMI 2's functions, its own (Int64) kind to FMI 3's
        kind = ("integer" if fmi2 else "enumeration") if first.type == "Enumeration" else _KINDS[first.type]
        unit = first.unit or (first.declaredType.unit if first.declaredType is not None else None)
        out[base] = FmuVariable(base, first.causality, kind, tuple(m.valueReference for m in members),
                                size, _number(first.min), _number(first.max), unit)
    return out


def parameter_problems(fmu: str | Path, values: dict, duration_s: float,
                       where: str = "controller.parameters") -> list[str]:
    """What is wrong with parameter values for this FMU, each naming its key: a parameter it does not
    have, the wrong number of values, a fraction for a whole number, a value outside its declared
    range (the FMU would refuse it), or a time (unit s) longer than the run, which could never elapse."""
    import difflib

    name_of_fmu = Path(fmu).name
    variables = variables_of(model_description(fmu))
    parameters = sorted(n for n, v in variables.items() if v.causality == "parameter")
    problems = []
    for name, value in values.items():
        var = variables.get(name)
        if var is None or var.causality != "parameter":
            near = difflib.get_close_matches(name, parameters, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            problems.append(f"{where}.{name}: {name_of_fmu} has no parameter {name!r}{hint}")
            continue
        given = len(value) if isinstance(value, list | tuple) else None
        numbers = [float(v) for v in (value if given else [value])]
        if var.size > 1 and given != var.size:
            problems.append(f"{where}.{name}: {name_of_fmu} takes an array of {var.size} numbers, got {value!r}")
        elif var.size == 1 and given not in (None, 1):
            problems.append(f"{where}.{name}: {name_of_fmu} takes one number, got {value!r}")
        elif var.kind != "real" and any(v != int(v) for v in numbers):
            problems.append(f"{where}.{name}: {name_of_fmu} takes a whole number ({var.kind}), got {value!r}")
        elif var.minimum is not None and min(numbers) < var.minimum or var.maximum is not None and max(numbers) > var.maximum:
            problems.append(f"{where}.{name}: must be within [{var.minimum:g}, {var.maximum:g}] (the FMU refuses "
                            f"it), got {value!r}")
        elif var.unit == "s" and max(numbers) > duration_s:
            problems.append(f"{where}.{name}: {value!r} s could never elapse in a {duration_s:g} s run "
                            "(scenario.duration_s)")
    return problems


def _number(text) -> float | None:
    return None if text in (None, "") else float(text)


def _stamp(path: Path) -> tuple:
    """What identifies an FMU file's content here without reading it."""
    stat = path.stat()
    return str(path.resolve()), stat.st_mtime_ns, stat.st_size, stat.st_ino


@functools.lru_cache(maxsize=64)
def _description(stamp: tuple):
    return read_model_description(stamp[0])


@functools.lru_cache(maxsize=64)
def _sha256(stamp: tuple) -> str:
    import hashlib

    return hashlib.sha256(Path(stamp[0]).read_bytes()).hexdigest()


def file_sha256(path: str | Path) -> str:
    """The file's sha256, read once per content in a process."""
    return _sha256(_stamp(Path(path)))


def model_description(path: str | Path):
    """The FMU's model description, parsed once per file content in a process (campaign workers run
    the same FMUs hundreds of times; the parse costs as much as a short run). Treat it as read-only."""
    return _description(_stamp(Path(path)))


def _extracted(path: Path, md) -> tuple[str, bool]:
    """The FMU unpacked, and whether the folder is this instance's own (to delete on close). FMUs are
    unpacked once per content into the cache (shared by every process: campaign workers would
    otherwise unpack an FMU per run), unless the FMU may be instantiated only once per process (its
    instances then each get their own copy of the binary)."""
    if md.coSimulation.canBeInstantiatedOnlyOncePerProcess:
        return extract(str(path)), True
    folder = cache_root() / "unpacked" / file_sha256(path)[:16]
    if not folder.is_dir():
        folder.parent.mkdir(parents=True, exist_ok=True)
        partial = tempfile.mkdtemp(dir=folder.parent, prefix=".partial-")
        extract(str(path), unzipdir=partial)
        try:
            os.rename(partial, folder)  # atomic: a concurrent unpacking of the same FMU wins or loses whole
        except OSError:
            shutil.rmtree(partial, ignore_errors=True)
        _prune(folder.parent)
    else:
        try:  # its use: another process's pruning passes over it
            os.utime(folder)
        except OSError:
            pass
    return str(folder), False


UNPACKED_KEPT = 64  # the cache keeps this many unpacked FMUs, the most recently used,
UNUSED_FOR_S = 3600.0  # and any other still in use within the hour (another process may be running it)


def _prune(unpacked: Path) -> None:
    def last_use(p: Path) -> float:
        try:
            return p.stat().st_mtime
        except OSError:  # pruned by another process meanwhile
            return 0.0

    folders = sorted((p for p in unpacked.iterdir() if p.is_dir() and not p.name.startswith(".")), key=last_use,
                     reverse=True)
    now = time.time()
    for old in folders[UNPACKED_KEPT:]:
        if now - last_use(old) > UNUSED_FOR_S:
            shutil.rmtree(old, ignore_errors=True)


class FmuCallError(RuntimeError):
    """An FMI call returned error or fatal."""


_C_TYPES = {2: {"real": ctypes.c_double, "integer": ctypes.c_int, "boolean": ctypes.c_int},
            3: {"real": ctypes.c_double, "integer": ctypes.c_int32, "boolean": ctypes.c_bool, "enumeration": ctypes.c_int64}}
_FUNCTION_KINDS = {2: {"real": "Real", "integer": "Integer", "boolean": "Boolean"},
                   3: {"real": "Float64", "integer": "Int32", "boolean": "Boolean", "enumeration": "Int64"}}


class VariableBlock:
    """A fixed set of variables moved in one FMI call per type, through preallocated buffers.

    `values[name]` is a float array view the caller fills (inputs) or reads (outputs); `write()` and
    `read()` convert and transfer (the plant FMU's side, replays, the cross-check): fmpy's convenience
    setters rebuild ctypes arrays on every call.
    """

    def __init__(self, fmu: PlannerFmu, names: list[str]):
        self._groups = []
        self.values: dict[str, np.ndarray] = {}
        kinds = {}
        for name in names:
            if name not in fmu.variables:
                raise KeyError(f"{fmu.path.name} has no variable {name!r}")
            kinds.setdefault(fmu.variables[name].kind, []).append(fmu.variables[name])
        for kind, members in kinds.items():
            vrs = [vr for var in members for vr in var.vrs]
            n_values = sum(var.size for var in members)
            buffer = (_C_TYPES[fmu.version][kind] * n_values)()
            # reals are read and written in place; integers and booleans go through a float staging array
            as_numpy = np.ctypeslib.as_array(buffer)
            staging = as_numpy if kind == "real" else np.zeros(n_values)
            offset = 0
            for var in members:
                self.values[var.name] = staging[offset: offset + var.size]
                offset += var.size
            prefix = f"fmi{fmu.version}"
            fname = _FUNCTION_KINDS[fmu.version][kind]
            setter = getattr(fmu.slave.dll, f"{prefix}Set{fname}")
            getter = getattr(fmu.slave.dll, f"{prefix}Get{fname}")
            # the call's arguments, converted to ctypes once: (instance, vrs, nvr, values[, nValues])
            args = (ctypes.c_void_p(fmu.slave.component), (ctypes.c_uint * len(vrs))(*vrs), ctypes.c_size_t(len(vrs)),
                    buffer) + ((ctypes.c_size_t(n_values),) if fmu.version == 3 else ())
            self._groups.append((args, staging, as_numpy, setter, getter, kind))

    def write(self) -> None:
        """Transfer the values."""
        for args, staging, as_numpy, setter, _, kind in self._groups:
            if kind != "real":
                as_numpy[:] = np.rint(staging)
            status = setter(*args)
            if status > 1:
                raise FmuCallError(f"set {kind} values failed with status {status}")

    def read(self) -> None:
        for args, staging, as_numpy, _, getter, kind in self._groups:
            status = getter(*args)
            if status > 1:
                raise FmuCallError(f"get {kind} values failed with status {status}")
            if kind != "real":
                staging[:] = as_numpy


class PlannerFmu:
    """One instance of a Grapple planner FMU (FMI 2.0 or 3.0 co-simulation)."""

    def __init__(self, path: str | Path, instance_name: str = "planner", logger=None, logging_on: bool = False,
                 event_mode: bool = False):
        """`logger(status, category, message)` receives the FMU's log messages (of the categories that
        are on: all of them with `logging_on`, else none until `set_debug_logging`); `event_mode`: an FMI 3
        FMU instantiated with eventModeUsed (a network FMU's bus terminal needs it: it is in event mode
        after initialize() then)."""
        self.path = Path(path)
        self.md = model_description(self.path)
        self.version = 2 if self.md.fmiVersion.startswith("2") else 3
        self.variables = _variables(self.md)
        self._unzipdir, self._own_unzipdir = _extracted(self.path, self.md)
        cls = FMU2Slave if self.version == 2 else FMU3Slave
        ident = self.md.coSimulation.modelIdentifier
        self.slave = cls(guid=self.md.guid, unzipDirectory=self._unzipdir, modelIdentifier=ident,
                         instanceName=instance_name)
        if event_mode and self.version == 2:
            raise ValueError(f"{self.path.name}: event mode is FMI 3's")
        kwargs = {"loggingOn": logging_on, **({"eventModeUsed": True} if event_mode else {})}
        if logger is not None and self.version == 2:
            callbacks = fmi2CallbackFunctions()
            callbacks.logger = fmi2CallbackLoggerTYPE(
                lambda env, name, status, category, message: logger(status, category.decode(), message.decode()))
            callbacks.allocateMemory, callbacks.freeMemory = defaultCallbacks.allocateMemory, defaultCallbacks.freeMemory
            addLoggerProxy(ctypes.byref(callbacks))  # fmpy's native proxy formats the message's varargs
            self._callbacks = callbacks  # kept alive as long as the instance
            kwargs["callbacks"] = callbacks
        elif logger is not None:
            kwargs["logMessage"] = lambda env, status, category, message: logger(status, category.decode(), message.decode())
        self.slave.instantiate(**kwargs)
        self.time = 0.0
        self._initialized = False
        self._do_step = None

    @property
    def n_joints(self) -> int:
        return self.variables["q"].size

    def _access(self, kind: str, setter: bool):
        s = self.slave
        if self.version == 2:
            return {"real": (s.setReal, s.getReal), "integer": (s.setInteger, s.getInteger),
                    "boolean": (s.setBoolean, s.getBoolean)}[kind][0 if setter else 1]
        return {"real": (s.setFloat64, s.getFloat64), "integer": (s.setInt32, s.getInt32),
                "boolean": (s.setBoolean, s.getBoolean), "enumeration": (s.setInt64, s.getInt64)}[kind][0 if setter else 1]

    def set(self, values: dict) -> None:
        """Set inputs or parameters by name; arrays as sequences."""
        for name, value in values.items():
            var = self.variables.get(name)
            if var is None:
                raise KeyError(f"{self.path.name} has no variable {name!r}")
            flat = np.atleast_1d(np.asarray(value, dtype=float)).ravel()
            if flat.size != var.size:
                raise ValueError(f"{name}: expected {var.size} values, got {flat.size}")
            if var.kind == "boolean":
                items = [bool(x) for x in flat]
            elif var.kind in ("integer", "enumeration"):
                items = [int(x) for x in flat]
            else:
                items = [float(x) for x in flat]
            self._access(var.kind, True)(list(var.vrs), items)

    def get(self, names: list[str] | None = None) -> dict[str, np.ndarray]:
        """Outputs (or any variables) by name, as float arrays."""
        names = names or [n for n, v in self.variables.items() if v.causality == "output"]
        out = {}
        for name in names:
            var = self.variables[name]
            values = self._access(var.kind, False)(list(var.vrs), **({} if self.version == 2 else {"nValues": var.size}))
            out[name] = np.asarray(values, dtype=float)
        return out

    def initialize(self, start_time: float = 0.0, parameters: dict | None = None) -> None:
        if parameters:
            self.set(parameters)
        if self.version == 2:
            self.slave.setupExperiment(startTime=start_time)
            self.slave.enterInitializationMode()
        else:
            self.slave.enterInitializationMode(startTime=start_time)
        self.slave.exitInitializationMode()
        self.time = start_time
        self._initialized = True

    def step(self, h: float) -> None:
        self.slave.doStep(currentCommunicationPoint=self.time, communicationStepSize=h)
        self.time += h

    def block(self, names: list[str]) -> VariableBlock:
        """A preallocated transfer block for these variables (see VariableBlock)."""
        return VariableBlock(self, names)

    def fast_step(self, h: float) -> int:
        """doStep through the raw C function; returns the FMI status (0 ok, 1 warning) or raises."""
        if self._do_step is None:
            self._do_step = getattr(self.slave.dll, f"fmi{self.version}DoStep")
            self._component = ctypes.c_void_p(self.slave.component)
            if self.version == 2:  # noSetFMUStatePriorToCurrentPoint
                self._step_flags = (1,)
            else:  # noSetFMUStatePriorToCurrentPoint, then the four out-arguments (never read: no events)
                self._out_args = [ctypes.c_bool(False) for _ in range(3)] + [ctypes.c_double(0.0)]
                self._step_flags = (True, *(ctypes.byref(a) for a in self._out_args))
        status = self._do_step(self._component, self.time, h, *self._step_flags)
        if status > 1:
            raise FmuCallError(f"doStep at t = {self.time:.6f} s failed with status {status}")
        self.time += h
        return status

    def set_debug_logging(self, on: bool, categories: list[str] | None = None) -> int:
        """Switch log categories (all when None); returns the FMI status (an unknown name: error)."""
        names = categories or []
        setter = getattr(self.slave.dll, f"fmi{self.version}SetDebugLogging")
        array = (ctypes.c_char_p * max(1, len(names)))(*[n.encode() for n in names])
        return setter(ctypes.c_void_p(self.slave.component), on, ctypes.c_size_t(len(names)), array)

    def reset(self) -> None:
        self.slave.reset()
        self.time = 0.0
        self._initialized = False

    def close(self) -> None:
        try:
            if self._initialized:
                self.slave.terminate()
        finally:
            self.slave.freeInstance()
            if self._own_unzipdir:
                shutil.rmtree(self._unzipdir, ignore_errors=True)

    def __enter__(self) -> PlannerFmu:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def check_parameters(scenario: Scenario, fmu: Path) -> None:
    """The scenario's parameters against the FMU's, as a run checks them: ScenarioError names every bad one."""
    problems = Problems(parameter_problems(fmu, scenario.fmu_parameters(), scenario.duration_s))
    problems.raise_any(f"{scenario.path.name}: " if scenario.path else "")
