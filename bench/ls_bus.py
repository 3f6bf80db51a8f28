"""FMI-LS-BUS: what the bus costs a run. The same capture with the planner and the plant FMU exchanging
joint states and commands as FMU variables (the double interface) and as the rig's CAN frames between
network FMUs (scenario.bus = fmi-ls-bus: the direct connection and the bus simulation, each in the plain
and the secoc profile), in the compiled pair loop, runs alternating; each figure is the median of the repeats. The real-time factor counts the
loop and the record made from it (contacts included), as summary.json's wall_time_s does.

    python bench/ls_bus.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from fmu_build.builder import build_fmu, robot_spec  # noqa: E402
from fmu_build.locations import fmu_folder  # noqa: E402
from grapple.cosim.master import CoSimulation  # noqa: E402
from grapple.fmi.fmu import fmu_path  # noqa: E402
from grapple.spec.scenario import load_scenario, parse_scenario  # noqa: E402

SCENARIOS = ("paper_exp3_capture_static", "paper_exp4_moving_target")
INTERFACES = ("double", "direct plain", "direct secoc", "simulated plain", "simulated secoc")
GOAL = 0.5  # the bus run's real-time factor over the double interface's


def scenario_on(name: str, interface: str):
    base = load_scenario(ROOT / "hil_scenarios" / f"{name}.toml").with_overrides(plant="kinematic-fmu", fmi_version=3)
    if interface == "double":
        return base
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.raw.items()}
    raw["scenario"] = {**raw["scenario"], "bus": "fmi-ls-bus"}
    connection, profile = interface.split()
    raw["bus"] = {"connection": connection, "profile": profile}
    return parse_scenario(raw, base.path)


def run_once(scenario, folder: Path) -> tuple[float, float, dict]:
    """(the summary's real-time factor, that of the whole call, the summary)."""
    fmu = fmu_path(folder, scenario.robot, 3, "planner", scenario.bus_terminal)
    start = time.perf_counter()
    with CoSimulation(scenario, fmu) as cosim:
        record = cosim.run()
    whole = time.perf_counter() - start
    s = record.summary
    return s["sim_time_s"] / s["wall_time_s"], s["sim_time_s"] / whole, s


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    folder = fmu_folder()
    for kind in ("planner", "plant"):
        for bus in (None, "can"):
            build_fmu(robot_spec("rig"), 3, folder, kind=kind, bus=bus, log=lambda *_: None)
    console = Console(width=170)
    table = Table(title=f"FMI-LS-BUS against the double interface, median of {args.repeats} alternating runs")
    for column in ("scenario", "interface", "captured", "time to capture (s)", "RTF", "RTF, whole call", "RTF / double",
                   "frames on the bus"):
        table.add_column(column)
    for name in SCENARIOS:
        runs = {i: [] for i in INTERFACES}
        scenarios = {i: scenario_on(name, i) for i in INTERFACES}
        for _ in range(args.repeats):
            for interface in INTERFACES:
                runs[interface].append(run_once(scenarios[interface], folder))
        double = statistics.median(r[0] for r in runs["double"])
        for interface in INTERFACES:
            rtf = statistics.median(r[0] for r in runs[interface])
            whole = statistics.median(r[1] for r in runs[interface])
            s = runs[interface][-1][2]
            ratio = rtf / double
            mark = "" if interface == "double" else (" (goal >= 0.5: met)" if ratio >= GOAL else " (goal >= 0.5: MISSED)")
            table.add_row(name, interface, "yes" if s["captured"] else "no", f"{s['time_to_capture_s']}", f"{rtf:.0f}",
                          f"{whole:.0f}", f"{ratio:.2f}{mark}", str((s.get("bus") or {}).get("frames_logged", "-")))
    console.print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
