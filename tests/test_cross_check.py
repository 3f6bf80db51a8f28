"""The cross-check package: the fmi-cross-check layout, accepted by fmpy's validator, and a
reference that fmpy, the project's master and the Rust fmi-sim all reproduce."""

from __future__ import annotations

import csv
import subprocess
from pathlib import Path

import numpy as np
import pytest
from fmpy.cross_check import validate_result
from fmpy.cross_check.validate_vendor_repo import validate_test_fmu
from fmpy.util import read_csv, read_ref_opt_file

from grapple.export.cross_check import InputTrace, read_inputs, record_inputs, replay, write_package
from grapple.fmi.fmu import PlannerFmu
from tests.system_tools import require_program

ROBOTS = ("rig", "space")


@pytest.fixture(scope="module")
def traces(fmus) -> dict[str, InputTrace]:
    return {robot: record_inputs(robot, fmus[(robot, 2)].parent) for robot in ROBOTS}


@pytest.fixture(scope="module")
def package(fmus, traces, tmp_path_factory):
    out = tmp_path_factory.mktemp("cross_check")
    folders = write_package(out, fmus[("rig", 2)].parent, ROBOTS, traces)
    return {(f.name.split("_")[-1], int(f.parts[-6][0])): f for f in folders}


def _files(folder):
    model = folder.name
    return (folder / f"{model}.fmu", read_csv(str(folder / f"{model}_in.csv")),
            read_csv(str(folder / f"{model}_ref.csv")), read_ref_opt_file(str(folder / f"{model}_ref.opt")))


def test_the_layout_passes_fmpys_cross_check_validator(package):
    assert len(package) == 4
    for folder in package.values():
        assert sorted(p.name for p in folder.iterdir()) == sorted(
            f"{folder.name}{suffix}" for suffix in (".fmu", "_in.csv", "_ref.csv", "_ref.opt")) + ["ReadMe.txt"]
        assert validate_test_fmu(str(folder)) == [], folder
        assert all(p.stat().st_size <= 1e6 for p in folder.glob("*.csv"))


def test_the_csv_headers_are_quoted_as_the_rules_say(package):
    """Appendix B of the cross-check rules: the first line names the columns, each in double quotes
    (fmpy's validator does not check it); read as CSV, the names are the variables, time first."""
    import csv

    for folder in package.values():
        for path in folder.glob("*.csv"):
            first = path.read_text().splitlines()[0]
            cells = first.split(",")
            assert all(len(c) > 2 and c[0] == c[-1] == '"' and '"' not in c[1:-1] for c in cells), (path, first)
            names = next(csv.reader([first]))
            assert names[0] == "time" and len(set(names)) == len(names) and all(n and n[0].isalpha() for n in names)


def test_the_reference_is_a_capture(package):
    for folder in package.values():
        _, _, ref, _ = _files(folder)
        assert {1, 2, 4, 5} <= set(np.unique(ref["phase"]).astype(int))  # TRACK, ENTER, GRASP, HOLD
        assert ref["close_gripper"][-1] == 1 and ref["safe_stop"].max() == 0


