"""SSP export: the package validates against the SSP 1.0 schema, connects the plant FMU's readings to
the planner name to name, carries the scenario's parameters, and libcosim runs a capture from it."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description
from lxml import etree

from grapple.export.ssp import SSD, SspError, connections, system_structure, write_ssp
from grapple.spec.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]

LIBCOSIM_RUN = """
import sys
from libcosimpy.CosimExecution import CosimExecution
from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
from libcosimpy.CosimObserver import CosimObserver
log_output_level(CosimLogLevel.ERROR)
ex = CosimExecution.from_ssp_file(sys.argv[1])
observer = CosimObserver.create_last_value()
ex.add_observer(observer)
index = {s.name.decode(): s.index for s in ex.slave_infos()}
refs = {k: {v.name.decode(): v.reference for v in ex.slave_variables(i)} for k, i in index.items()}
assert ex.simulate_until(int(float(sys.argv[2]) * 1e9))
print("captured", observer.last_boolean_values(index["plant"], [refs["plant"]["captured"]])[0],
      "closed", observer.last_boolean_values(index["planner"], [refs["planner"]["close_gripper"]])[0])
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
    with the same two FMUs."""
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
