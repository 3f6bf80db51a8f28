"""An FMI cross-check package: each planner FMU in the layout of the modelica/fmi-cross-check
repository, with a capture's inputs and the FMU's reference outputs.

    fmus/<2.0|3.0>/cs/<platform>/Grapple/<version>/<model>/
        <model>.fmu  <model>_in.csv  <model>_ref.csv  <model>_ref.opt  ReadMe.txt

The inputs are what the FMU was fed, step by step, in a shipped capture scenario (the planner's own
co-simulation with the scenario's plant); the reference is the FMU's outputs replayed from those
inputs alone. Row k of `_in.csv` holds the inputs at t_k = k h, applied for the step to t_k + h;
row k of `_ref.csv` the outputs at t_k (row 0: after initialization). FMI 2 columns are the scalar
variables (`q[1]`); FMI 3 columns are whole arrays with space-separated elements (`q`), as fmpy
reads and writes them.

    python -m grapple.export.cross_check OUT    (or: python build.py --cross-check OUT)
"""

from __future__ import annotations

import argparse
import shutil
import sys
from dataclasses import dataclass
from importlib.metadata import version as package_version
from pathlib import Path

import numpy as np

from fmu_build.locations import PACKAGES, fmu_folder
from grapple.cosim.master import CoSimulation
from grapple.fmi.fmu import PlannerFmu, fmu_path
from grapple.spec.scenario import load_scenario, parse_scenario

# a shipped capture per robot, with the controller settings that are the FMU's start values (the
# cross-check rules feed inputs only): the space robot's tumbling target, planned pose-only
SCENARIO_OF_ROBOT = {"rig": ("paper_exp3_capture_static", {}),
                     "space": ("space_tumbling_target", {"mode": "pose_only"})}
PLATFORM = {2: "linux64", 3: "x86_64-linux"}
TOOL = "Grapple"
DIGITS = 12  # the cross-check rules cap a CSV at 1 MB; the reference is computed from the inputs as written


@dataclass(frozen=True)
class InputTrace:
    """The FMU's inputs at every step of a run: name -> array (steps x size), and the step size."""

    scenario: str
    step_size: float
    inputs: dict[str, np.ndarray]
    master_commands: np.ndarray | None = None  # qd_cmd..., close_gripper after each step of the live run

    @property
    def steps(self) -> int:
        return len(next(iter(self.inputs.values())))


def record_inputs(robot: str, dist: Path) -> InputTrace:
    """Run the robot's capture scenario with its FMI 2 FMU and keep what the master fed the FMU."""
    name, controller = SCENARIO_OF_ROBOT[robot]
    shipped = load_scenario(PACKAGES / "hil_scenarios" / f"{name}.toml")
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in shipped.raw.items()}
    raw["controller"] = {**raw.get("controller", {}), **controller}
    scenario = parse_scenario(raw, shipped.path)
    with PlannerFmu(fmu_path(dist, robot, 2)) as fmu:
        starts = fmu.get(list(scenario.fmu_parameters()))
    differ = [k for k, v in scenario.fmu_parameters().items() if not np.array_equal(np.ravel(v), starts[k])]
    if differ:
        raise ValueError(f"{name}: the cross-check runs at the FMU's start values, but the scenario sets {differ}")
    rows: list[dict[str, np.ndarray]] = []
    with CoSimulation(scenario, fmu_path(dist, robot, 2)) as cosim:
        record = cosim.run(on_step=lambda t, values: rows.append({k: v.copy() for k, v in values.items()}))
        unfed = [n for n, v in cosim.fmu.variables.items() if v.causality == "input" and n not in rows[0]]
        held = cosim.fmu.get(unfed)  # inputs the master leaves at their start values (stop_request)
    inputs = {k: np.array([row[k] for row in rows]) for k in rows[0]}
    inputs.update({k: np.tile(v, (len(rows), 1)) for k, v in held.items()})
    return InputTrace(name, scenario.timing["communication_step_s"], inputs, record.commands)


def read_inputs(path: Path, trace: InputTrace) -> InputTrace:
    """The trace as written to (and rounded in) an `_in.csv`: what any importer will feed."""
    from fmpy.util import read_csv

    table = read_csv(str(path))
    if len(table.dtype.names) == len(trace.inputs) + 1:  # FMI 3: a column per variable
        inputs = {name: table[name].reshape(trace.steps, -1) for name in trace.inputs}
    else:
        inputs = {name: np.column_stack([table[f"{name}[{i + 1}]"] for i in range(values.shape[1])])
                  if values.ndim > 1 and values.shape[1] > 1 else table[name].reshape(-1, 1)
                  for name, values in trace.inputs.items()}
    return InputTrace(trace.scenario, trace.step_size, inputs)


def replay(fmu_file: Path, trace: InputTrace) -> dict[str, np.ndarray]:
    """The FMU's outputs (name -> array, steps + 1 rows) fed the trace from its start values."""
    with PlannerFmu(fmu_file, instance_name="cross_check") as fmu:
        fmu.initialize(0.0)
        outputs = [n for n, v in fmu.variables.items() if v.causality == "output"]
        inputs = fmu.block(list(trace.inputs))
        rows = [fmu.get(outputs)]
        for k in range(trace.steps):
            for name, values in trace.inputs.items():
                inputs.values[name][:] = values[k]
            inputs.write()
            fmu.step(trace.step_size)
            rows.append(fmu.get(outputs))
    return {name: np.array([row[name] for row in rows]) for name in outputs}


