"""The FMUs' sources/ as a tool uses them: both robots' FMI 3 sources linked into one program with
FMI3_FUNCTION_PREFIX, each instance stepping as its packaged binary does; a library rebuilt from
sources/ exports only FMI functions; buildDescription.xml in both FMI versions names what to build."""

from __future__ import annotations

import subprocess
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description

from fmu_build import builder as build
from grapple.fmi.fmu import PlannerFmu

STEPS, H = 120, 0.01
MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include "fmi3FunctionTypes.h"

#define DECLARE(P) \
    fmi3InstantiateCoSimulationTYPE P##fmi3InstantiateCoSimulation; \
    fmi3EnterInitializationModeTYPE P##fmi3EnterInitializationMode; \
    fmi3ExitInitializationModeTYPE P##fmi3ExitInitializationMode; \
    fmi3DoStepTYPE P##fmi3DoStep; fmi3GetFloat64TYPE P##fmi3GetFloat64; fmi3SetFloat64TYPE P##fmi3SetFloat64; \
    fmi3SetBooleanTYPE P##fmi3SetBoolean; fmi3SetInt32TYPE P##fmi3SetInt32; fmi3FreeInstanceTYPE P##fmi3FreeInstance;
DECLARE(GrapplePlanner_rig_)
DECLARE(GrapplePlanner_space_)

