"""Build the Grapple FMUs: CasADi code generation -> modelDescription.xml -> compile -> zip -> validate
with fmpy. Writes dist/GrapplePlanner_<robot>_fmi<2|3>.fmu (the planner) and, for the shipped robots,
dist/GrapplePlant_<robot>_fmi<2|3>.fmu (the kinematic plant, plant_fmu/), from one instance source.

    python build.py                      # both robots, both FMI versions
    python build.py --robot rig --fmi 3  # one of them
    python build.py --urdf my.urdf --ee-frame tool0 --camera-frame cam --base-joint free-flyer --name mine

Nothing half-written is ever left in dist/: each FMU is assembled in a temporary folder, validated,
then moved into place. An FMU whose inputs (sources, model, options) are unchanged is skipped.
"""

from __future__ import annotations

import argparse
import html
import os
import re
import shutil
import subprocess
import sys
import tempfile
import uuid
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import casadi
import fmpy
import fmpy.validation

from controller.robot_model import RobotModel, RobotModelError, load_robot
from controller.step import StepFunction, build_step_function
from controller.variables import Fault, PlannerDefaults, Variable, variable_table
from fmu_build import can_bus
from fmu_build.locations import PACKAGES, fmi_headers, fmu_folder, fmu_path, inputs_digest, model_identifier, stamp_path
from plant_fmu.model import build_plant_functions
from plants.description import describe
from plants.models.catalog import SHIPPED, RobotTableError, resolve_robot, robot_entry, robot_files, robot_name, table_file

FMU_SRC = PACKAGES / "fmu_src"
FMI_HEADERS = fmi_headers()
WRAPPERS = {2: "fmi2_wrapper.c", 3: "fmi3_wrapper.c"}
PLATFORM_DIRS = {2: "linux64", 3: "x86_64-linux"}
CFLAGS = ["-std=c99", "-O2", "-fPIC", "-fvisibility=hidden", "-Wall", "-Wno-unused-parameter"]

UNIT_BASES = {"rad": {"rad": 1}, "m": {"m": 1}, "s": {"s": 1}, "1": {}, "m/s": {"m": 1, "s": -1},
              "rad/s": {"rad": 1, "s": -1}, "rad/s2": {"rad": 1, "s": -2}, "1/s": {"s": -1}, "1/s2": {"s": -2},
              "m.s": {"m": 1, "s": 1}, "rad.s": {"rad": 1, "s": 1}}


class BuildError(RuntimeError):
    """A build that cannot go on; the message says why."""


@dataclass(frozen=True)
class RobotSpec:
    """What one planner FMU is built from."""

    name: str
    urdf: Path
    ee_frame: str
    camera_frame: str
    base_joint: str | None
    defaults: PlannerDefaults
    ref: str | None = None  # a robots-table robot's reference (plants/models/catalog.py); None for --urdf


def shipped_specs() -> dict[str, RobotSpec]:
    """The robots of plants/models/robots.toml, by name."""
    return {name: robot_spec(name) for name in SHIPPED}


def robot_spec(ref: str) -> RobotSpec:
    """A robot of a robots table (the shipped one or a user's), with its planner geometry."""
    entry = robot_entry(ref)
    plan = entry["planner"]
    handle_to_com = -(entry["target"]["size"][0] / 2 + entry["target"]["handle"]["stalk_length"])
    return RobotSpec(
        name=robot_name(ref), urdf=robot_files(ref)[0], ee_frame=entry["ee_frame"],
        camera_frame=entry["camera_frame"], base_joint=entry["base_joint"],
        defaults=PlannerDefaults(
            tracking_point_T=(plan["tracking_offset"], 0.0, 0.0),
            capture_point_T=(plan["capture_offset"], 0.0, 0.0),
            target_com_T=(handle_to_com, 0.0, 0.0), corridor_L=plan["corridor_L"],
            capture_radius=plan["capture_radius"],
            qdd_max=tuple(j["acceleration"] for j in entry["joints"])), ref=ref)


KINDS = ("planner", "plant")


LOG_CATEGORIES = (  # warnings and errors first: fmu_instance.c addresses them by position
    ("logStatusWarning", "Warnings: non-finite or implausible inputs (the FMU goes to SAFE_STOP)"),
    ("logStatusError", "Errors: calls out of order, bad value references, a failed step"),
    ("grapplePhase", "Each change of the planner's phase"),
    ("grappleSafeStop", "Each change of the fault code: the planner's safe stops"),
)
PLANT_LOG_CATEGORIES = (
    ("logStatusWarning", "Warnings"),
    ("logStatusError", "Errors: calls out of order, bad value references, non-finite inputs, a failed step"),
)


