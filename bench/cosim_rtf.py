"""Co-simulation speed: the real-time factor of whole runs, and the master's and FMU's share.

For each plant, a scenario runs through the master (FMU through fmpy, sensors, recorder), then the
same plant replays the recorded joint commands on its own (physics and sensors, no FMU, no master).
"kinematic-fmu" is the kinematic plant FMU (dist/GrapplePlant_rig_fmi3.fmu) stepped with the planner
FMU by the compiled pair loop; its contact check (pybullet, from the FMU's truth) counts as the plant's,
and its replay steps the plant FMU from Python (so its ratio exceeds 1: the compiled loop costs less
than a Python loop around the plant alone).
cosim throughput / replay throughput shows what the master and the FMU cost next to the physics.
"back-to-back RTF" is the median of as many runs made one after another with nothing between them,
as a campaign worker makes them (the alternating runs each start with caches the replay has cooled).
"run.mcap / run" is the time writing the run's run.mcap takes (after the run) over the run's own
time, and "RTF with run.mcap" the real-time factor counting both (issue goal: <= 0.10). "bytes floor /
run" is what any writer of the same messages pays before it serialises, frames or indexes one: the
messages' bytes (read back from the file) LZ4-compressed and written to a file, or written as they
are if that is faster, over the run's time.
Runs alternate and each figure is the median of the repeats, so machine noise hits both sides alike.

    python bench/cosim_rtf.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import lz4.frame  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from grapple.cosim.master import CoSimulation  # noqa: E402
from grapple.fmi.fmu import fmu_path  # noqa: E402
from grapple.fmi.fmu_plant import make_any_plant  # noqa: E402
from grapple.records.mcap_record import write_mcap  # noqa: E402
from grapple.spec.plant_names import KINEMATIC_FMU  # noqa: E402
from grapple.spec.scenario import load_scenario  # noqa: E402

CASES = (("rig", "paper_exp3_capture_static", 100.0), ("space", "space_tumbling_target", 30.0),
         ("kinematic", "paper_exp3_capture_static", None),
         # the planner and the plant FMU in the compiled pair loop, on the rig scenarios
         *(("kinematic-fmu", name, 1000.0) for name in ("paper_exp3_capture_static", "paper_exp4_moving_target",
                                                         "corridor_switch_entry")))
RATIO_GOAL = 0.7


def cosim_once(scenario, fmu: Path, floor: bool = False):
    """The run's real-time factor, its record, the time writing its run.mcap takes, and with `floor`
    the bytes floor of that file (else None)."""
    with CoSimulation(scenario, fmu) as cosim:
        record = cosim.run()
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        write_mcap(Path(tmp) / "run.mcap", record)
        mcap_s = time.perf_counter() - start
        floor_s = bytes_floor_s(Path(tmp) / "run.mcap") if floor else None
    return record.summary["sim_time_s"] / record.summary["wall_time_s"], record, mcap_s, floor_s


def bytes_floor_s(path: Path, repeats: int = 9) -> float:
    """The least time writing this MCAP's message bytes can take: LZ4-compressed then written, or
    written as they are (the median of `repeats` of each, the faster of the two)."""
    with open(path, "rb") as f:
        payload = b"".join(message.data for _, _, message in make_reader(f).iter_messages())

    def lz4_then_write() -> None:
        out.write_bytes(lz4.frame.compress(payload))

    def write() -> None:
        out.write_bytes(payload)

    out = path.with_name("floor.bin")
    times = {}
    for way in (lz4_then_write, write):
        times[way] = []
        for _ in range(repeats):
            start = time.perf_counter()
            way()
            times[way].append(time.perf_counter() - start)
    os.remove(out)
    return min(statistics.median(t) for t in times.values())


def replay_once(scenario, commands) -> float:
    """The plant alone, fed the recorded commands: readings, command, advance, as the master does."""
    plant = make_any_plant(scenario.plant, fmu_folder=ROOT / "dist", robot=scenario.robot, version=scenario.fmi_version)
    plant.reset(scenario.plant_config)
    h = scenario.timing["communication_step_s"]
    n = commands.shape[1] - 1
    start = time.perf_counter()
    for row in commands:
        plant.readings()
        plant.command(row[:n], bool(row[n]))
        plant.advance(h)
    wall = time.perf_counter() - start
    plant.close()
    return len(commands) * h / wall


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    subprocess.run([sys.executable, str(ROOT / "build.py")], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    table = Table(title=f"co-simulation speed (median of {args.repeats}, one core)")
    for col in ("plant", "scenario", "sim time (s)", "cosim RTF", "goal", "back-to-back RTF", "us/step", "RTF with run.mcap",
                "run.mcap / run", "goal", "bytes floor / run", "plant-alone RTF", "throughput ratio", "goal",
                "master + FMU (us/step)", "plant (us/step)", "captured"):
        table.add_column(col, justify="right")
    ok = True
    for plant, name, rtf_goal in CASES:
        scenario = load_scenario(ROOT / "hil_scenarios" / f"{name}.toml").with_overrides(plant=plant)
        fmu = fmu_path(ROOT / "dist", scenario.robot, scenario.fmi_version)
        cosim, replay, recording, floors = [], [], [], []
        for _ in range(args.repeats):
            rtf, record, mcap_s, floor_s = cosim_once(scenario, fmu, floor=True)
            cosim.append(rtf)
            recording.append(mcap_s / record.summary["wall_time_s"])
            floors.append(floor_s / record.summary["wall_time_s"])
            replay.append(replay_once(scenario, record.commands))
        rtf, alone, mcap_share = statistics.median(cosim), statistics.median(replay), statistics.median(recording)
        warm = statistics.median(cosim_once(scenario, fmu)[0] for _ in range(args.repeats))  # back to back, as campaign workers run
        ratio = rtf / alone
        ok &= ratio >= RATIO_GOAL and (rtf_goal is None or rtf >= rtf_goal)
        h = scenario.timing["communication_step_s"]
        plant_us, cosim_us = h / alone * 1e6, h / rtf * 1e6  # wall time per communication step
        split = plant != KINEMATIC_FMU  # the compiled loop steps plant and planner together: no split to show
        table.add_row(plant, name, f"{record.summary['sim_time_s']:.1f}", f"{rtf:.0f}",
                      "-" if rtf_goal is None else f">= {rtf_goal:.0f}", f"{warm:.0f}", f"{cosim_us:.1f}", f"{rtf / (1 + mcap_share):.0f}",
                      f"{mcap_share:.2f}", "<= 0.10", f"{statistics.median(floors):.2f}", f"{alone:.0f}", f"{ratio:.2f}",
                      f">= {RATIO_GOAL}", f"{cosim_us - plant_us:.1f}" if split else "-", f"{plant_us:.1f}" if split else "-",
                      "yes" if record.summary["captured"] else "no")
    Console(width=200).print(table)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
