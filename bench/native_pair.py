"""What the planner and plant FMUs cost without a Python master: both rig FMUs' FMI 3 sources linked
into one small C master (FMI3_FUNCTION_PREFIX), stepped name to name through a capture of
paper_exp3_capture_static, against the same pair stepped by Grapple's master in one run.

The C master moves every plant reading to the planner and qd_cmd / close_gripper back, each step, and
stops 2 s after the plant reports the capture; it keeps no records and checks no contacts, so its
figure is the floor that a compiled master loop can reach, and the ratio shows what the Python
master (records, pybullet contact check) costs on top.

    python bench/native_pair.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fmpy import read_model_description  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from fmu_build import builder as build  # noqa: E402
from grapple.cosim.master import CoSimulation  # noqa: E402
from grapple.fmi.fmu_plant import plant_parameters  # noqa: E402
from grapple.spec.scenario import load_scenario  # noqa: E402
from plants.description import describe  # noqa: E402

SCENARIO = "paper_exp3_capture_static"
MASTER = r"""
#define _POSIX_C_SOURCE 199309L /* clock_gettime */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "fmi3FunctionTypes.h"
#define DECLARE(P) \
    fmi3InstantiateCoSimulationTYPE P##fmi3InstantiateCoSimulation; fmi3EnterInitializationModeTYPE P##fmi3EnterInitializationMode; \
    fmi3ExitInitializationModeTYPE P##fmi3ExitInitializationMode; fmi3DoStepTYPE P##fmi3DoStep; \
    fmi3GetFloat64TYPE P##fmi3GetFloat64; fmi3SetFloat64TYPE P##fmi3SetFloat64; fmi3GetBooleanTYPE P##fmi3GetBoolean; \
    fmi3SetBooleanTYPE P##fmi3SetBoolean; fmi3GetInt32TYPE P##fmi3GetInt32; fmi3SetInt32TYPE P##fmi3SetInt32; \
    fmi3FreeInstanceTYPE P##fmi3FreeInstance;
DECLARE(GrapplePlanner_rig_)
DECLARE(GrapplePlant_rig_)
#include "pair.h" /* generated: tokens, value references of the connections, parameter values */

