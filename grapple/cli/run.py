"""`grapple run` and `grapple paper`: one scenario, or the paper's experiments, co-simulated."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from grapple.cli.common import (
    SCENARIOS,
    console,
    ensure_fmu,
    load_named_scenario,
    plant_label,
    refuse_unwritable,
    report_console,
    runs_folder,
)
from grapple.cosim.master import run_and_write
from grapple.records.report import warnings_of
from grapple.records.run_record import FAULTS, PHASES, RunRecord
from grapple.spec.plant_names import KINEMATIC_FMU
from grapple.spec.scenario import ANY_ROBOT_PLANTS, FMU_PLANT, Scenario, ScenarioError, fmu_plant_robot, load_scenario
from grapple.spec.signals import StopOnSignal

PAPER_SCENARIOS = ("paper_exp1_direct", "paper_exp2_tracking_point", "paper_exp3_capture_static",
                   "paper_exp4_moving_target", "space_tumbling_target")


def run_scenario(scenario: Scenario, out_dir: Path, realtime: bool = False, figures: bool = True,
                 show_progress: bool = True, fmu: Path | None = None) -> RunRecord:
    """One scenario with a progress bar (cosim.master.run_and_write); `fmu`: a planner FMU to use
    instead of building the scenario's own."""
    if fmu is None:
        fmu = ensure_fmu(scenario.robot, scenario.fmi_version, bus=scenario.bus_terminal)
        if scenario.plant == KINEMATIC_FMU:
            ensure_fmu(scenario.robot, scenario.fmi_version, "plant", scenario.bus_terminal)  # beside the planner's
    def announce(reason: str) -> None:
        console.print(f"[yellow]{reason}[/]: keeping the record up to here (again to abandon it)")

    # the first Ctrl-C ends the run with its record; a second, until the record is written, abandons it
    with StopOnSignal(announce) as operator, Progress(
            TextColumn(f"[bold]{scenario.name}[/] on {scenario.plant}"), BarColumn(), TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(), console=console, disable=not (show_progress and console.is_terminal),
            transient=True) as bar:  # off the terminal a transient bar leaves only blank lines
        task = bar.add_task("run", total=scenario.duration_s, status="")

        def progress(p) -> None:
            bar.update(task, completed=p.sim_time, status=f"t = {p.sim_time:5.1f} s  {PHASES[p.phase]}")

        record = run_and_write(scenario, fmu, out_dir, progress, stop=lambda: operator.reason, realtime=realtime,
                               figures=figures)
    if show_progress and not console.is_terminal:  # a log gets a line per run instead of a bar
        console.print(f"{scenario.name} on {plant_label(scenario.plant)}: {record.summary['sim_time_s']:.1f} s simulated "
                      f"in {record.summary['wall_time_s']:.2g} s, run folder {out_dir}")
    return record


def interrupted(record: RunRecord, folder: Path) -> bool:
    """Say so when the run was stopped by the operator: its folder holds the record up to the stop."""
    reason = record.summary.get("stop_reason")
    if reason:
        console.print(f"[yellow]interrupted[/] ({reason}) at t = {record.summary['sim_time_s']:.2f} s: the record up "
                      f"to there is in {folder}")
    return bool(reason)


def summary_table(records: list[tuple[RunRecord, Path]]) -> Table:
    table = Table(title="Grapple runs")
    for col in ("scenario", "plant", "mode", "captured", "contact", "t capture (s)", "max offset (mm)", "safe stop",
                "expectations", "RTF"):
        table.add_column(col)
    for record, _ in records:
        s = record.summary
        exp = s["expectations"]
        ok = all(e["ok"] is not False for e in exp.values())
        table.add_row(s["scenario"], plant_label(s["plant"]), s["mode"], "yes" if s["captured"] else "no",
                      "[red]yes[/]" if s["contact_before_capture"] else "no",
                      "-" if s["time_to_capture_s"] is None else f"{s['time_to_capture_s']:.1f}",
                      "-" if s["max_offset_in_entry_m"] is None else f"{1000 * s['max_offset_in_entry_m']:.1f}",
                      f"yes: {FAULTS[s['fault']]}" if s["safe_stop"] else "no",
                      ("[green]met[/]" if ok else "[red]NOT MET[/]") if exp else "-", f"{s['realtime_factor']:.0f}")
    return table


def expectations_met(records) -> bool:
    return all(e["ok"] is not False for r, _ in records for e in r.summary["expectations"].values())


def say_warnings(records: list[tuple[RunRecord, Path]]) -> None:
    """Each run's figures that cross report.md's thresholds, a line each (report.warnings_of)."""
    for record, _ in records:
        for warning in warnings_of(record.summary):
            console.print(f"[yellow]worth a second look:[/] {record.summary['scenario']}: {escape(warning)}")


def cmd_run(args: argparse.Namespace) -> int:
    try:
        scenario = load_named_scenario(args.scenario).with_overrides(args.plant, args.seed, args.fmi,
                                                                     "fmi-ls-bus" if args.bus else None)
    except ScenarioError as exc:
        console.print(f"[red]scenario rejected:[/] {escape(str(exc))}")
        return 2
    out = args.out or runs_folder() / f"{scenario.name}_{plant_label(scenario.plant)}_seed{scenario.seed}"
    if refuse_unwritable(out):
        return 2
    if scenario.hil_faults:  # a co-simulation has no buses to break: say so rather than run as if they acted
        kinds = sorted({f["kind"] for f in scenario.hil_faults})
        console.print(f"[yellow]note:[/] faults {', '.join(kinds)} act on the rig's buses: they are injected in HIL "
                      "rehearsals (grapple rig-emulator / grapple hil), not in this co-simulation")
    try:
        record = run_scenario(scenario, out, realtime=args.realtime, figures=not args.no_figures, fmu=args.fmu)
    except ScenarioError as exc:
        console.print(f"[red]scenario rejected:[/] {escape(str(exc))}")
        return 2
    report_console().print(summary_table([(record, out)]))
    say_warnings([(record, out)])
    console.print(f"run folder: {out}  (summary.json, timeseries.csv, run.mcap, report.md"
                  f"{')' if args.no_figures else ', figures *.png)'}")
    if interrupted(record, out):
        return 130
    return 0 if expectations_met([(record, out)]) else 1


def cmd_paper(args: argparse.Namespace) -> int:
    """The paper's four experiments and the tumbling space target, one after the other."""
    out_root = args.out or runs_folder() / "paper"
    if refuse_unwritable(out_root):
        return 2
    records = []
    for name in PAPER_SCENARIOS:
        scenario = load_scenario(SCENARIOS / f"{name}.toml")
        if args.plant and args.plant.startswith(FMU_PLANT):
            if fmu_plant_robot(args.plant) not in (None, scenario.robot):
                continue  # a plant FMU of the other robot
        elif args.plant and args.plant not in (*ANY_ROBOT_PLANTS, scenario.plant):
            continue  # a pybullet plant models one robot only
        scenario = scenario.with_overrides(plant=args.plant)
        folder = out_root / scenario.name
        records.append((run_scenario(scenario, folder, figures=not args.no_figures), folder))
        if records[-1][0].summary["stop_reason"]:
            break  # the operator stopped this run: the ones after it do not start
    report_console().print(summary_table(records))
    say_warnings(records)
    if records and interrupted(*records[-1]):
        return 130
    console.print(f"figures: {out_root}/<scenario>/path_xy.png, attitudes.png, overview.png; reports: report.md")
    return 0 if expectations_met(records) else 1