@dataclass(frozen=True)
class FmuModel:
    """What one FMU is made of: its CasADi functions (the step first; a plant also has an init), its
    variable table, and what it says about itself. The planner and the plant differ only here."""

    kind: str
    robot: str
    functions: tuple[casadi.Function, ...]
    table: list[Variable]
    sizes: tuple[int, int, int, int]  # input, parameter, output and state values
    state_start: tuple[float, ...]
    defines: tuple[str, ...]  # model-specific lines of grapple_model.h
    log_categories: tuple[tuple[str, str], ...]
    description: str
    driving: str  # the "Driving it" paragraph of documentation/index.html
    bus: str | None = None  # a network FMU's bus terminal (can_bus.py); None: the double interface

    @property
    def identifier(self) -> str:
        return model_identifier(self.robot, self.kind, self.bus)


def with_bus(model: FmuModel, bus: str) -> FmuModel:
    """The model as a network FMU with a bus terminal (FMI 3): its table and C defines (can_bus.py)."""
    table = can_bus.bus_table(model.kind, model.table)
    return replace(model, table=table, defines=model.defines + can_bus.bus_defines(model.kind, table), bus=bus,
                   description=f"{model.description}; a network FMU (FMI-LS-BUS {can_bus.LS_BUS_VERSION}) with the "
                   f"rig's CAN bus terminal {can_bus.TERMINAL}")


def planner_model(robot: str, step: StepFunction) -> FmuModel:
    n_in, n_par = step.inputs.size, step.params.size
    return FmuModel(
        "planner", robot, (step.function,), step.table, (n_in, n_par, step.outputs.size, step.state.size),
        tuple(step.x0), (f"#define GRAPPLE_FAULT_VALUE {n_in + n_par + step.outputs.slices['fault'].start}",
                         f"#define GRAPPLE_PHASE_VALUE {n_in + n_par + step.outputs.slices['phase'].start}",
                         f"#define GRAPPLE_FAULT_IMPLAUSIBLE_INPUT {int(Fault.IMPLAUSIBLE_INPUT)}",
                         "#define GRAPPLE_N_NOISE 0", "#define GRAPPLE_CHECKS_OUTPUTS 1"),
        LOG_CATEGORIES,
        f"Grapple vision-guided capture planner for the {robot} robot: tracking point, entry line, "
        "joint limiter (Zhu et al. 2012)", PLANNER_DRIVING)


def plant_model(spec: RobotSpec) -> FmuModel:
    robot = load_spec_robot(spec)
    planner_inputs = [v for v in variable_table(robot, spec.defaults) if v.causality == "input"]
    plant = build_plant_functions(robot, describe(spec.ref), planner_inputs)
    seed = plant.inputs.size + plant.params.slices["seed"].start
    return FmuModel(
        "plant", spec.name, (plant.step, plant.init), plant.table,
        (plant.inputs.size, plant.params.size, plant.outputs.size, plant.state.size), (0.0,) * plant.state.size,
        ("#define GRAPPLE_HAS_INIT 1", f"#define GRAPPLE_SEED_VALUE {seed}",
         f"#define GRAPPLE_N_UNIFORM {plant.n_uniform}", f"#define GRAPPLE_N_NOISE {plant.n_uniform + plant.n_normal}",
         "#define GRAPPLE_REFUSES_NON_FINITE_INPUTS 1", "#define GRAPPLE_CHECKS_OUTPUTS 0"),
        PLANT_LOG_CATEGORIES,
        f"Grapple kinematic plant of the {spec.name} robot: a free-floating base that keeps its momentum, "
        "joint servos, a coasting target, hand-eye and global cameras, encoders and gyro", PLANT_DRIVING)


# ---------------------------------------------------------------- generated C
def _c_double(x: float) -> str:
    return repr(float(x))


def code_prefix(model: FmuModel, version: int) -> str:
    """The prefix of every C symbol the FMU's generated code defines: the model identifier and the FMI
    version, so the sources of any set of Grapple's FMUs (both versions of one model too) link into
    one program. Its FMI functions take the model identifier as the standard's FMIx_FUNCTION_PREFIX."""
    return f"{model.identifier}_fmi{version}"


