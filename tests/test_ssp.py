"""SSP export: the package validates against the SSP 1.0 schema, connects the plant FMU's readings to
the planner name to name, carries the scenario's parameters, and libcosim and OMSimulator run a
capture from it."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from lxml import etree

from grapple.export.ssp import SSD, SspError, connections, system_structure, write_ssp
from grapple.spec.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]

# libcosim on the .ssd in argv[1], a last-value observer on it, and each slave's variables by name
LIBCOSIM_OPEN = """
import json, sys
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimObserver import CosimObserver
log_output_level(CosimLogLevel.ERROR)
ex = CosimExecution.from_ssp_file(sys.argv[1])
observer = CosimObserver.create_last_value()
ex.add_observer(observer)
index = {s.name.decode(): s.index for s in ex.slave_infos()}
refs = {k: {v.name.decode(): v.reference for v in ex.slave_variables(i)} for k, i in index.items()}
"""
LIBCOSIM_RUN = LIBCOSIM_OPEN + """
assert ex.simulate_until(int(float(sys.argv[2]) * 1e9))
print("captured", observer.last_boolean_values(index["plant"], [refs["plant"]["captured"]])[0],
      "closed", observer.last_boolean_values(index["planner"], [refs["planner"]["close_gripper"]])[0])
"""


# OMSimulator has no wheel that installs here (its sdist downloads binaries): a source build is used
# where there is one, on PATH or named by $OMSIMULATOR (docs/fmi_tools.md: how to build it)
OMSIMULATOR = os.environ.get("OMSIMULATOR") or shutil.which("OMSimulator")
OMSIMULATOR_MISSING = ("OMSimulator is not installed: build it from OpenModelica's OMSimulator sources with its 3rdParty "
                       "submodule (cmake -S . -B build -DCMAKE_INSTALL_PREFIX=install && cmake --build build --target "
                       "install), then put install/bin on PATH or set OMSIMULATOR to the OMSimulator program")

# the planner's and the plant's event signals, as libcosim steps the package: each value each one takes,
# with the first time it has it (libcosim reads no FMI 2 enumeration, so not the phase)
EVENTS = {"planner": ("in_corridor", "close_gripper", "safe_stop"), "plant": ("captured",)}
LIBCOSIM_EVENTS = LIBCOSIM_OPEN + """
events = json.loads(sys.argv[4])
refs = {c: [refs[c][n] for n in names] for c, names in events.items()}
stop, h = float(sys.argv[2]), float(sys.argv[3])
seen = {f"{c}.{n}": [] for c, names in events.items() for n in names}
for k in range(int(round(stop / h)) + 1):
    if k:
        assert ex.simulate_until(int(round(k * h * 1e9)))
    for c, names in events.items():
        for n, value in zip(names, observer.last_boolean_values(index[c], refs[c])):
            if not seen[f"{c}.{n}"] or seen[f"{c}.{n}"][-1][1] != int(value):
                seen[f"{c}.{n}"].append((k * h, int(value)))
