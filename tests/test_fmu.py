"""The built FMUs through real FMI tools: fmpy (both versions) and libcosim (FMI 2.0)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from controller.variables import by_causality, start_vector
from fmu_build import builder as build
from grapple.fmi.fmu import PlannerFmu
from tests.fmu_sequence import H, input_sequence, run_fmu

CASES = [(r, v) for r in ("rig", "space") for v in (2, 3)]
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("robot", "version"), CASES)
def test_validates(fmus, robot, version):
    assert validate_fmu(str(fmus[robot, version])) == []


@pytest.mark.parametrize(("robot", "version"), CASES)
def test_outputs_equal_casadi_step(fmus, steps, robot, version):
    with PlannerFmu(fmus[robot, version]) as fmu:
        seq = input_sequence(fmu.n_joints)
        got = run_fmu(fmu, seq, parameters={"mode": 1})
    step = steps[robot]
    ref = _reference(step, seq, {step.params.slices["mode"].start: 1.0})
    assert {int(y["phase"][0]) for y in got} == {1, 6}  # APPROACH, then SAFE_STOP when the camera stops
    for g, r in zip(got, ref, strict=True):
        for name in r:
            assert np.allclose(g[name], r[name], rtol=0, atol=1e-9), name


def _reference(step, sequence, overrides):
    """The CasADi step function evaluated in Python on the same inputs."""
    params = start_vector(by_causality(step.table, "parameter"))
    for index, value in overrides.items():
        params[index] = value
    x, out, t = step.x0.copy(), [], 0.0
    names = [n for n, _ in step.inputs.fields]
    for inputs in sequence:
        u = np.concatenate([np.atleast_1d(np.asarray(inputs[n], dtype=float)) for n in names])
        x_next, y = step.function(x, u, params, t, H)
        x, t = np.array(x_next).ravel(), t + H
        y = np.array(y).ravel()
        out.append({n: y[s] for n, s in step.outputs.slices.items()})
    return out


@pytest.mark.parametrize(("robot", "version"), CASES)
def test_two_instances_are_independent_and_reset_works(fmus, robot, version):
    a, b = PlannerFmu(fmus[robot, version], "a"), PlannerFmu(fmus[robot, version], "b")
    try:
        seq_a, seq_b = input_sequence(a.n_joints, 150, seed=1), input_sequence(a.n_joints, 150, seed=2)
        a.initialize()
        b.initialize()
        out_a, out_b = [], []
        for ia, ib in zip(seq_a, seq_b, strict=True):  # interleaved
            a.set(ia)
            b.set(ib)
            a.step(H)
            b.step(H)
            out_a.append(a.get())
            out_b.append(b.get())
        alone = PlannerFmu(fmus[robot, version], "alone")
        solo = run_fmu(alone, seq_a)
        alone.reset()
        after_reset = run_fmu(alone, seq_a)
        alone.close()
        for x, y, z in zip(out_a, solo, after_reset, strict=True):
            assert np.array_equal(x["qd_cmd"], y["qd_cmd"])
            assert np.array_equal(y["qd_cmd"], z["qd_cmd"])
        assert not all(np.array_equal(x["qd_cmd"], y["qd_cmd"]) for x, y in zip(out_a, out_b, strict=True))
    finally:
        a.close()
        b.close()


REAL_INPUTS = ["q", "qd", "base_quat", "base_omega", "marker_pos_cam", "marker_quat_cam", "marker_vel_cam",
               "marker_omega_cam", "global_pos_base", "global_quat_base"]


@pytest.mark.parametrize(("robot", "version"), CASES)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input_gives_safe_stop_and_decays_within_limits(fmus, robot, version, bad):
    for name in REAL_INPUTS:
        with PlannerFmu(fmus[robot, version]) as fmu:
            seq = input_sequence(fmu.n_joints, 80)
            outs = run_fmu(fmu, seq[:60])
            qd = outs[-1]["qd_cmd"]
            assert np.linalg.norm(qd) > 0  # moving before the fault
            qdd_max = np.array(fmu.get(["qdd_max"])["qdd_max"])
            corrupted = dict(seq[60])
            value = np.array(corrupted[name], dtype=float)
            value[-1] = bad
            corrupted[name] = value
            fmu.set(corrupted)
            fmu.step(H)
            prev = qd
            for k in range(200):
                y = fmu.get()
                assert y["safe_stop"][0] == 1 and y["phase"][0] == 6 and y["fault"][0] == 1, name
                assert all(np.all(np.isfinite(v)) for v in y.values()), name
                assert np.all(np.abs(y["qd_cmd"] - prev) <= qdd_max * H + 1e-12), name
                prev = y["qd_cmd"]
                fmu.set(seq[61 + k % 19])  # good data again: the stop is latched
                fmu.step(H)
            assert np.all(prev == 0), name


@pytest.mark.parametrize(("robot", "version"), CASES)
def test_stop_request_latches_a_safe_stop_that_brakes_within_limits(fmus, robot, version):
    with PlannerFmu(fmus[robot, version]) as fmu:
        seq = [dict(x, stop_request=False) for x in input_sequence(fmu.n_joints, 120)]
        prev = run_fmu(fmu, seq[:60])[-1]["qd_cmd"]
        assert np.linalg.norm(prev) > 0
        qdd_max = np.array(fmu.get(["qdd_max"])["qdd_max"])
        for k in range(60, 120):
            fmu.set(dict(seq[k], stop_request=k == 60))  # one step of request is enough: it latches
            fmu.step(H)
            y = fmu.get()
            assert y["phase"][0] == 6 and y["fault"][0] == 5 and y["safe_stop"][0] == 1
            assert np.all(np.abs(y["qd_cmd"] - prev) <= qdd_max * H + 1e-12)
            prev = y["qd_cmd"]


@pytest.mark.parametrize(("robot", "version"), CASES)
def test_calls_out_of_order_return_errors(fmus, robot, version):
    fmu = PlannerFmu(fmus[robot, version])
    try:
        with pytest.raises(FMICallException):
            fmu.step(H)  # before initialization
        fmu.initialize()
        with pytest.raises(FMICallException):
            fmu.set({"qd_cmd": np.zeros(fmu.n_joints)})  # an output
        with pytest.raises(FMICallException):
            fmu.set({"kp_lin": 1.0})  # a fixed parameter after initialization
        fmu.step(H)
        with pytest.raises(FMICallException):
            fmu.slave.doStep(currentCommunicationPoint=5.0, communicationStepSize=H)  # wrong time
        with pytest.raises(FMICallException):
            fmu.slave.doStep(currentCommunicationPoint=fmu.time, communicationStepSize=-1.0)
        fmu.step(H)  # still usable
        assert np.all(np.isfinite(fmu.get()["qd_cmd"]))
    finally:
        fmu.close()


@pytest.mark.parametrize(("robot", "version"), CASES)
def test_binary_needs_only_libc_and_libm(fmus, robot, version, tmp_path):
    with zipfile.ZipFile(fmus[robot, version]) as zf:
        so = [n for n in zf.namelist() if n.endswith(".so")]
        assert len(so) == 1
        zf.extract(so[0], tmp_path)
    dyn = subprocess.run(["readelf", "-d", str(tmp_path / so[0])], capture_output=True, text=True, check=True).stdout
    needed = {line.split("[")[1].split("]")[0] for line in dyn.splitlines() if "(NEEDED)" in line}
    assert needed <= {"libc.so.6", "libm.so.6"}, needed
    assert "libc.so.6" in needed


@pytest.mark.parametrize(("robot", "version"), CASES)
def test_sources_are_shipped(fmus, robot, version):
    with zipfile.ZipFile(fmus[robot, version]) as zf:
        names = set(zf.namelist())
    for f in ("fmu_instance.c", f"GrapplePlanner_{robot}_fmi{version}_step.c", "grapple_model.h", f"fmi{version}_wrapper.c", "fmu.c",
              "buildDescription.xml"):
        assert f"sources/{f}" in names
    assert not any(n.endswith(("fmi2Functions.h", "fmi3Functions.h")) for n in names)


LINKED_MAIN = r"""
#include <stdio.h>
#include <stdlib.h>
#include "fmi2FunctionTypes.h"
#include "fmi3FunctionTypes.h"
%(declarations)s
static void logger2(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                    fmi2String message, ...) { (void)env; (void)name; (void)status; (void)category; (void)message; }
static void logger3(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category, fmi3String message) {
    (void)env; (void)status; (void)category; (void)message;
}
int main(void) {
    fmi2CallbackFunctions callbacks = {logger2, calloc, free, NULL, NULL};
    int failures = 0;
%(runs)s
    printf("linked and stepped: %%d failures\n", failures);
    return failures;
}
"""


def _fmu_run(prefix: str, version: int, token: str) -> tuple[str, str]:
    """Declarations and a main() block: instantiate one FMU through its prefixed functions, initialize it,
    take one step and free it."""
    names = ("Instantiate", "SetupExperiment", "EnterInitializationMode", "ExitInitializationMode", "DoStep",
             "FreeInstance") if version == 2 else ("InstantiateCoSimulation", "EnterInitializationMode",
                                                    "ExitInitializationMode", "DoStep", "FreeInstance")
    declarations = "\n".join(f"fmi{version}{n}TYPE {prefix}fmi{version}{n};" for n in names)
    if version == 2:
        run = f"""    {{ fmi2Component c = {prefix}fmi2Instantiate("{prefix}2", fmi2CoSimulation, "{token}", NULL, &callbacks,
                                                    fmi2False, fmi2False);
      if (!c || {prefix}fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0)
          || {prefix}fmi2EnterInitializationMode(c) || {prefix}fmi2ExitInitializationMode(c)
          || {prefix}fmi2DoStep(c, 0.0, 0.01, fmi2True) > fmi2Warning) failures++;
      if (c) {prefix}fmi2FreeInstance(c); }}"""
    else:
        run = f"""    {{ fmi3Boolean event, terminate, early; fmi3Float64 last;
      fmi3Instance c = {prefix}fmi3InstantiateCoSimulation("{prefix}3", "{token}", NULL, fmi3False, fmi3False, fmi3False,
                                                           fmi3False, NULL, 0, NULL, logger3, NULL);
      if (!c || {prefix}fmi3EnterInitializationMode(c, fmi3False, 0.0, 0.0, fmi3False, 0.0)
          || {prefix}fmi3ExitInitializationMode(c)
          || {prefix}fmi3DoStep(c, 0.0, 0.01, fmi3True, &event, &terminate, &early, &last) > fmi3Warning) failures++;
      if (c) {prefix}fmi3FreeInstance(c); }}"""
    return declarations, run


def test_the_sources_of_all_eight_fmus_link_into_one_program_and_run(fmus, plant_fmus, tmp_path):
    """Both robots' planner and plant, FMI 2 and 3: each FMU's one translation unit compiled with the
    standard's FMIx_FUNCTION_PREFIX (its model identifier), all eight linked into one executable
    (a duplicate symbol fails the link), which instantiates, initializes and steps each."""
    from xml.etree import ElementTree

    objects, declarations, runs = [], [], []
    for path in [*fmus.values(), *plant_fmus.values()]:
        folder = tmp_path / path.stem
        with zipfile.ZipFile(path) as zf:
            zf.extractall(folder)
            description = ElementTree.fromstring(zf.read("modelDescription.xml"))
        version = 2 if description.get("fmiVersion").startswith("2") else 3
        identifier = description.find("CoSimulation").get("modelIdentifier")
        token = description.get("guid") if version == 2 else description.get("instantiationToken")
        prefix = f"{identifier}_"
        obj = folder / "fmu.o"
        subprocess.run(["gcc", "-c", "-O1", "-std=c99", f"-I{build.FMI_HEADERS}", f"-I{folder / 'sources'}",
                        f"-DFMI{version}_FUNCTION_PREFIX={prefix}", str(folder / "sources" / "fmu.c"), "-o", str(obj)],
                       check=True, capture_output=True, text=True)
        objects.append(str(obj))
        declaration, run = _fmu_run(prefix, version, token)
        declarations.append(declaration)
        runs.append(run)
    assert len(objects) == 8
    main = tmp_path / "main.c"
    main.write_text(LINKED_MAIN % {"declarations": "\n".join(declarations), "runs": "\n".join(runs)})
    exe = tmp_path / "all_eight"
    link = subprocess.run(["gcc", "-std=c99", f"-I{build.FMI_HEADERS}", str(main), *objects, "-lm", "-o", str(exe)],
                          capture_output=True, text=True)
    assert link.returncode == 0, link.stderr[-3000:]
    result = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "0 failures" in result.stdout, result.stdout + result.stderr


LIBCOSIM_SCRIPT = """
import sys
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimSlave import CosimLocalSlave
ex = CosimExecution.from_step_size(step_size=int(1e7))
idx = ex.add_local_slave(CosimLocalSlave(fmu_path=sys.argv[1], instance_name="planner"))
names = {v.name.decode(): v.reference for v in ex.slave_variables(idx)}
ex.real_initial_value(idx, names["marker_pos_cam[3]"], 0.6)
ex.boolean_initial_value(idx, names["vision_valid"], True)
ex.integer_initial_value(idx, names["vision_seq"], 1)
assert ex.simulate_until(target_time=int(2e9))
status = ex.status()
print("libcosim ok", status.current_time)
"""


@pytest.mark.parametrize("robot", ["rig", "space"])
def test_fmi2_runs_under_libcosim(fmus, robot):
    pytest.importorskip("libcosimpy")
    result = subprocess.run([sys.executable, "-c", LIBCOSIM_SCRIPT, str(fmus[robot, 2])], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "libcosim ok" in result.stdout


def test_sanitizers_run_the_sequence_clean(fmus, tmp_path):
    """Rebuild the FMU binary with ASan and UBSan and drive it through the FMU test sequence."""
    for (robot, version), path in fmus.items():
        work = tmp_path / f"{robot}{version}"
        with zipfile.ZipFile(path) as zf:
            zf.extractall(work)
        so = next(work.rglob("*.so"))
        build.compile_shared_library(work / "sources", version, so,
                                     ["-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-g", "-O1"])
        sanitized = tmp_path / f"{robot}_fmi{version}_asan.fmu"
        shutil.make_archive(str(sanitized.with_suffix("")), "zip", work)
        sanitized.with_suffix(".zip").rename(sanitized)
        libasan = subprocess.run(["gcc", "-print-file-name=libasan.so"], capture_output=True, text=True).stdout.strip()
        env = dict(os.environ, LD_PRELOAD=libasan, ASAN_OPTIONS="detect_leaks=0:abort_on_error=1",
                   UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1", PYTHONPATH=str(ROOT))
        result = subprocess.run([sys.executable, "-m", "tests.fmu_sequence", str(sanitized)], capture_output=True,
                                text=True, env=env, cwd=ROOT, timeout=300)
        assert result.returncode == 0, result.stderr[-3000:]
        assert "sequence ok" in result.stdout
        assert "runtime error" not in result.stderr and "AddressSanitizer" not in result.stderr


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("timeout", [0.3, 0.5, 0.7])
def test_timeouts_fire_at_the_same_step_whatever_the_host_rounding_of_time(fmus, version, timeout):
    """One master accumulates t += h, another computes t = k h: the vision timeout (falling exactly
    on a communication point, k = 200 + timeout / h) must fire at the same step in both."""
    sequence = input_sequence(3)
    first_fault = {}
    for host in ("accumulated", "computed"):
        with PlannerFmu(fmus["rig", version]) as fmu:
            fmu.initialize(parameters={"vision_timeout": timeout})
            for k, inputs in enumerate(sequence):
                if host == "computed":
                    fmu.time = k * H
                fmu.set(inputs)
                fmu.step(H)
                if fmu.get(["fault"])["fault"][0]:
                    first_fault[host] = k
                    break
    assert first_fault["accumulated"] == first_fault["computed"], first_fault


@pytest.mark.parametrize("version", [2, 3])
def test_every_real_variable_has_a_unit_and_the_twist_comes_split(fmus, version):
    """Only the two historic 6-vectors (angular and linear at once) lack a unit; the split twist
    outputs carry theirs and equal the halves, and each integrator bound has its own."""
    from fmpy import read_model_description

    md = read_model_description(str(fmus["space", version]))
    unitless = {v.name.split("[")[0] for v in md.modelVariables
                if v.type in ("Real", "Float64") and not (v.unit or (v.declaredType and v.declaredType.unit))}
    assert unitless == {"ee_twist_cmd", "ee_twist_est"}
    units = {v.name.split("[")[0]: v.unit for v in md.modelVariables}
    assert units["integral_limit_angular"] == "rad.s" and units["integral_limit_linear"] == "m.s"
    assert units["ee_omega_cmd"] == "rad/s" and units["ee_v_cmd"] == "m/s" and units["ee_v_est"] == "m/s"
    with PlannerFmu(fmus["space", version]) as fmu:
        out = run_fmu(fmu, input_sequence(fmu.n_joints, steps=60))
    for y in out:
        assert np.array_equal(y["ee_twist_cmd"], np.concatenate([y["ee_omega_cmd"], y["ee_v_cmd"]]))
        assert np.array_equal(y["ee_twist_est"], np.concatenate([y["ee_omega_est"], y["ee_v_est"]]))
    assert any(np.any(y["ee_v_cmd"]) for y in out)


@pytest.mark.parametrize("version", [2, 3])
def test_codes_are_enumeration_types_with_their_items(fmus, version):
    from fmpy import read_model_description

    from controller.variables import AbortReason, Fault, Limiter, Mode, Phase

    md = read_model_description(str(fmus["rig", version]))
    types = {t.name: {item.name: int(item.value) for item in t.items} for t in md.typeDefinitions}
    for enum in (Phase, Fault, AbortReason, Mode, Limiter):
        assert types[enum.__name__] == {m.name: int(m) for m in enum}
    declared = {v.name: v.declaredType.name for v in md.modelVariables if v.type == "Enumeration"}
    assert declared == {"mode": "Mode", "limiter": "Limiter", "phase": "Phase", "fault": "Fault",
                        "abort_reason": "AbortReason"}
    with PlannerFmu(fmus["rig", version]) as fmu:
        run_fmu(fmu, input_sequence(3, steps=300), parameters={"mode": int(Mode.VELOCITY_FEEDBACK), "vision_timeout": 0.5})
        got = {k: int(v[0]) for k, v in fmu.get(["phase", "fault", "mode"]).items()}
        assert got == {"phase": Phase.SAFE_STOP, "fault": Fault.VISION_STALE, "mode": Mode.VELOCITY_FEEDBACK}
        if version == 3:  # FMI 3 reads an enumeration with its Int64 functions only
            with pytest.raises(FMICallException):
                fmu.slave.getInt32([fmu.variables["phase"].vrs[0]], nValues=1)


@pytest.mark.parametrize("version", [2, 3])
def test_the_fmu_documents_every_variable_and_code(fmus, version):
    import html.parser

    from controller.variables import Fault, Phase

    with zipfile.ZipFile(fmus["rig", version]) as zf:
        page = zf.read("documentation/index.html").decode()

    class Cells(html.parser.HTMLParser):
        def __init__(self):
            super().__init__()
            self.cells, self._in = [], False

        def handle_starttag(self, tag, attrs):
            self._in = tag == "td"

        def handle_data(self, data):
            if self._in:
                self.cells.append(data)

    parser = Cells()
    parser.feed(page)
    with PlannerFmu(fmus["rig", version]) as fmu:
        names = set(fmu.variables)
    assert names <= set(parser.cells)  # every variable has its row
    assert {m.name for m in Phase} | {m.name for m in Fault} <= set(parser.cells)
    assert "vision_seq" in page and "MIT-0" in page


@pytest.mark.parametrize(("robot", "version"), CASES)
def test_descriptions_validate_against_the_standards_schemas(fmus, robot, version):
    """modelDescription.xml and sources/buildDescription.xml against the FMI XML schemas fmpy ships
    (the build description's is FMI 3.0's, which FMI 2.0.4 adopts)."""
    import fmpy
    from lxml import etree

    schemas = Path(fmpy.__file__).parent / "schema"
    with zipfile.ZipFile(fmus[robot, version]) as zf:
        documents = {"modelDescription.xml": schemas / f"fmi{version}" / f"fmi{version}ModelDescription.xsd",
                     "sources/buildDescription.xml": schemas / "fmi3" / "fmi3BuildDescription.xsd"}
        for member, xsd in documents.items():
            schema = etree.XMLSchema(etree.parse(str(xsd)))
            document = etree.fromstring(zf.read(member))
            assert schema.validate(document), f"{member}: {schema.error_log}"


def _inputs_moved(fmu: PlannerFmu) -> dict:
    """Every input of the FMU at another value than it has, inside its declared range."""
    moved = {}
    for name, var in fmu.variables.items():
        if var.causality != "input":
            continue
        now = np.asarray(fmu.get([name])[name], dtype=float)
        if var.kind == "boolean":
            new = 1.0 - now
        else:
            step = 0.1 if var.kind == "real" else 1.0
            new = np.where(now + step <= (var.maximum if var.maximum is not None else np.inf), now + step, now - step)
        moved[name] = new.tolist() if var.size > 1 else float(new[0])
    return moved


@pytest.mark.parametrize(("robot", "version"), CASES)
@pytest.mark.parametrize("kind", ["planner", "plant"])
def test_outputs_declare_no_direct_dependence_and_have_none(fmus, plant_fmus, robot, version, kind):
    """ModelStructure says every output depends on no input directly (dependencies=""): outputs change
    only at doStep. Tools that read it (OMSimulator) then see no algebraic loop. The claim is checked,
    so it can never lie: every input set to another value, and no output moves until the next step."""
    import xml.etree.ElementTree as ET

    path = (fmus if kind == "planner" else plant_fmus)[robot, version]
    root = ET.fromstring(zipfile.ZipFile(path).read("modelDescription.xml"))
    declared = root.findall("ModelStructure/Outputs/Unknown" if version == 2 else "ModelStructure/Output")
    assert declared and all(e.get("dependencies") == "" for e in declared)
    with PlannerFmu(path, instance_name="dependencies") as fmu:
        fmu.initialize(0.0, {})
        outputs = [n for n, v in fmu.variables.items() if v.causality == "output"]
        before = fmu.get(outputs)
        moved = _inputs_moved(fmu)
        assert moved
        fmu.set(moved)
        after = fmu.get(outputs)
        assert all(np.array_equal(before[n], after[n]) for n in outputs), [n for n in outputs if not np.array_equal(before[n], after[n])]
        assert all(np.allclose(fmu.get([n])[n], v) for n, v in moved.items())  # the inputs did change


def test_the_unpacked_fmu_cache_keeps_what_another_process_may_still_be_running(tmp_path):
    """Beyond the UNPACKED_KEPT most recently used unpacked FMUs, only those unused for an hour go: a
    long campaign in another process keeps the FMU it runs (its every instance marks the folder used)."""
    import os
    import time

    from grapple.fmi import fmu as fmu_module

    now = time.time()
    folders = []
    for i in range(fmu_module.UNPACKED_KEPT + 6):
        folder = tmp_path / f"{i:016x}"
        folder.mkdir()
        age = 7200.0 if i < 3 else 60.0 + i  # three unused for two hours, the rest used within minutes
        os.utime(folder, (now - age, now - age))
        folders.append(folder)
    fmu_module._prune(tmp_path)
    assert [f.is_dir() for f in folders[:3]] == [False, False, False]
    assert all(f.is_dir() for f in folders[3:])  # beyond the kept number, but used within the hour