def model_header(model: FmuModel, token: str, version: int) -> str:
    """grapple_model.h: the variable table as C data for fmu_instance.c, and the CasADi functions under
    their model-prefixed names (FMI 3 reads enumerations with its Int64 functions, FMI 2 as integers)."""
    kinds = {"real": "KIND_REAL", "integer": "KIND_INTEGER", "boolean": "KIND_BOOLEAN"}

    def kind(var: Variable) -> str:
        return "KIND_ENUMERATION" if var.enumeration is not None and version == 3 else kinds[var.kind]

    caus = {"input": "CAUSALITY_INPUT", "parameter": "CAUSALITY_PARAMETER", "structuralParameter": "CAUSALITY_PARAMETER",
            "output": "CAUSALITY_OUTPUT"}
    rows, scalar_var, starts, offset = [], [], [], 0
    ranges = [f"    {{{i}, {_c_double(v.minimum)}, {_c_double(v.maximum)}}}," for i, v in enumerate(model.table)
              if v.minimum is not None]
    for index, var in enumerate(model.table):
        rows.append(f'    {{"{var.name}", {offset}, {var.size}, {kind(var)}, {caus[var.causality]}}},')
        scalar_var += [str(index)] * var.size
        starts += [_c_double(s) for s in var.start]
        offset += var.size
    n_in, n_par, n_out, n_state = model.sizes
    ident = code_prefix(model, version)
    functions = [f"#define grapple_{part} {ident}_{part}\n#define grapple_{part}_work {ident}_{part}_work"
                 for part in ("step", "init")[:len(model.functions)]]
    categories = [name for name, _ in model.log_categories]
    return "\n".join([
        "/* generated by build.py from controller/variables.py: do not edit */",
        "#ifndef GRAPPLE_MODEL_H", "#define GRAPPLE_MODEL_H", '#include "fmu_instance.h"',
        f"#define GRAPPLE_N_VARS {len(model.table)}", f"#define GRAPPLE_N_VALUES {offset}",
        "#define GRAPPLE_INPUT_OFFSET 0", f"#define GRAPPLE_N_INPUT_VALUES {n_in}",
        f"#define GRAPPLE_PARAMETER_OFFSET {n_in}", f"#define GRAPPLE_OUTPUT_OFFSET {n_in + n_par}",
        f"#define GRAPPLE_N_OUTPUT_VALUES {n_out}", f"#define GRAPPLE_N_STATE {n_state}",
        f'#define GRAPPLE_INSTANTIATION_TOKEN "{token}"',
        *functions, f'#include "{ident}_step.h"', *model.defines,
        "#define GRAPPLE_LOG_CATEGORIES {" + ", ".join(f'"{c}"' for c in categories) + "}",
        f'#define GRAPPLE_LOG_CATEGORY_LIST "{", ".join(categories)}"',
        "static const VarInfo GRAPPLE_VARS[GRAPPLE_N_VARS] = {", *rows, "};",
        f"#define GRAPPLE_N_RANGES {len(ranges)}",
        "static const ParameterRange GRAPPLE_RANGES[GRAPPLE_N_RANGES] = {", *ranges, "};",
        f"static const int GRAPPLE_SCALAR_VAR[GRAPPLE_N_VALUES] = {{{', '.join(scalar_var)}}};",
        f"static const double GRAPPLE_START[GRAPPLE_N_VALUES] = {{{', '.join(starts)}}};",
        f"static const double GRAPPLE_STATE_START[GRAPPLE_N_STATE] = {{{', '.join(map(_c_double, model.state_start))}}};",
        "#endif", ""])


UNITY_SOURCE = "fmu.c"  # the FMU's one translation unit: what a builder compiles


def _renamed(function: casadi.Function, name: str) -> casadi.Function:
    """The same function under another name: code generation prefixes every symbol with it (the
    original becomes a static helper)."""
    args = [casadi.SX.sym(n, function.sparsity_in(i)) for i, n in enumerate(function.name_in())]
    return casadi.Function(name, args, function.call(args), function.name_in(), function.name_out())


BUS_SOURCES = ("ls_bus_can.c", "ls_bus_can.h", "can_signals.h", "sha256.c", "sha256.h", "can_terminal.c", "can_terminal.h")


def unity_source(step_name: str, version: int, bus: str | None = None) -> str:
    terminal = ['#include "ls_bus_can.c"', '#include "sha256.c"', '#include "can_terminal.c"'] if bus else []
    return "\n".join([
        "/* generated by build.py: this FMU's one translation unit. Every source is included here, so every",
        " * internal function is static (GRAPPLE_INTERNAL) and the CasADi code carries the model identifier and",
        " * the FMI version: several source FMUs link into one program (each with FMIx_FUNCTION_PREFIX defined",
        " * as its model identifier and an underscore), and a library built from this file exports only the",
        " * FMI functions. Compile this file alone (see buildDescription.xml). */",
        "#define GRAPPLE_INTERNAL static", f'#include "{step_name}.c"', '#include "fmu_instance.c"', *terminal,
        f'#include "{WRAPPERS[version]}"', ""])


def generate_sources(model: FmuModel, token: str, version: int, out: Path) -> list[Path]:
    """Write the CasADi functions (one C file), the model header, one FMI version's wrapper and the
    unity file that includes them into `out`."""
    for function in model.functions:  # generated C writes only structural nonzeros: a sparse output would
        for i in range(function.n_out()):  # shift every value after it in the instance's arrays
            if not function.sparsity_out(i).is_dense():
                raise BuildError(f"{function.name()}: output {function.name_out(i)} is sparse; densify it")
    out.mkdir(parents=True, exist_ok=True)
    prefix = code_prefix(model, version)
    step_name = f"{prefix}_step"  # the file's name prefixes CasADi's helpers, as the functions' names their API
    generator = casadi.CodeGenerator(f"{step_name}.c", {"with_header": True, "with_export": False})
    for function, part in zip(model.functions, ("step", "init"), strict=False):
        generator.add(_renamed(function, f"{prefix}_{part}"))
    generator.generate(f"{out}/")
    (out / "grapple_model.h").write_text(model_header(model, token, version))
    for name in ("fmu_instance.c", "fmu_instance.h", WRAPPERS[version], *(BUS_SOURCES if model.bus else ())):
        shutil.copy(FMU_SRC / name, out / name)
    (out / UNITY_SOURCE).write_text(unity_source(step_name, version, model.bus))
    return sorted(out.iterdir())


