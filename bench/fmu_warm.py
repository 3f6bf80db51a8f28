"""The planner FMU's step after a control period's pause, cold and warmed by a shadow step, side by side.

What the HIL bridge's `hil.tick_lead_s` is for (docs/hil.md, "Awake at the tick"): between two cycles of
a 100 Hz loop the CPU's caches lose the FMU's code, and its step costs many times what it costs in a
tight loop. The bridge steps a shadow instance (grapple.fmi.planner_io.ShadowStep) just before the
real step. Per robot, in alternating rounds (the machine's noise hits every column alike), the
compiled step (PlannerIo's, as the bridge calls it) of:

1. a tight loop, no pause (the hot figure);
2. after a pause of one period less the lead, cold (hil.tick_lead_s = 0);
3. after the same pause, right after the shadow instance's step (the default);

and the ratio of 3 to 2.

    python bench/fmu_warm.py [--period 0.01] [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fmu_build import builder as build  # noqa: E402
from grapple.fmi.fmu import PlannerFmu  # noqa: E402
from grapple.fmi.planner_io import PlannerIo, ShadowStep  # noqa: E402

STEPS = 200  # per column and round


def step_times_us(io: PlannerIo, h: float, pause_s: float, shadow: ShadowStep | None) -> np.ndarray:
    times = np.empty(STEPS)
    for k in range(STEPS):
        if pause_s:
            time.sleep(pause_s)
        if shadow is not None:
            shadow.step(h)
        began = time.perf_counter()
        io.loop.step(h)
        times[k] = time.perf_counter() - began
    return times * 1e6


def median_of(rounds: list[np.ndarray], q: float) -> float:
    """The median over the rounds of each round's q-th percentile."""
    return statistics.median(float(np.percentile(times, q)) for times in rounds)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--period", type=float, default=0.01, help="the control period (s)")
    parser.add_argument("--lead", type=float, default=5e-4, help="hil.tick_lead_s (s)")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args(argv)
    specs = build.shipped_specs()
    pause = args.period - args.lead
    print(f"planner step (us), p50 / p99 of {STEPS} steps a round, medians of {args.rounds} alternating rounds; "
          f"pause {pause * 1e3:g} ms")
    print(f"{'robot':<7}{'tight loop':>16}{'after the pause':>18}{'after the shadow':>19}{'shadow / cold p50':>19}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("rig", "space"):
            path = build.build_fmu(specs[name], 3, Path(tmp), log=lambda *_: None)
            fmu = PlannerFmu(path, f"{name}_real")
            fmu.initialize()
            io = PlannerIo(fmu)
            shadow = ShadowStep(io, {}, f"{name}_shadow")
            columns: dict[str, list[np.ndarray]] = {"hot": [], "cold": [], "warmed": []}
            try:
                for _ in range(args.rounds):
                    columns["hot"].append(step_times_us(io, args.period, 0.0, None))
                    columns["cold"].append(step_times_us(io, args.period, pause, None))
                    columns["warmed"].append(step_times_us(io, args.period, pause, shadow))
            finally:
                shadow.close()
                fmu.close()

            cells = [f"{median_of(columns[c], 50):.1f} / {median_of(columns[c], 99):.1f}" for c in ("hot", "cold", "warmed")]
            ratios = [float(np.percentile(w, 50) / np.percentile(c, 50)) for w, c in zip(columns["warmed"], columns["cold"],
                                                                                      strict=True)]
            print(f"{name:<7}{cells[0]:>16}{cells[1]:>18}{cells[2]:>19}{statistics.median(ratios):>19.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