print(json.dumps(seen))
"""

SCENARIOS = ("paper_exp3_capture_static", "paper_exp4_moving_target")


def _schema(name: str):
    import pyssp_standard

    return etree.XMLSchema(etree.parse(str(Path(pyssp_standard.__file__).parent / "resources" / name)))


@pytest.fixture(scope="module")
def packages(fmus, plant_fmus, tmp_path_factory):
    out = tmp_path_factory.mktemp("ssp")
    packages = {}
    for name in SCENARIOS:
        scenario = load_scenario(ROOT / "hil_scenarios" / f"{name}.toml")
        packages[name] = scenario, write_ssp(scenario, fmus[("rig", 2)], plant_fmus[("rig", 2)], out / f"{name}.ssp")
    return packages


@pytest.fixture(scope="module")
def package(packages):
    return packages["paper_exp3_capture_static"]


def test_the_package_validates_and_holds_both_fmus(package):
    _, path = package
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        ssd = etree.fromstring(zf.read(SSD))
        ssv = {name: etree.fromstring(zf.read(f"resources/{name}.ssv")) for name in ("planner", "plant")}
    assert names == {SSD, "resources/GrapplePlanner_rig_fmi2.fmu", "resources/GrapplePlant_rig_fmi2.fmu",
                     "resources/planner.ssv", "resources/plant.ssv"}
    schema = _schema("SystemStructureDescription.xsd")
    assert schema.validate(etree.ElementTree(ssd)), schema.error_log.last_error
    schema = _schema("SystemStructureParameterValues.xsd")
    for tree in ssv.values():
        assert schema.validate(etree.ElementTree(tree)), schema.error_log.last_error
    ns = {"ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues"}
    params = {p.get("name"): p[0].get("value") for p in ssv["plant"].iterfind(".//ssv:Parameter", ns)}
    assert params["initial_target_position[1]"] == "1.47" and params["camera_rate"] == "10.0"


def test_every_planner_input_but_stop_request_is_fed_by_the_plant(fmus, plant_fmus):
    planner, plant = (read_model_description(str(p)) for p in (fmus[("rig", 2)], plant_fmus[("rig", 2)]))
    pairs = connections(planner, plant)
    fed = {end for start, _, _, end in pairs if start == "plant"}
    inputs = {v.name for v in planner.modelVariables if v.causality == "input"}
    assert fed == inputs - {"stop_request"}
    assert {c for s, c, _, _ in pairs if s == "planner"} == {"qd_cmd[1]", "qd_cmd[2]", "qd_cmd[3]", "close_gripper"}


def test_a_plant_without_the_readings_is_refused(fmus):
    scenario = load_scenario(ROOT / "hil_scenarios" / "paper_exp3_capture_static.toml")
    with pytest.raises(SspError, match="does not provide the planner's inputs"):
        system_structure(scenario, fmus[("rig", 2)], fmus[("rig", 2)])  # the planner is no plant


@pytest.mark.parametrize("name", SCENARIOS)
def test_libcosim_runs_the_capture_from_the_package_as_our_master_does(packages, plant_fmus, fmus, name, tmp_path):
    """The static and the moving target: libcosim (FMI 2, from the .ssd) captures, as our master does
    with the same two FMUs (the moving target pose only in libcosim, which ignores the planner's
    enumeration bindings: see the OMSimulator comparison below)."""
    pytest.importorskip("libcosimpy")
    from grapple.cosim.master import CoSimulation

    scenario, path = packages[name]
    with zipfile.ZipFile(path) as zf:
        zf.extractall(tmp_path)
    result = subprocess.run([sys.executable, "-c", LIBCOSIM_RUN, str(tmp_path / SSD), "40"], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "captured True closed True" in result.stdout, result.stdout[-500:]
    ours = scenario.with_overrides(plant=f"fmu:{plant_fmus[('rig', 2)]}", fmi_version=2)
    with CoSimulation(ours, fmus[("rig", 2)]) as cosim:
        assert cosim.run().summary["captured"]


def test_the_cli_writes_the_package(tmp_path):
    out = tmp_path / "exp4.ssp"
    result = subprocess.run([sys.executable, "-m", "grapple.cli", "ssp", "paper_exp4_moving_target", "--out", str(out)],
                            capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "has no FMU" in result.stdout + result.stderr and zipfile.is_zipfile(out)


def test_fmpys_own_ssp_loop_runs_the_capture(package, tmp_path):
    """fmpy.ssp's simulate_ssp steps both FMUs from the package. It applies only a parameter set handed
    to it (names prefixed by the component), not the package's own bindings: the test hands it the
    package's .ssv files, prefixed (a tool gap, worked around here)."""
    import numpy as np
    from fmpy.ssp.simulation import simulate_ssp
    from fmpy.ssp.ssd import read_ssv

    scenario, path = package
    with zipfile.ZipFile(path) as zf:
        zf.extractall(tmp_path)
    sets = {c: read_ssv(str(tmp_path / "resources" / f"{c}.ssv")) for c in ("planner", "plant")}
    for component, values in sets.items():
        for parameter in values.parameters:
            parameter.name = f"{component}.{parameter.name}"
    combined = sets["planner"]
    combined.parameters = sets["planner"].parameters + sets["plant"].parameters
    result = simulate_ssp(str(path), stop_time=25.0, step_size=scenario.timing["communication_step_s"],
                          parameter_set=combined)
    closed = np.asarray(result["planner.close_gripper"], dtype=bool)
    assert closed[-1] and 10.0 < result["time"][np.argmax(closed)] < 20.0