def compile_shared_library(sources: Path, version: int, target: Path, extra_flags: list[str] | None = None) -> None:
    """gcc the FMU's one translation unit into a shared library."""
    target.parent.mkdir(parents=True, exist_ok=True)
    cmd = ["gcc", *CFLAGS, *(extra_flags or []), "-shared", f"-I{FMI_HEADERS}", f"-I{sources}",
           "-o", str(target), str(sources / UNITY_SOURCE), "-lm"]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        raise BuildError(f"compiling {target.name} failed:\n{result.stderr}")


# ---------------------------------------------------------------- modelDescription.xml


def _log_categories(model: FmuModel) -> str:
    rows = [f'    <Category name="{name}" description={quoteattr(text)}/>' for name, text in model.log_categories]
    return "\n".join(["  <LogCategories>", *rows, "  </LogCategories>"])

def _unit_definitions(table: list[Variable]) -> str:
    units = sorted({v.unit for v in table if v.unit})
    lines = ["  <UnitDefinitions>"]
    for unit in units:
        exps = " ".join(f'{k}="{e}"' for k, e in UNIT_BASES[unit].items())
        lines.append(f'    <Unit name="{unit}"><BaseUnit {exps}/></Unit>')
    return "\n".join(lines + ["  </UnitDefinitions>"])


def _enumerations(table: list[Variable]) -> list[type]:
    return list(dict.fromkeys(v.enumeration for v in table if v.enumeration is not None))


def _type_definitions(table: list[Variable], version: int) -> str:
    """The enumeration types (phase, fault, abort reason, mode, limiter), their items described; none
    for a model without enumerations (the schemas refuse an empty TypeDefinitions)."""
    if not _enumerations(table):
        return "  <!-- no type definitions -->"
    lines = ["  <TypeDefinitions>"]
    for enum in _enumerations(table):
        items = [f'      <Item name="{m.name}" value="{int(m)}"/>' for m in enum]
        if version == 2:
            lines += [f'    <SimpleType name="{enum.__name__}">', "     <Enumeration>", *items, "     </Enumeration>",
                      "    </SimpleType>"]
        else:
            lines += [f'    <EnumerationType name="{enum.__name__}">', *items, "    </EnumerationType>"]
    return "\n".join(lines + ["  </TypeDefinitions>"])


# the FMI type element of each variable kind, per version (enumerations: Enumeration with their declaredType)
FMI_TYPES = {2: {"real": "Real", "integer": "Integer", "boolean": "Boolean"},
             3: {"real": "Float64", "integer": "Int32", "boolean": "Boolean"}}


def _type_element(var: Variable, version: int) -> tuple[str, str]:
    """(element name, declaredType attribute or '') of a variable in modelDescription.xml."""
    if var.enumeration is not None:
        return "Enumeration", f' declaredType="{var.enumeration.__name__}"'
    return FMI_TYPES[version][var.kind], ""


def _variability(var: Variable) -> str:
    if var.causality in ("parameter", "structuralParameter"):
        return "fixed"
    return "continuous" if var.kind == "real" and var.causality == "input" else "discrete"


def _range(var: Variable) -> str:
    """min and max attributes, where the variable has a range."""
    if var.minimum is None or var.kind == "boolean":
        return ""
    return f' min="{_start_text(var, var.minimum)}" max="{_start_text(var, var.maximum)}"'


def _start_text(var: Variable, value: float) -> str:
    if var.kind == "boolean":
        return "true" if value else "false"
    if var.kind == "integer":
        return str(int(value))
    return repr(float(value))


def _initial_and_unit(var: Variable) -> tuple[str, str]:
    """A variable's initial and unit attributes, the same in both FMI versions' model descriptions."""
    initial = ' initial="exact"' if var.causality != "input" else ""
    unit = f' unit="{var.unit}"' if var.unit and var.kind == "real" else ""
    return initial, unit


