"""Campaign throughput: one fixed 64-run sweep, on the Python kinematic plant and on the compiled one
(kinematic-fmu), each run with 1 and 2 local workers and on a 2-worker Dask LocalCluster (127.0.0.1,
no dashboard), in one session so machine noise hits all alike; and the kinematic plants' real-time
factors against the pybullet rig's on the same scenario.

    python bench/campaign.py

Prints runs per second for each (the 2-worker local and Dask campaigns alternate, three rounds, medians),
the ratios 2 workers / 1 worker (goal >= 1.8 on 2 cores) and Dask / local pool (goal >= 0.9) on the
Python kinematic plant (runs of about half a second: the
executors' own costs show), the same on kinematic-fmu (runs of about 50 ms: a few seconds of
work, so the executors' start-up weighs in), and kinematic-fmu / rig real-time factor (goal >= 10).
"""

from __future__ import annotations

import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from grapple.campaign.runner import run_campaign  # noqa: E402
from grapple.cli.campaign import resolve_base  # noqa: E402
from grapple.cosim.master import CoSimulation  # noqa: E402
from grapple.fmi.fmu import fmu_path  # noqa: E402
from grapple.spec.scenario import load_scenario  # noqa: E402
from grapple.spec.sweep import parse_sweep  # noqa: E402

ROUNDS = 3  # 2-worker local and Dask campaigns, alternating: each figure is the median of its rounds
SWEEP = {"sweep": {"name": "bench", "base": "paper_exp4_moving_target", "seeds_per_point": 4},
         "axes": [{"key": "scenario.plant", "values": ["kinematic"]},
                  {"key": "scenario.duration_s", "values": [30.0]},
                  {"key": "controller.mode", "values": ["pose_only", "velocity_feedback"]},
                  {"key": "target.linear_velocity[1]", "range": [0.0, 0.01], "count": 8}]}  # 2 x 8 x 4 = 64 runs


def throughput(executor: str, workers: int, fmus: dict, plant: str) -> float:
    raw = {**SWEEP, "axes": [{"key": "scenario.plant", "values": [plant]}, *SWEEP["axes"][1:]]}
    sweep = parse_sweep(raw, None, resolve_base)
    out = Path(tempfile.mkdtemp(prefix="grapple-bench-"))
    try:
        result = run_campaign(sweep, out / "c", fmus, workers, executor, figures=False, log=lambda _: None)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    assert result.totals["failed"] == 0, result.totals
    return len(result.rows) / result.wall_time_s


def realtime_factor(plant: str, fmu: Path) -> float:
    scenario = load_scenario(ROOT / "hil_scenarios" / "paper_exp4_moving_target.toml").with_overrides(plant=plant)
    with CoSimulation(scenario, fmu) as cosim:
        s = cosim.run().summary
    return s["sim_time_s"] / s["wall_time_s"]


def main() -> int:
    subprocess.check_call([sys.executable, str(ROOT / "build.py"), "--robot", "rig", "--fmi", "3"], cwd=ROOT,
                          stdout=subprocess.DEVNULL)
    fmu = fmu_path(ROOT / "dist", "rig", 3)
    fmus = {("rig", 3, "planner", None): fmu, ("rig", 3, "plant", None): fmu_path(ROOT / "dist", "rig", 3, "plant")}
    runs = {}
    for plant in ("kinematic", "kinematic-fmu"):
        one = throughput("local", 1, fmus, plant)
        pairs = [(throughput("local", 2, fmus, plant), throughput("dask", 2, fmus, plant)) for _ in range(ROUNDS)]
        runs[plant] = (one, statistics.median(p[0] for p in pairs), statistics.median(p[1] for p in pairs))
    plants = ("kinematic-fmu", "kinematic", "rig")
    samples = [[realtime_factor(plant, fmu) for plant in plants] for _ in range(5)]  # alternating
    rtf = {plant: statistics.median(row[k] for row in samples) for k, plant in enumerate(plants)}
    table = Table(title="campaign throughput (64 runs, paper_exp4_moving_target 30 s)")
    for col in ("figure", "measured", "goal"):
        table.add_column(col)
    for plant, (one, two, dask) in runs.items():
        goals = (">= 1.8", ">= 0.9") if plant == "kinematic" else ("-", "-")
        table.add_row(f"{plant}: runs/s, 1 / 2 local workers / Dask 2 workers", f"{one:.2f} / {two:.2f} / {dask:.2f}", "-")
        table.add_row(f"{plant}: 2 workers / 1 worker", f"{two / one:.2f}", goals[0])
        table.add_row(f"{plant}: Dask / local pool (2 workers)", f"{dask / two:.2f}", goals[1])
    for plant, goal in (("kinematic-fmu", ">= 10"), ("kinematic", "-")):
        table.add_row(f"real-time factor, {plant} / rig", f"{rtf[plant]:.0f} / {rtf['rig']:.0f} = {rtf[plant] / rtf['rig']:.2f}", goal)
    Console().print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