def _columns(signals: dict[str, np.ndarray], version: int) -> tuple[list[str], list[list[str]]]:
    """CSV header and per-row cells: FMI 2 one column per scalar, FMI 3 one per variable."""
    header, columns = [], []
    for name, values in signals.items():
        values = values.reshape(len(values), -1)
        if version == 2 and values.shape[1] > 1:
            header += [f"{name}[{i + 1}]" for i in range(values.shape[1])]
            columns += [[_number(x) for x in values[:, i]] for i in range(values.shape[1])]
        else:
            header.append(name)
            columns.append([" ".join(_number(x) for x in row) for row in values])
    return header, [list(cells) for cells in zip(*columns, strict=True)]


def _number(x: float) -> str:
    return repr(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:.{DIGITS}g}"


def write_csv(path: Path, times: np.ndarray, signals: dict[str, np.ndarray], version: int) -> None:
    header, rows = _columns(signals, version)
    lines = [",".join(f'"{name}"' for name in ["time", *header])]  # the rules' Appendix B: every header cell quoted
    lines += [",".join([_number(t), *row]) for t, row in zip(times, rows, strict=True)]
    path.write_text("\n".join(lines) + "\n")


def model_folder(out: Path, version: int, model: str) -> Path:
    return out / "fmus" / f"{version}.0" / "cs" / PLATFORM[version] / TOOL / package_version("grapple") / model


def write_package(out: Path, dist: Path, robots: tuple[str, ...] = ("rig", "space"),
                  traces: dict[str, InputTrace] | None = None) -> list[Path]:
    """Write the cross-check folders of every robot's FMI 2 and FMI 3 FMU (from `traces`, else
    recorded now); returns them."""
    folders = []
    for robot in robots:
        trace = traces[robot] if traces else record_inputs(robot, dist)
        h, n = trace.step_size, trace.steps
        for version in (2, 3):
            fmu_file = fmu_path(dist, robot, version)
            model = f"GrapplePlanner_{robot}"
            folder = model_folder(out, version, model)
            if folder.exists():
                shutil.rmtree(folder)
            folder.mkdir(parents=True)
            shutil.copyfile(fmu_file, folder / f"{model}.fmu")
            inputs_csv = folder / f"{model}_in.csv"
            write_csv(inputs_csv, np.arange(n) * h, trace.inputs, version)
            reference = replay(fmu_file, read_inputs(inputs_csv, trace))
            write_csv(folder / f"{model}_ref.csv", np.arange(n + 1) * h, reference, version)
            (folder / f"{model}_ref.opt").write_text(
                f"StartTime, 0.0\nStopTime, {n * h:.17g}\nStepSize, {h:.17g}\nRelTol, 1e-6\n")
            (folder / "ReadMe.txt").write_text(_readme(model, version, trace))
            folders.append(folder)
    return folders


def _readme(model: str, version: int, trace: InputTrace) -> str:
    return f"""{model} (FMI {version}.0 co-simulation), exported by {TOOL} {package_version("grapple")}

The Grapple capture planner for the {model.split("_")[-1]} robot: a hand-eye camera on the
end-effector and momentum conservation plan a contact-free approach of a free-floating target,
with a joint limiter on top. Inputs: joint angles and rates, base attitude and rate, hand-eye and
global camera samples (a sample counts as new when its sequence number changes). Outputs: joint
rate commands, the phase, faults and diagnostics. The FMU's documentation/index.html lists every
variable.

The inputs ({model}_in.csv) are what the FMU was fed at each communication step of the shipped
scenario "{trace.scenario}" (with every planner parameter at its start value; {trace.steps} steps of {trace.step_size:g} s): row k holds the inputs
at t = k h, set before the step from t to t + h. Discrete inputs (vision_seq, global_seq, the
flags) change only at those rows. {model}_ref.csv holds the outputs at t = k h, row 0 right after
initialization, computed by fmpy driving the FMU from these inputs alone, with every parameter at
its start value.
""" + ("""
FMI 3 arrays are single columns whose cells list the elements separated by spaces.
""" if version == 3 else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path)
    parser.add_argument("--dist", type=Path, default=fmu_folder(), help="where the built FMUs are")
    args = parser.parse_args(argv)
    return package_command(args.out, args.dist)


def package_command(out: Path, dist: Path) -> int:
    """Write the package of the FMUs in `dist` to `out`, printing its folders (build.py --cross-check)."""
    missing = [fmu_path(dist, r, v) for r in SCENARIO_OF_ROBOT for v in (2, 3) if not fmu_path(dist, r, v).is_file()]
    if missing:
        print(f"error: build the FMUs first (python build.py): {missing[0]} is missing", file=sys.stderr)
        return 2
    for folder in write_package(out, dist):
        print(folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