def model_description_fmi2(model: FmuModel, token: str, source_files: list[str]) -> str:
    lines, outputs, vr, index = [], [], 0, 1
    for var in model.table:
        for k, start in enumerate(var.start):
            name = f"{var.name}[{k + 1}]" if var.size > 1 else var.name
            initial, unit = _initial_and_unit(var)
            element, declared = _type_element(var, 2)
            lines.append(f'    <ScalarVariable name="{name}" valueReference="{vr}" causality="{var.causality}" '
                         f'variability="{_variability(var)}"{initial} description={quoteattr(var.description)}>'
                         f'<{element}{declared} start="{_start_text(var, start)}"{_range(var)}{unit}/></ScalarVariable>')
            if var.causality == "output":  # changed only by doStep: no output depends on a known directly
                outputs.append(f'      <Unknown index="{index}" dependencies=""/>')
            vr, index = vr + 1, index + 1
    files = "".join(f'<File name="{f}"/>' for f in source_files)
    return "\n".join([
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<fmiModelDescription fmiVersion="2.0" modelName="{model.identifier}" guid="{token}" '
        f'description={quoteattr(model.description)} generationTool="Grapple build.py" '
        'variableNamingConvention="structured" numberOfEventIndicators="0">',
        f'  <CoSimulation modelIdentifier="{model.identifier}" canHandleVariableCommunicationStepSize="true" '
        # the instance memory comes from calloc, not the host's callbacks: say so
        f'canNotUseMemoryManagementFunctions="true"><SourceFiles>{files}</SourceFiles></CoSimulation>',
        _unit_definitions(model.table),
        _type_definitions(model.table, 2),
        _log_categories(model),
        '  <DefaultExperiment startTime="0" stopTime="60" stepSize="0.01"/>',
        "  <ModelVariables>", *lines, "  </ModelVariables>",
        "  <ModelStructure>", "    <Outputs>", *outputs, "    </Outputs>", "  </ModelStructure>",
        "</fmiModelDescription>", ""])


def model_description_fmi3(model: FmuModel, token: str) -> str:
    lines = ['    <Float64 name="time" valueReference="0" causality="independent" variability="continuous" '
             'description="Simulation time" unit="s"/>']
    outputs = []
    for k, var in enumerate(model.table, start=1):
        start = " ".join(_start_text(var, s) for s in var.start)
        initial, unit = _initial_and_unit(var)
        dim = f'<Dimension start="{var.size}"/>' if var.size > 1 else ""
        tag, declared = _type_element(var, 3)
        lines.append(f'    <{tag} name="{var.name}" valueReference="{k}"{declared} causality="{var.causality}" '
                     f'variability="{_variability(var)}"{initial} description={quoteattr(var.description)} '
                     f'start="{start}"{_range(var)}{unit}>{dim}</{tag}>')
        if var.causality == "output":  # as in FMI 2: outputs change only at doStep (tests/test_fmu.py keeps it true)
            outputs.append(f'    <Output valueReference="{k}" dependencies=""/>')
    if model.bus:  # the terminal's clocks and binaries follow the table
        lines += can_bus.model_variables(len(model.table) + 1)
        outputs += can_bus.model_structure(len(model.table) + 1)
    return "\n".join([
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<fmiModelDescription fmiVersion="3.0" modelName="{model.identifier}" instantiationToken="{token}" '
        f'description={quoteattr(model.description)} generationTool="Grapple build.py" '
        'variableNamingConvention="structured">',
        f'  <CoSimulation modelIdentifier="{model.identifier}" canHandleVariableCommunicationStepSize="true" '
        f'hasEventMode="{str(model.bus is not None).lower()}" providesIntermediateUpdate="false" '
        'canReturnEarlyAfterIntermediateUpdate="false"/>',
        _unit_definitions(model.table),
        _type_definitions(model.table, 3),
        _log_categories(model),
        '  <DefaultExperiment startTime="0" stopTime="60" stepSize="0.01"/>',
        "  <ModelVariables>", *lines, "  </ModelVariables>",
        "  <ModelStructure>", *outputs, "  </ModelStructure>",
        "</fmiModelDescription>", ""])