/* argv: token, vr marker_pos_cam, vr vision_valid, vr vision_seq, vr qd_cmd, n joints; per robot */
#define RUN(P, A) do { \
    const char *token = argv[A]; \
    fmi3ValueReference pos = atoi(argv[A + 1]), valid = atoi(argv[A + 2]), seq = atoi(argv[A + 3]), qd = atoi(argv[A + 4]); \
    int n = atoi(argv[A + 5]), k, j; \
    fmi3Boolean yes = fmi3True, no = fmi3False, b1, b2, b3; \
    fmi3Float64 marker[3] = {0.02, -0.01, 0.45}, out[6], last; \
    fmi3Instance c = P##fmi3InstantiateCoSimulation(#P, token, NULL, no, no, no, no, NULL, 0, NULL, NULL, NULL); \
    if (!c || P##fmi3EnterInitializationMode(c, no, 0, 0, no, 0) || P##fmi3ExitInitializationMode(c)) return 2; \
    for (k = 0; k < STEPS; k++) { \
        fmi3Int32 s = 1 + k / 10; \
        if (P##fmi3SetFloat64(c, &pos, 1, marker, 3) || P##fmi3SetBoolean(c, &valid, 1, &yes, 1) || \
            P##fmi3SetInt32(c, &seq, 1, &s, 1)) return 3; \
        if (P##fmi3DoStep(c, k * H, H, yes, &b1, &b2, &b3, &last) > fmi3Warning) return 4; \
    } \
    if (P##fmi3GetFloat64(c, &qd, 1, out, n)) return 5; \
    printf(#P); for (j = 0; j < n; j++) printf(" %.17g", out[j]); printf("\n"); \
    P##fmi3FreeInstance(c); \
} while (0)

int main(int argc, char **argv) {
    if (argc < 13) return 1;
    RUN(GrapplePlanner_rig_, 1);
    RUN(GrapplePlanner_space_, 7);
    return 0;
}
"""


def _vrs(fmu: Path) -> list[str]:
    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    n = next(int(v.dimensions[0].start) for v in md.modelVariables if v.name == "q")
    return [md.instantiationToken, *(str(vr[k]) for k in ("marker_pos_cam", "vision_valid", "vision_seq", "qd_cmd")), str(n)]


def _reference(fmu: Path) -> np.ndarray:
    """The same sequence through the packaged binary, with fmpy."""
    with PlannerFmu(fmu) as planner:
        planner.initialize(0.0, {})
        for k in range(STEPS):
            planner.set({"marker_pos_cam": [0.02, -0.01, 0.45], "vision_valid": True, "vision_seq": 1 + k // 10})
            planner.fast_step(H)
        return planner.get(["qd_cmd"])["qd_cmd"]


def test_two_source_fmus_link_into_one_program(fmus, tmp_path):
    objects, args = [], []
    for robot in ("rig", "space"):
        work = tmp_path / robot
        with zipfile.ZipFile(fmus[(robot, 3)]) as zf:
            zf.extractall(work)
        obj = tmp_path / f"{robot}.o"
        subprocess.run(["gcc", "-std=c99", "-O1", "-c", f"-DFMI3_FUNCTION_PREFIX=GrapplePlanner_{robot}_",
                        f"-I{build.FMI_HEADERS}", f"-I{work / 'sources'}", "-o", str(obj),
                        str(work / "sources" / build.UNITY_SOURCE)], check=True, capture_output=True, text=True)
        objects.append(str(obj))
        args += _vrs(fmus[(robot, 3)])
    main = tmp_path / "main.c"
    main.write_text(f"#define STEPS {STEPS}\n#define H {H}\n" + MAIN)
    program = tmp_path / "two_planners"
    linked = subprocess.run(["gcc", "-std=c99", f"-I{build.FMI_HEADERS}", "-o", str(program), str(main), *objects, "-lm"],
                            capture_output=True, text=True)
    assert linked.returncode == 0, linked.stderr  # no duplicate symbols
    ran = subprocess.run([str(program), *args], capture_output=True, text=True, timeout=60)
    assert ran.returncode == 0, (ran.returncode, ran.stderr)
    lines = dict(line.split(" ", 1) for line in ran.stdout.splitlines())
    for robot in ("rig", "space"):
        got = np.array(lines[f"GrapplePlanner_{robot}_"].split(), dtype=float)
        expected = _reference(fmus[(robot, 3)])
        assert np.any(got != 0) and np.allclose(got, expected, rtol=0, atol=1e-12), (robot, got, expected)


@pytest.mark.parametrize("kind", ["planner", "plant"])
@pytest.mark.parametrize("version", [2, 3])
def test_a_library_rebuilt_from_sources_exports_only_fmi_functions(fmus, plant_fmus, tmp_path, version, kind):
    work = tmp_path / "fmu"
    with zipfile.ZipFile((fmus if kind == "planner" else plant_fmus)[("rig", version)]) as zf:
        zf.extractall(work)
    description = ET.parse(work / "sources" / "buildDescription.xml").getroot()
    sources = [f.get("name") for f in description.iter("SourceFile")]
    libraries = [lib.get("name") for lib in description.iter("Library")]
    assert sources == [build.UNITY_SOURCE] and libraries == ["m"]
    assert description.find("BuildConfiguration/SourceFileSet").get("language") == "C99"
    library = tmp_path / "rebuilt.so"
    subprocess.run(["gcc", "-std=c99", "-shared", "-fPIC", "-fvisibility=hidden", f"-I{build.FMI_HEADERS}",
                    f"-I{work / 'sources'}", "-o", str(library), *(str(work / "sources" / s) for s in sources),
                    *(f"-l{lib}" for lib in libraries)], check=True, capture_output=True, text=True)
    symbols = subprocess.run(["nm", "-D", "--defined-only", str(library)], capture_output=True, text=True,
                             check=True).stdout.split("\n")
    exported = {line.split()[-1] for line in symbols if line.strip()}
    assert exported and all(name.startswith(f"fmi{version}") for name in exported), sorted(exported)


def test_fmi2_declares_that_it_uses_no_host_memory_callbacks(fmus):
    with zipfile.ZipFile(fmus[("rig", 2)]) as zf:
        md = ET.fromstring(zf.read("modelDescription.xml"))
    assert md.find("CoSimulation").get("canNotUseMemoryManagementFunctions") == "true"


@pytest.mark.parametrize("version", [2, 3])
def test_log_categories_are_declared_and_honoured(fmus, version):
    path = fmus[("rig", version)]
    declared = [c.name for c in read_model_description(str(path)).logCategories]
    assert declared == [name for name, _ in build.LOG_CATEGORIES]
    messages = []
    with PlannerFmu(path, logger=lambda status, category, message: messages.append((category, message))) as fmu:
        assert fmu.set_debug_logging(True, ["noSuchCategory"]) == 3  # error, said once even with logging off
        assert len(messages) == 1 and "unknown log category 'noSuchCategory'" in messages[0][1]
        fmu.initialize(0.0, {})
        fmu.set({"vision_valid": True, "vision_seq": 1, "marker_pos_cam": [0.0, 0.0, 0.4]})
        fmu.fast_step(0.01)  # SEARCH -> APPROACH, with every category off: nothing said
        assert len(messages) == 1
        assert fmu.set_debug_logging(True, ["grapplePhase", "grappleSafeStop"]) == 0
        fmu.set({"stop_request": True})
        fmu.fast_step(0.01)  # -> SAFE_STOP
        said = {category for category, _ in messages[1:]}
        assert said == {"grapplePhase", "grappleSafeStop"}, messages
        assert fmu.set_debug_logging(False) == 0
        count = len(messages)
        fmu.set({"stop_request": False})
        fmu.fast_step(0.01)
        assert len(messages) == count


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize(("name", "value"), [("capture_margin", -0.5), ("max_attempts", 0), ("corridor_L", float("nan")),
                                             ("vision_period", 0.0), ("qd_max", [0.5, -1.0, 0.5]),
                                             ("singularity_min", float("inf"))])
def test_parameters_out_of_range_are_refused_at_initialization(fmus, version, name, value):
    from fmpy.fmi1 import FMICallException

    messages = []
    with PlannerFmu(fmus[("rig", version)], logger=lambda s, c, m: messages.append((c, m)), logging_on=True) as fmu:
        with pytest.raises(FMICallException):  # the FMU's error status, from ExitInitializationMode
            fmu.initialize(0.0, {name: value})
        errors = [m for c, m in messages if c == "logStatusError"]
        assert len(errors) == 1 and f"parameter {name}" in errors[0], messages


def test_every_parameter_default_is_inside_its_declared_range(fmus):
    for path in fmus.values():
        for var in read_model_description(str(path)).modelVariables:
            if var.min is not None and var.causality == "parameter":
                starts = [float(s) for s in str(var.start).split()]
                assert all(float(var.min) <= s <= float(var.max) for s in starts), var.name


def _error_calls(fmu, version):
    """(what, call) pairs: each call is refused and must log exactly one error naming the function."""
    s, var = fmu.slave, fmu.variables
    q, phase, out = var["q"].vrs, var["phase"].vrs, var["qd_cmd"].vrs
    if version == 2:
        return [
            ("fmi2DoStep", "not allowed in instantiated", lambda: s.doStep(0.0, 0.02)),
            ("fmi2GetReal", "unknown value reference 99999", lambda: s.getReal([99999])),
            ("fmi2SetReal", "cannot be set", lambda: s.setReal([out[0]], [1.0])),
            ("fmi2GetInteger", "is real, not integer", lambda: s.getInteger([q[0]])),
            ("fmi2SetString", "no string variables", lambda: s.setString([0], ["x"])),
            ("fmi2GetFMUstate", "not supported", lambda: s.getFMUState()),
        ]
    return [
        ("fmi3DoStep", "not allowed in instantiated", lambda: s.doStep(0.0, 0.02)),
        ("fmi3GetFloat64", "nValues is 0", lambda: s.getFloat64([0], nValues=0)),
        ("fmi3GetFloat64", "nValues is 4, but the 1 value reference(s) hold 3", lambda: s.getFloat64(list(q), nValues=4)),
        ("fmi3SetFloat64", "nValues is 2, but the 1 value reference(s) hold 3", lambda: s.setFloat64(list(q), [0.0, 0.0])),
        ("fmi3SetFloat64", "time (value reference 0) cannot be set", lambda: s.setFloat64([0], [1.0])),
        ("fmi3GetFloat64", "unknown value reference 99999", lambda: s.getFloat64([99999], nValues=1)),
        ("fmi3SetFloat64", "cannot be set", lambda: s.setFloat64(list(out), [0.0] * var["qd_cmd"].size)),
        ("fmi3GetInt32", "is enumeration, not integer", lambda: s.getInt32(list(phase), nValues=1)),
        ("fmi3GetString", "not supported", lambda: s.getString([1], nValues=1)),
    ]


@pytest.mark.parametrize("version", [2, 3])
def test_every_refused_call_logs_one_error_naming_the_function_and_the_problem(fmus, version):
    from fmpy.fmi1 import FMICallException

    messages = []
    with PlannerFmu(fmus[("rig", version)], logger=lambda s, c, m: messages.append((c, m)), logging_on=True) as fmu:
        for function, problem, call in _error_calls(fmu, version):
            messages.clear()
            with pytest.raises(FMICallException):
                call()
            errors = [m for c, m in messages if c == "logStatusError"]
            assert len(errors) == 1 and errors[0].startswith(function) and problem in errors[0], (function, messages)
        fmu.initialize(0.0)
        for h, problem in ((-0.02, "step size -0.02 must be positive"), (0.02, "but the FMU is at t = 0")):
            messages.clear()
            t = 1.0 if problem.startswith("but") else 0.0
            with pytest.raises(FMICallException):
                fmu.slave.doStep(t, h)
            errors = [m for c, m in messages if c == "logStatusError"]
            assert len(errors) == 1 and errors[0].startswith(f"fmi{version}DoStep") and problem in errors[0], messages