int main(void) {
    fmi3Boolean no = fmi3False, yes = fmi3True, b1, b2, b3, flags[16], captured;
    fmi3Float64 reals[64], last;
    fmi3Int32 ints[8];
    struct timespec t0, t1;
    int k, steps = 0;
    double done = -1.0;
    fmi3Instance planner = GrapplePlanner_rig_fmi3InstantiateCoSimulation("planner", PLANNER_TOKEN, NULL, no, no, no, no, NULL, 0, NULL, NULL, NULL);
    fmi3Instance plant = GrapplePlant_rig_fmi3InstantiateCoSimulation("plant", PLANT_TOKEN, NULL, no, no, no, no, NULL, 0, NULL, NULL, NULL);
    if (!planner || !plant) return 2;
    if (GrapplePlant_rig_fmi3SetFloat64(plant, PARAM_VRS, N_PARAM_VRS, PARAM_VALUES, N_PARAM_VALUES)) return 3;
    if (GrapplePlanner_rig_fmi3EnterInitializationMode(planner, no, 0, 0, no, 0) || GrapplePlanner_rig_fmi3ExitInitializationMode(planner) ||
        GrapplePlant_rig_fmi3EnterInitializationMode(plant, no, 0, 0, no, 0) || GrapplePlant_rig_fmi3ExitInitializationMode(plant)) return 4;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (k = 0; k < MAX_STEPS; k++) {
        double t = k * STEP;
        GrapplePlant_rig_fmi3GetFloat64(plant, READ_REAL_VRS, N_READ_REAL, reals, N_READ_REAL_VALUES);
        GrapplePlanner_rig_fmi3SetFloat64(planner, INPUT_REAL_VRS, N_READ_REAL, reals, N_READ_REAL_VALUES);
        GrapplePlant_rig_fmi3GetBoolean(plant, READ_BOOL_VRS, N_READ_BOOL, flags, N_READ_BOOL);
        GrapplePlanner_rig_fmi3SetBoolean(planner, INPUT_BOOL_VRS, N_READ_BOOL, flags, N_READ_BOOL);
        GrapplePlant_rig_fmi3GetInt32(plant, READ_INT_VRS, N_READ_INT, ints, N_READ_INT);
        GrapplePlanner_rig_fmi3SetInt32(planner, INPUT_INT_VRS, N_READ_INT, ints, N_READ_INT);
        if (GrapplePlanner_rig_fmi3DoStep(planner, t, STEP, yes, &b1, &b2, &b3, &last) > fmi3Warning) return 5;
        GrapplePlanner_rig_fmi3GetFloat64(planner, &CMD_REAL_VR, 1, reals, N_JOINTS);
        GrapplePlant_rig_fmi3SetFloat64(plant, &PLANT_CMD_REAL_VR, 1, reals, N_JOINTS);
        GrapplePlanner_rig_fmi3GetBoolean(planner, &CMD_BOOL_VR, 1, flags, 1);
        GrapplePlant_rig_fmi3SetBoolean(plant, &PLANT_CMD_BOOL_VR, 1, flags, 1);
        if (GrapplePlant_rig_fmi3DoStep(plant, t, STEP, yes, &b1, &b2, &b3, &last) > fmi3Warning) return 6;
        GrapplePlant_rig_fmi3GetBoolean(plant, &CAPTURED_VR, 1, &captured, 1);
        steps = k + 1;
        if (captured && done < 0) done = t;
        if (done >= 0 && t - done >= 2.0) break;
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    printf("%d %.9f %.3f\n", steps, (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec), done);
    return 0;
}
"""


def _header(planner: Path, plant: Path, scenario) -> str:
    """pair.h: the tokens, the connections' value references, the plant's parameters."""
    pmd, tmd = read_model_description(str(planner)), read_model_description(str(plant))
    pv = {v.name: v for v in pmd.modelVariables}
    tv = {v.name: v for v in tmd.modelVariables}
    def size(v):
        return int(v.dimensions[0].start) if v.dimensions else 1
    groups = {"REAL": ("Float64",), "BOOL": ("Boolean",), "INT": ("Int32",)}
    lines = [f'#define PLANNER_TOKEN "{pmd.instantiationToken}"', f'#define PLANT_TOKEN "{tmd.instantiationToken}"']
    for group, types in groups.items():
        names = [n for n, v in tv.items() if v.causality == "output" and n in pv and pv[n].causality == "input"
                 and v.type in types]
        lines += [f"static const fmi3ValueReference READ_{group}_VRS[] = {{{', '.join(str(tv[n].valueReference) for n in names)}}};",
                  f"static const fmi3ValueReference INPUT_{group}_VRS[] = {{{', '.join(str(pv[n].valueReference) for n in names)}}};",
                  f"#define N_READ_{group} {len(names)}", f"#define N_READ_{group}_VALUES {sum(size(tv[n]) for n in names)}"]
    params = {k: v for k, v in plant_parameters(scenario.plant_config, describe("rig").fov_deg).items()
              if k in tv and tv[k].type == "Float64"}
    values = [float(x) for v in params.values() for x in (v if isinstance(v, tuple | list) else (v,))]
    lines += [f"static const fmi3ValueReference PARAM_VRS[] = {{{', '.join(str(tv[k].valueReference) for k in params)}}};",
              f"#define N_PARAM_VRS {len(params)}", f"#define N_PARAM_VALUES {len(values)}",
              f"static const fmi3Float64 PARAM_VALUES[] = {{{', '.join(repr(x) for x in values)}}};",
              f"static const fmi3ValueReference CMD_REAL_VR = {pv['qd_cmd'].valueReference};",
              f"static const fmi3ValueReference PLANT_CMD_REAL_VR = {tv['qd_cmd'].valueReference};",
              f"static const fmi3ValueReference CMD_BOOL_VR = {pv['close_gripper'].valueReference};",
              f"static const fmi3ValueReference PLANT_CMD_BOOL_VR = {tv['close_gripper'].valueReference};",
              f"static const fmi3ValueReference CAPTURED_VR = {tv['captured'].valueReference};",
              f"#define N_JOINTS {size(pv['qd_cmd'])}", f"#define STEP {scenario.timing['communication_step_s']!r}",
              f"#define MAX_STEPS {int(round(scenario.duration_s / scenario.timing['communication_step_s']))}"]
    return "\n".join(lines) + "\n"


def native_master(planner: Path, plant: Path, scenario, work: Path) -> Path:
    """Compile the C master with both FMUs' sources, prefixed."""
    objects = []
    for fmu, prefix in ((planner, "GrapplePlanner_rig_"), (plant, "GrapplePlant_rig_")):
        unpacked = work / prefix
        with zipfile.ZipFile(fmu) as zf:
            zf.extractall(unpacked)
        obj = work / f"{prefix}.o"
        subprocess.run(["gcc", "-std=c99", "-O2", "-c", f"-DFMI3_FUNCTION_PREFIX={prefix}", f"-I{build.FMI_HEADERS}",
                        f"-I{unpacked / 'sources'}", "-o", str(obj), str(unpacked / "sources" / build.UNITY_SOURCE)],
                       check=True)
        objects.append(str(obj))
    (work / "pair.h").write_text(_header(planner, plant, scenario))
    (work / "master.c").write_text(MASTER)
    program = work / "pair"
    subprocess.run(["gcc", "-std=c99", "-O2", f"-I{build.FMI_HEADERS}", f"-I{work}", "-o", str(program),
                    str(work / "master.c"), *objects, "-lm"], check=True)
    return program


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    subprocess.run([sys.executable, str(ROOT / "build.py"), "--robot", "rig", "--fmi", "3"], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL)
    planner, plant = ROOT / "dist" / "GrapplePlanner_rig_fmi3.fmu", ROOT / "dist" / "GrapplePlant_rig_fmi3.fmu"
    scenario = load_scenario(ROOT / "hil_scenarios" / f"{SCENARIO}.toml")
    ours = scenario.with_overrides(plant=f"fmu:{plant}")
    native, python = [], []
    with tempfile.TemporaryDirectory() as tmp:
        program = native_master(planner, plant, scenario, Path(tmp))
        for _ in range(args.repeats):  # alternate, so machine noise hits both alike
            steps, wall, capture = subprocess.run([str(program)], capture_output=True, text=True, check=True).stdout.split()
            native.append(int(steps) * scenario.timing["communication_step_s"] / float(wall))
            with CoSimulation(ours, planner) as cosim:
                s = cosim.run().summary
            python.append(s["sim_time_s"] / s["wall_time_s"])
    table = Table(title=f"the planner and plant FMUs through a capture ({SCENARIO}, median of {args.repeats})")
    for col in ("master", "real-time factor", "captured at (s)", "goal"):
        table.add_column(col, justify="right")
    table.add_row("C master, both FMUs' sources linked", f"{statistics.median(native):.0f}", capture, ">= 1000")
    table.add_row("Grapple's master (records, contact check)", f"{statistics.median(python):.0f}",
                  f"{s['time_to_capture_s']}", ">= 1000")
    table.add_row("ratio C / Grapple", f"{statistics.median(native) / statistics.median(python):.1f}", "", "")
    Console(width=160).print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