def _html_table(header: tuple[str, ...], rows: list[tuple]) -> list[str]:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = ["<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows]
    return ["<table>", f"<tr>{head}</tr>", *body, "</table>"]


PLANNER_DRIVING = (
    "<p>Every communication step: set <code>q</code>, <code>qd</code>, <code>base_quat</code> and "
    "<code>base_omega</code> (encoders and gyro); when the hand-eye camera has a new sample, set its "
    "marker pose (and twist with <code>twist_valid</code>), <code>vision_valid</code> and a new value of "
    "<code>vision_seq</code>: the planner takes a sample as new only when <code>vision_seq</code> changes; "
    "the global camera likewise with <code>global_seq</code>. <code>grasp_confirmed</code> is the "
    "gripper's own signal. Then doStep, and read <code>qd_cmd</code> (the joint rates to command), "
    "<code>close_gripper</code>, <code>phase</code> and <code>fault</code>. Parameters are set before "
    "initialization; a value outside its range is refused there with the parameter named.</p>")
PLANT_DRIVING = (
    "<p>Every communication step: set <code>qd_cmd</code> and <code>close_gripper</code> (the planner FMU's "
    "outputs of the same names), doStep, and read the readings: <code>q</code>, <code>qd</code>, "
    "<code>base_quat</code>, <code>base_omega</code>, the hand-eye sample (<code>marker_*</code>, "
    "<code>vision_valid</code>, <code>twist_valid</code>, <code>vision_seq</code>), the global camera's "
    "(<code>global_*</code>) and <code>grasp_confirmed</code>: the planner FMU's inputs of the same names, "
    "so the two connect name to name. The truth outputs (<code>q_true</code>, the pose and twist of base, "
    "EE, camera, interface and target, <code>captured</code>, the camera counters) are for records. The "
    "initial poses, the sensor models, one window per sensor fault and the <code>seed</code> of the noise "
    "are parameters; the same seed gives the same run. Joint rates beyond the URDF's limits are "
    "saturated, as a servo would; a non-finite input is refused with an error.</p>")


def documentation_html(model: FmuModel, version: int) -> str:
    """documentation/index.html inside the FMU: what it does, how to drive it, every variable (from the
    variable table, with unit, start and range), the codes, and the licence of the generated code."""
    def access(var: Variable) -> str:
        if var.enumeration is not None:
            return f"{'Integer' if version == 2 else 'Int64'} ({var.enumeration.__name__})"
        return FMI_TYPES[version][var.kind]

    def fmt(values) -> str:
        return " ".join(f"{v:g}" for v in values)

    lines = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             f"<title>{model.identifier} (FMI {version}.0)</title>",
             "<style>body{font-family:sans-serif;max-width:70em}td,th{border:1px solid #ccc;padding:2px 6px;"
             "vertical-align:top}table{border-collapse:collapse}</style></head><body>",
             f"<h1>{model.identifier}: FMI {version}.0 co-simulation</h1>",
             f"<p>{html.escape(model.description)}.</p>",
             "<h2>Driving it</h2>", model.driving,
             "<pre>from fmpy import simulate_fmu  # or any FMI master: inputs every step, outputs after each",
             f"result = simulate_fmu('{model.identifier}_fmi{version}.fmu', step_size=0.01, stop_time=10)</pre>"]
    for causality, title in (("input", "Inputs"), ("output", "Outputs"), ("parameter", "Parameters")):
        rows = [(v.name, v.size, access(v), v.unit or "-", fmt(v.start),
                 "-" if v.minimum is None else f"{v.minimum:g} .. {v.maximum:g}", v.description)
                for v in model.table if v.causality == causality]
        lines += [f"<h2>{title}</h2>", *_html_table(("name", "size", "type", "unit", "start", "range", "description"), rows)]
    lines.append("<h2>Codes</h2>")
    for enum in _enumerations(model.table):
        lines += [f"<h3>{enum.__name__}</h3>", *_html_table(("value", "name"), [(int(m), m.name) for m in enum])]
    lines += ["<h2>Licence of the code</h2>",
              f"<p><code>sources/{code_prefix(model, version)}_step.c</code> was generated by CasADi from Grapple's "
              f"{model.kind} model; its header states: content generated by the CasADi runtime is not copyrighted, "
              "template code copied from CasADi is permissively licensed (MIT-0), and the rest belongs to the "
              "user. The FMI wrapper and instance sources are Grapple's. The FMI headers are not shipped: "
              "builders use their own (see <code>sources/buildDescription.xml</code>).</p>",
              "</body></html>", ""]
    return "\n".join(lines)


def build_description(identifier: str) -> str:
    """sources/buildDescription.xml (FMI 3.0's, also allowed in FMI 2.0.4 FMUs): C99, the one
    translation unit, libm."""
    files = f'      <SourceFile name="{escape(UNITY_SOURCE)}"/>'
    return "\n".join([
        '<?xml version="1.0" encoding="UTF-8"?>', '<fmiBuildDescription fmiVersion="3.0">',
        f'  <BuildConfiguration modelIdentifier="{identifier}">',
        '    <SourceFileSet language="C99">', files, "    </SourceFileSet>",
        '    <Library name="m"/>', "  </BuildConfiguration>", "</fmiBuildDescription>", ""])


# ---------------------------------------------------------------- one FMU
def input_digest(spec: RobotSpec, version: int, kind: str = "planner", bus: str | None = None) -> str:
    """Hash of everything an FMU is made from (locations.inputs_digest): skip the build when it is
    unchanged. A robots-table robot is known by its reference and table, a --urdf one by its options."""
    key, table = (spec.ref, table_file(spec.ref)) if spec.ref else (repr(spec), None)
    return inputs_digest(key, spec.urdf, version, kind, table, bus)


def load_spec_robot(spec: RobotSpec) -> RobotModel:
    return load_robot(spec.urdf, spec.ee_frame, spec.camera_frame, spec.base_joint, name=spec.name)