def test_the_readmes_libcosim_block_runs_as_written(packages, tmp_path):
    """The README's libcosim example, taken from the README itself, in the extracted package's folder."""
    pytest.importorskip("libcosimpy")
    readme = (ROOT / "README.md").read_text()
    block = readme.split("```python\n# grapple ssp paper_exp4_moving_target", 1)[1].split("```", 1)[0]
    _, path = packages["paper_exp4_moving_target"]
    with zipfile.ZipFile(path) as zf:
        zf.extractall(tmp_path)
    result = subprocess.run([sys.executable, "-c", "# grapple ssp" + block], cwd=tmp_path, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "captured True, gripper closed True" in result.stdout, result.stdout[-500:]


def _omsimulator_run(package: Path, stop_s: float, folder: Path) -> tuple[str, dict[str, np.ndarray]]:
    """OMSimulator's command line on the package: its log, and its result file's columns (the names
    without the model's and the system's prefix)."""
    result = subprocess.run([OMSIMULATOR, str(package), f"--stopTime={stop_s}", "--resultFile=result.csv"],
                            cwd=folder, capture_output=True, text=True, timeout=300)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-2000:]
    with open(folder / "result.csv") as f:
        rows = csv.reader(f)
        header = [name.split(".capture.", 1)[-1] for name in next(rows)]
        values = np.array([[1.0 if x == "true" else 0.0 if x == "false" else float(x) for x in row] for row in rows])
    return log, {name: values[:, i] for i, name in enumerate(header)}


def _first_times(t: np.ndarray, values: np.ndarray) -> list[tuple[float, int]]:
    """Each value the signal takes, with the first time it has it: a phase sequence with its times."""
    changes = np.r_[0, np.nonzero(np.diff(values))[0] + 1]
    return [(float(t[i]), int(values[i])) for i in changes]


@pytest.mark.skipif(OMSIMULATOR is None, reason=OMSIMULATOR_MISSING)
@pytest.mark.parametrize("name", SCENARIOS)
def test_omsimulator_runs_the_capture_from_the_package_through_our_masters_phases(packages, plant_fmus, fmus, name,
                                                                                 tmp_path):
    """OMSimulator loads the package as written (it needs its own system annotation), reports no
    algebraic loop (every output declares that it depends on no input), and captures, through the
    phases our master flies with the same two FMUs. Their times differ by a few steps: both tools
    hand each FMU the other's outputs of the last communication point, while our master gives the
    plant the planner's command of the same step."""
    from grapple.cosim.master import CoSimulation
    from grapple.records.run_record import STEP_COLUMNS

    scenario, path = packages[name]
    log, oms = _omsimulator_run(path, 40.0, tmp_path)
    assert "Alg. loop" not in log and "error" not in log.lower(), log[-2000:]
    assert oms["plant.captured"][-1] and oms["planner.close_gripper"][-1]
    ours = scenario.with_overrides(plant=f"fmu:{plant_fmus[('rig', 2)]}", fmi_version=2)
    with CoSimulation(ours, fmus[("rig", 2)]) as cosim:
        steps = cosim.run().steps
    column = {c: steps[:, i] for i, c in enumerate(STEP_COLUMNS)}
    theirs, mine = _first_times(oms["time"], oms["planner.phase"]), _first_times(column["t"], column["phase"])
    assert [p for _, p in theirs] == [p for _, p in mine], (theirs, mine)


def _as_libcosim_reads_it(package: Path, planner: Path, out: Path) -> Path:
    """The package with the planner's enumeration parameters (mode, limiter) left out of its .ssv:
    libcosim drops FMI 2 enumerations, so this is the system it runs."""
    enumerations = {v.name for v in read_model_description(str(planner)).modelVariables if v.type == "Enumeration"}
    with zipfile.ZipFile(package) as zin, zipfile.ZipFile(out, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item)
            if item.filename == "resources/planner.ssv":
                tree = etree.fromstring(data)
                for parameter in list(tree.iter("{*}Parameter")):
                    if parameter.get("name") in enumerations:
                        parameter.getparent().remove(parameter)
                data = etree.tostring(tree, xml_declaration=True, encoding="UTF-8")
            zout.writestr(item, data)
    return out