@pytest.mark.parametrize("robot", ROBOTS)
def test_fmpy_reproduces_the_fmi2_reference(package, robot):
    import fmpy

    fmu, inputs, ref, opt = _files(package[(robot, 2)])
    result = fmpy.simulate_fmu(str(fmu), start_time=opt["StartTime"], stop_time=opt["StopTime"],
                               step_size=opt["StepSize"], output_interval=opt["StepSize"], input=inputs,
                               output=list(ref.dtype.names[1:]))
    assert validate_result(result, ref, t_start=opt["StartTime"], t_stop=opt["StopTime"]) is None
    for name in ref.dtype.names[1:]:
        np.testing.assert_allclose(result[name], ref[name], rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.parametrize("robot", ROBOTS)
def test_fmpy_reproduces_the_fmi3_reference(package, traces, robot):
    """fmpy's simulate_fmu cannot feed FMI 3 array inputs of different sizes from one table (it stacks
    them), so fmpy's FMU3Slave is driven step by step from the CSV's rows instead."""
    fmu, _, ref, _ = _files(package[(robot, 3)])
    folder = package[(robot, 3)]
    outputs = replay(fmu, read_inputs(folder / f"{folder.name}_in.csv", traces[robot]))
    for name, values in outputs.items():
        np.testing.assert_allclose(values.reshape(len(values), -1), ref[name].reshape(len(values), -1),
                                   rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.parametrize("robot", ROBOTS)
def test_the_masters_live_run_matches_the_reference(package, traces, robot):
    """The reference comes from the inputs as written (12 digits): the live run's commands agree to
    well below the joints' resolution."""
    for version in (2, 3):
        _, _, ref, _ = _files(package[(robot, version)])
        live = traces[robot].master_commands
        qd = np.column_stack([ref[n] for n in ref.dtype.names if n.startswith("qd_cmd")]) if version == 2 \
            else ref["qd_cmd"].reshape(len(ref), -1)
        np.testing.assert_allclose(qd[1:], live[:, :-1], rtol=0, atol=1e-7)
        np.testing.assert_array_equal(ref["close_gripper"][1:], live[:, -1])


def _fmi_sim_inputs(inputs_csv: Path, out: Path, discrete: set[str]) -> Path:
    """fmi-sim 0.7 applies a discrete input at t with the value of the row before t (its left limit),
    one step late for a co-simulation step from t. Worked around here, not in the FMU: each row
    where a discrete input changes is preceded, 1 ns earlier, by a copy carrying the new values."""
    lines = inputs_csv.read_text().splitlines()
    header = next(csv.reader([lines[0]]))  # the names, unquoted (the rules quote them)
    columns = [i for i, name in enumerate(header) if name in discrete]
    rows = [line.split(",") for line in lines[1:]]
    shifted = [lines[0], lines[1]]
    for k in range(1, len(rows)):
        if any(rows[k][i] != rows[k - 1][i] for i in columns):
            shifted.append(",".join([repr(float(rows[k][0]) - 1e-9), *rows[k][1:]]))
        shifted.append(lines[k + 1])
    out.write_text("\n".join(shifted) + "\n")
    return out


def _read_fmi_sim_csv(path: Path) -> dict[str, np.ndarray]:
    rows = list(csv.reader(path.open()))
    cells = {"true": 1.0, "false": 0.0}
    table = np.array([[cells[c] if c in cells else float(c) for c in row] for row in rows[1:]])
    return {name: table[:, i] for i, name in enumerate(rows[0])}


@pytest.mark.parametrize("robot", ROBOTS)
def test_the_rust_fmi_sim_reproduces_the_fmi2_reference(package, robot, tmp_path):
    """fmi-sim (cargo install fmi-sim) drives the FMI 2 FMU from the package's inputs. Its FMI 3 side
    cannot drive these FMUs, for reasons of its own: 0.7.0 rejects the `unit` attribute of a
    `<Float64>` variable (the FMI 3 schema has it), cannot read array cells from a CSV, and asks
    fmi3GetFloat64 for arrays with too small an nValues (the FMU refuses, as it must)."""
    fmi_sim = require_program("fmi-sim", install="cargo install fmi-sim (needs libclang: see .ci/run)")
    folder = package[(robot, 2)]
    fmu, inputs, ref, opt = _files(folder)
    with PlannerFmu(fmu) as planner:
        discrete = {f"{name}[{i + 1}]" if v.size > 1 else name for name, v in planner.variables.items()
                    if v.causality == "input" and v.kind != "real" for i in range(v.size)}
    fed = _fmi_sim_inputs(folder / f"{folder.name}_in.csv", tmp_path / "in.csv", discrete)
    out = tmp_path / "out.csv"
    subprocess.run([fmi_sim, "-q", "--model", str(fmu), "-i", str(fed), "-o", str(out), "co-simulation",
                    "--step", repr(opt["StepSize"]), "--output-interval", repr(opt["StepSize"]),
                    "-s", repr(opt["StartTime"]), "-f", repr(opt["StopTime"])],
                   check=True, capture_output=True, timeout=120)
    result = _read_fmi_sim_csv(out)
    np.testing.assert_allclose(result["time"], ref["time"], atol=1e-9)
    for name in ref.dtype.names[1:]:
        np.testing.assert_allclose(result[name], ref[name], rtol=0, atol=1e-9, err_msg=name)