def build_fmu(spec: RobotSpec, version: int, dist: Path, force: bool = False, step: StepFunction | None = None,
              log=print, kind: str = "planner", bus: str | None = None) -> Path:
    """Build one FMU (the planner's, or with kind="plant" the kinematic plant's) into dist/ (skipped
    when up to date) and return its path; with `bus`, its network FMU (FMI 3 only)."""
    if bus is not None and (bus not in can_bus.BUSES or version != 3):
        raise BuildError(f"--bus {bus}: network FMUs are FMI 3.0 FMUs with a {' or '.join(can_bus.BUSES)} bus terminal")
    target = fmu_path(dist, spec.name, version, kind, bus)
    stamp = stamp_path(dist, target)
    digest = input_digest(spec, version, kind, bus)
    if not force and step is None and target.exists() and stamp.exists() and stamp.read_text() == digest:
        log(f"{target.name}: up to date")
        return target
    if kind == "plant":
        model = plant_model(spec)
    else:
        model = planner_model(spec.name, step or build_step_function(load_spec_robot(spec), spec.defaults))
    if bus is not None:
        try:
            model = with_bus(model, bus)
        except can_bus.BusBuildError as exc:
            raise BuildError(str(exc)) from None
    token = "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, f"grapple:{model.identifier}:{digest}")) + "}"
    with tempfile.TemporaryDirectory(prefix="grapple-build-") as tmp:
        tmp = Path(tmp)
        sources = tmp / "fmu" / "sources"
        generate_sources(model, token, version, sources)
        binary = tmp / "fmu" / "binaries" / PLATFORM_DIRS[version] / f"{model.identifier}.so"
        compile_shared_library(sources, version, binary)
        if version == 2:
            md = model_description_fmi2(model, token, [UNITY_SOURCE])
        else:
            md = model_description_fmi3(model, token)
        (sources / "buildDescription.xml").write_text(build_description(model.identifier))
        (tmp / "fmu" / "documentation").mkdir()
        (tmp / "fmu" / "documentation" / "index.html").write_text(documentation_html(model, version))
        (tmp / "fmu" / "modelDescription.xml").write_text(md)
        if model.bus:
            for name, text in ((can_bus.TERMINALS_PATH, can_bus.terminals_and_icons()),
                               (can_bus.MANIFEST_PATH, can_bus.ls_manifest())):
                (tmp / "fmu" / name).parent.mkdir(parents=True, exist_ok=True)
                (tmp / "fmu" / name).write_text(text)
        staged = tmp / target.name
        with zipfile.ZipFile(staged, "w", zipfile.ZIP_DEFLATED) as zf:
            for path in sorted((tmp / "fmu").rglob("*")):
                if path.is_file():
                    zf.write(path, path.relative_to(tmp / "fmu").as_posix())
        problems = fmpy.validation.validate_fmu(str(staged))
        if problems:
            raise BuildError(f"{target.name} fails validation:\n  " + "\n  ".join(problems))
        dist.mkdir(parents=True, exist_ok=True)
        stamp.parent.mkdir(exist_ok=True)
        shutil.move(str(staged), target)  # same file system in the usual case: an atomic rename
        stamp.write_text(digest)
    log(f"{target.name}: built ({model.functions[0].n_instructions()} step instructions)")
    return target


def _build_job(job: tuple) -> Path:
    spec, version, dist, force, kind, bus = job
    return build_fmu(spec, version, dist, force, kind=kind, bus=bus)


def build_all(jobs: list[tuple]) -> list[Path]:
    """Build FMUs side by side, one process per core (gcc dominates); paths in the jobs' order."""
    if len(jobs) <= 1:
        return [_build_job(job) for job in jobs]
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=min(len(jobs), os.cpu_count() or 1)) as pool:
        return list(pool.map(_build_job, jobs))


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (value > 0 and value < 1e6):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _positive_list(text: str) -> list[float]:
    return [_positive(part) for part in text.split(",")]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    # `grapple build` runs this module and says so in its environment, so that --help names the command typed
    parser = argparse.ArgumentParser(prog=os.environ.get("GRAPPLE_BUILD_COMMAND", "build.py"),
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="all", help="a shipped robot (plants/models/robots.toml), 'all' of them, or "
                        "a robot of your own robots table: FILE.toml or FILE.toml#NAME (docs/custom_robot.md)")
    parser.add_argument("--fmi", default="all", choices=["2", "3", "all"], help="FMI version")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default: dist/ in a checkout, else the user's cache; GRAPPLE_FMU_DIR)")
    parser.add_argument("--force", action="store_true", help="rebuild even when up to date")
    parser.add_argument("--kind", default="all", choices=[*KINDS, "all"],
                        help="the planner FMU, the kinematic plant FMU, or both (default; --urdf: the planner)")
    parser.add_argument("--bus", choices=can_bus.BUSES, default=None,
                        help="network FMUs with the rig's CAN bus terminal (FMI-LS-BUS, FMI 3; docs/fmi_ls_bus.md) "
                        "instead of the double interface")
    parser.add_argument("--urdf", type=Path, help="build for your own robot from this URDF")
    parser.add_argument("--ee-frame", default="ee", help="end-effector frame in --urdf")
    parser.add_argument("--camera-frame", default="hand_eye_camera", help="hand-eye camera frame in --urdf")
    parser.add_argument("--base-joint", default="free-flyer",
                        help="base joint when the URDF has no 'world' link: free-flyer or planar")
    parser.add_argument("--name", help="robot name for --urdf (default: the file's stem)")
    geometry = parser.add_argument_group("planner geometry for --urdf (docs/custom_robot.md; the shipped robots take "
                                         "theirs from robots.toml)")
    geometry.add_argument("--tracking-offset", type=_positive, default=0.3, metavar="M",
                          help="tracking point: this far in front of the capture interface, along its x axis (0.3)")
    geometry.add_argument("--capture-offset", type=_positive, default=0.05, metavar="M",
                          help="capture point: the EE origin this far in front of the interface (0.05)")
    geometry.add_argument("--target-com-offset", type=_positive, default=0.5, metavar="M",
                          help="the target's centre of mass this far behind the interface, along -x (0.5)")
    geometry.add_argument("--corridor", type=_positive, default=0.02, metavar="M",
                          help="largest offset from the entry line that still clears the handle (0.02)")
    geometry.add_argument("--capture-radius", type=_positive, default=0.015, metavar="M",
                          help="radius of the capture zone about the capture point (0.015)")
    geometry.add_argument("--qdd-max", type=_positive_list, default=[1.0], metavar="A[,A...]",
                          help="joint acceleration limits, rad/s2: one for all joints or one per joint (1.0)")
    parser.add_argument("--cross-check", type=Path, metavar="OUT",
                        help="then write the fmi-cross-check package of the shipped robots' FMUs to OUT")
    return parser.parse_args(argv)