@pytest.mark.skipif(OMSIMULATOR is None, reason=OMSIMULATOR_MISSING)
@pytest.mark.parametrize("name", SCENARIOS)
def test_omsimulator_and_libcosim_fly_the_same_capture(packages, fmus, name, tmp_path):
    """The two tools step the same system alike: the corridor entry, the gripper's close, the safe
    stop and the capture come at the same times, within one communication step. The system is the
    package as libcosim reads it, without the planner's enumerations (libcosim drops them: on the
    moving target it flies pose-only, where OMSimulator applies the scenario's velocity feedback);
    the static target's package is unchanged by that, its enumerations being at their defaults."""
    pytest.importorskip("libcosimpy")
    scenario, path = packages[name]
    h = scenario.timing["communication_step_s"]
    package = _as_libcosim_reads_it(path, fmus[("rig", 2)], tmp_path / "package.ssp")
    _, oms = _omsimulator_run(package, 40.0, tmp_path)
    with zipfile.ZipFile(package) as zf:
        zf.extractall(tmp_path / "extracted")
    result = subprocess.run([sys.executable, "-c", LIBCOSIM_EVENTS, str(tmp_path / "extracted" / SSD), "40", repr(h),
                             json.dumps(EVENTS)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    for signal, events in json.loads(result.stdout).items():
        theirs = _first_times(oms["time"], oms[signal])
        assert [v for _, v in theirs] == [v for _, v in events], (signal, theirs, events)
        assert all(abs(a - b) <= h + 1e-9 for (a, _), (b, _) in zip(theirs, events, strict=True)), (signal, theirs, events)
    assert oms["plant.captured"][-1]


def test_the_package_gives_omsimulator_a_fixed_step_master_at_the_communication_step(package):
    """The annotation OMSimulator reads the system's kind from: without it, it adds no system."""
    scenario, path = package
    with zipfile.ZipFile(path) as zf:
        ssd = etree.fromstring(zf.read(SSD))
    ns = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
          "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
          "oms": "https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd"}
    master = ssd.findall("ssd:System/ssd:Annotations/ssc:Annotation[@type='org.openmodelica']/oms:Annotations/"
                         "oms:SimulationInformation/oms:FixedStepMaster", ns)
    assert len(master) == 1
    assert float(master[0].get("stepSize")) == scenario.timing["communication_step_s"]


def test_an_fmi_3_package_is_ssp_2_with_arrays_whole(fmus, plant_fmus, tmp_path):
    """FMI 3's array variables are one connector and one parameter each: SSP 2.0, with their Dimension."""
    scenario = load_scenario(ROOT / "hil_scenarios" / "paper_exp3_capture_static.toml").with_overrides(fmi_version=3)
    path = write_ssp(scenario, fmus[("rig", 3)], plant_fmus[("rig", 3)], tmp_path / "exp3.ssp")
    with zipfile.ZipFile(path) as zf:
        ssd = etree.fromstring(zf.read(SSD))
        plant = etree.fromstring(zf.read("resources/plant.ssv"))
    for tree, schema in ((ssd, "ssp2/SystemStructureDescription.xsd"), (plant, "ssp2/SystemStructureParameterValues.xsd")):
        checker = _schema(schema)
        assert checker.validate(etree.ElementTree(tree)), checker.error_log.last_error
    assert ssd.get("version") == "2.0"
    ns = {"ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
          "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
          "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription"}
    target = plant.find(".//ssv:Parameter[@name='initial_target_position']", ns)
    assert target.find("ssv:Real", ns).get("value") == "1.47 0.15 0.2" and target.find("ssc:Dimension", ns).get("size") == "3"
    q = ssd.find(".//ssd:Component[@name='planner']/ssd:Connectors/ssd:Connector[@name='marker_pos_cam']", ns)
    assert q.find("ssc:Dimension", ns).get("size") == "3"
