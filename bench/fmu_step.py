"""Benchmark the planner FMU step, side by side in one run.

1. Native: a small C harness calls the generated step function in a loop, per robot.
2. Through fmpy: one control tick (set all inputs, doStep, get all outputs) of the planner FMU,
   divided by the same tick of a trivial FMU with the same variables (built by the same pipeline),
   measured in alternating rounds so that machine noise hits both alike.

    python bench/fmu_step.py            # goals: native <= 2 us (rig), <= 5 us (space); ratio <= 1.3
"""

from __future__ import annotations

import dataclasses
import statistics
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import casadi as ca

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.step import build_step_function  # noqa: E402
from fmu_build import builder as build  # noqa: E402
from grapple.fmi.fmu import PlannerFmu  # noqa: E402
from tests.fmu_sequence import H, input_sequence  # noqa: E402

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "grapple_model.h" /* names grapple_step after the FMU's model identifier, includes its header */
int main(void) {
    static double values[GRAPPLE_N_VALUES], x[GRAPPLE_N_STATE], xn[GRAPPLE_N_STATE];
    casadi_real t = 0.0, h = 0.01; casadi_int iw[64]; casadi_real w[100000];
    const casadi_real *arg[8]; casadi_real *res[8];
    long i, n = 200000; struct timespec a, b;
    for (i = 0; i < GRAPPLE_N_VALUES; i++) values[i] = GRAPPLE_START[i];
    arg[0] = x; arg[1] = values; arg[2] = values + GRAPPLE_PARAMETER_OFFSET; arg[3] = &t; arg[4] = &h;
    res[0] = xn; res[1] = values + GRAPPLE_OUTPUT_OFFSET;
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (i = 0; i < n; i++) {
        values[0] = 0.3 + 1e-7 * (double)(i & 1023); /* q[1] changes: nothing can be hoisted */
        grapple_step(arg, res, iw, w, 0);
        t += h;
    }
    clock_gettime(CLOCK_MONOTONIC, &b);
    printf("%.1f\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / (double)n);
    return 0;
}
"""


def native_step_ns(fmu: Path, work: Path) -> float:
    with zipfile.ZipFile(fmu) as zf:
        zf.extractall(work)
    src = work / "sources"
    (work / "harness.c").write_text(HARNESS)
    exe = work / "harness"
    step_source = next(src.glob("*_step.c"))  # <model identifier>_step.c
    subprocess.run(["gcc", *build.CFLAGS, f"-I{build.FMI_HEADERS}", f"-I{src}", "-o", str(exe), str(work / "harness.c"),
                    str(step_source), "-lm"], check=True)
    return min(float(subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout) for _ in range(3))


def trivial_step(step):
    """Same signature and variables, no work: x' = x, y = 0."""
    x, u, p, t, h = (ca.SX.sym(n, s) for n, s in (("x", step.state.size), ("u", step.inputs.size),
                                                  ("p", step.params.size), ("t", 1), ("h", 1)))
    f = ca.Function("grapple_step", [x, u, p, t, h], [x, ca.SX.zeros(step.outputs.size)],
                    ["x", "u", "p", "t", "h"], ["x_next", "y"])
    return dataclasses.replace(step, function=f)


def tick_seconds(fmu: PlannerFmu, inputs: list[dict], ticks: int) -> float:
    start = time.perf_counter()
    for k in range(ticks):
        fmu.set(inputs[k % len(inputs)])
        fmu.step(H)
        fmu.get()
    return (time.perf_counter() - start) / ticks


def main() -> None:
    specs = build.shipped_specs()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in ("rig", "space"):
            spec = specs[name]
            step = build_step_function(build.load_spec_robot(spec), spec.defaults)
            planner_path = build.build_fmu(spec, 3, tmp / "planner", step=step, log=lambda *_: None)
            trivial_path = build.build_fmu(spec, 3, tmp / "trivial", step=trivial_step(step), log=lambda *_: None)
            native = native_step_ns(planner_path, tmp / f"native_{name}")
            planner, trivial = PlannerFmu(planner_path, "planner"), PlannerFmu(trivial_path, "trivial")
            planner.initialize()
            trivial.initialize()
            inputs = input_sequence(planner.n_joints, 200)
            ratios, p_times, t_times = [], [], []
            for _ in range(7):  # alternate: both see the same machine state
                tp, tt = tick_seconds(planner, inputs, 2000), tick_seconds(trivial, inputs, 2000)
                p_times.append(tp)
                t_times.append(tt)
                ratios.append(tp / tt)
            planner.close()
            trivial.close()
            rows.append((name, native, statistics.median(p_times) * 1e6, statistics.median(t_times) * 1e6,
                         statistics.median(ratios)))
    print(f"{'robot':<7}{'native step (us)':>18}{'fmpy tick planner (us)':>25}{'trivial (us)':>14}{'ratio':>8}")
    for name, native, tp, tt, ratio in rows:
        goal = 2.0 if name == "rig" else 5.0
        print(f"{name:<7}{native / 1000:>14.2f} {'ok' if native / 1000 <= goal else 'SLOW':>3}"
              f"{tp:>25.1f}{tt:>14.1f}{ratio:>8.3f} {'ok' if ratio <= 1.3 else 'SLOW'}")
    print("goals: native <= 2 us (rig), <= 5 us (space); fmpy tick ratio <= 1.3")


if __name__ == "__main__":
    main()