def selected_specs(args: argparse.Namespace) -> list[RobotSpec]:
    if args.urdf is not None:
        if not args.urdf.exists():
            raise BuildError(f"--urdf {args.urdf}: no such file")
        name = args.name or args.urdf.stem
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
            source = "--name" if args.name else f"the URDF's file name ({args.urdf.name}; or give --name)"
            raise BuildError(f"{source}: {name!r} is not a C identifier (letters, digits and underscores, "
                             "not starting with a digit): it names the FMU's C symbols")
        robot = load_robot(args.urdf, args.ee_frame, args.camera_frame, args.base_joint, name=name)
        qdd = args.qdd_max if len(args.qdd_max) > 1 else args.qdd_max * robot.n
        if len(qdd) != robot.n:
            raise BuildError(f"--qdd-max: the URDF's arm has {robot.n} joints, got {len(qdd)} values")
        defaults = PlannerDefaults((args.tracking_offset, 0.0, 0.0), (args.capture_offset, 0.0, 0.0),
                                   (-args.target_com_offset, 0.0, 0.0), args.corridor, args.capture_radius, tuple(qdd))
        return [RobotSpec(name, args.urdf.resolve(), args.ee_frame, args.camera_frame, args.base_joint, defaults)]
    if args.robot == "all":
        return list(shipped_specs().values())
    try:
        return [robot_spec(resolve_robot(args.robot))]
    except RobotTableError as exc:
        raise BuildError(f"--robot {args.robot}: {exc}") from None


def main(argv: list[str] | None = None, package_cross_check: Callable[[Path, Path], int] | None = None) -> int:
    """The build command; `package_cross_check(out, dist)` writes the cross-check package for
    --cross-check (the master's business: build.py and `grapple build` hand it in, imports point down)."""
    args = parse_args(argv)
    args.out = args.out or fmu_folder()
    versions = [2, 3] if args.fmi == "all" else [int(args.fmi)]
    if args.bus:
        if args.fmi == "2":
            print(f"build.py: error: --bus {args.bus}: network FMUs are FMI 3.0 FMUs (drop --fmi 2)", file=sys.stderr)
            return 2
        versions = [3]
    kinds = KINDS if args.kind == "all" else (args.kind,)
    try:
        if args.urdf and args.kind == "plant":
            raise BuildError("--kind plant: plant FMUs are built for the robots of a robots table (their target, "
                             "gripper and camera live there; --robot FILE.toml), not for --urdf")
        if args.urdf:
            kinds = ("planner",)
        jobs = [(spec, v, args.out, args.force, kind, args.bus) for spec in selected_specs(args) for kind in kinds
                for v in versions]
        built = build_all(jobs)
    except (BuildError, RobotModelError) as exc:
        print(f"build.py: error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(built)} FMU(s) in {args.out}")
    if args.cross_check:
        if args.urdf or args.robot != "all" or args.fmi != "all":
            print("build.py: error: --cross-check covers every shipped robot and both FMI versions: "
                  "drop --urdf, --robot and --fmi", file=sys.stderr)
            return 2
        if package_cross_check is None:
            print("build.py: error: --cross-check runs a capture per robot: use python build.py or grapple build",
                  file=sys.stderr)
            return 2
        return package_cross_check(args.cross_check, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
