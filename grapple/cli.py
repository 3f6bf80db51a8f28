"""The `grapple` command: build the FMUs, validate and run scenarios, run the paper's experiments."""

from __future__ import annotations

import argparse
import errno
import faulthandler
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from bus_adapters.can_link import KeyFileError, load_or_create_key
from bus_adapters.can_protocol import ProfileMismatch
from fmu_build.locations import CHECKOUT, PACKAGES, built_fmu, fmu_cache, fmu_folder, fmu_path
from grapple.cosim.master import CoSimulation
from grapple.fmi.fmu import parameter_problems
from grapple.records.run_folder import RunFolderBusy, run_folder_lock, unwritable, write_run
from grapple.records.run_record import FAULTS, PHASES, RunRecord
from grapple.spec.plant_names import KINEMATIC_FMU, plant_choices
from grapple.spec.scenario import ANY_ROBOT_PLANTS, FMU_PLANT, Problems, Scenario, ScenarioError, fmu_plant_robot, load_scenario
from grapple.spec.signals import RunAbandoned, StopOnSignal
from plants.models.catalog import split_ref

DIST = fmu_folder()  # dist/ in a checkout, else the user's cache (fmu_build/locations.py)
SCENARIOS = PACKAGES / "hil_scenarios"
PAPER_SCENARIOS = ("paper_exp1_direct", "paper_exp2_tracking_point", "paper_exp3_capture_static",
                   "paper_exp4_moving_target", "space_tumbling_target")
EXIT_UNWRITABLE = 4  # the records could not be written (a full disk, a read-only folder)
UNWRITABLE = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.ELOOP)
PLANT_HELP = ", ".join(plant_choices()) + " or fmu:PATH (a plant FMU)"
console = Console(stderr=True, soft_wrap=True)  # messages stay one line, greppable


def build_fmus(args: list[str]) -> int:
    """`grapple build ...` is `python -m fmu_build ...` (`python build.py ...` in a checkout)."""
    return subprocess.call([sys.executable, "-m", "fmu_build", *args], env=os.environ | {"GRAPPLE_BUILD_COMMAND": "grapple build"})


def runs_folder() -> Path:
    """Where run folders go unless --out says otherwise: ./runs of the current folder."""
    return Path.cwd() / "runs"


def refuse_unwritable(out: Path) -> bool:
    """Say so, in one line, when the outputs at `out` cannot be written: before anything runs."""
    problem = unwritable(out)
    if problem:
        console.print(f"[red]cannot write the outputs:[/] {problem}")
    return problem is not None


def plant_label(plant: str) -> str:
    """A plant's name for folder names: fmu:/any/path/Name.fmu is fmu-Name."""
    return f"fmu-{Path(plant[len(FMU_PLANT):]).stem}" if plant.startswith(FMU_PLANT) else plant


def ensure_fmu(robot: str, version: int, kind: str = "planner") -> Path:
    """The FMU a scenario needs (the planner's, or kind="plant" the kinematic plant's): checked in this
    process against the hash of its sources (no CasADi, no subprocess), and built here, saying so,
    only when it is missing or its sources changed."""
    path = built_fmu(robot, version, kind, DIST)
    if path is not None:
        return path
    from controller.robot_model import RobotModelError
    from fmu_build.builder import BuildError, build_fmu, robot_spec

    target = fmu_path(DIST, robot, version, kind)
    console.print(f"building {target.name} into {DIST} (first use, or its sources changed: up to a minute or two)")
    try:
        return build_fmu(robot_spec(robot), version, DIST, kind=kind, log=lambda *_: None)
    except (BuildError, RobotModelError, OSError) as exc:
        raise SystemExit(f"building {target.name} failed: {exc}") from None


def resolve_scenario(name: str) -> Path:
    """A scenario by path, or by name in hil_scenarios/."""
    path = Path(name)
    if path.is_file():
        return path
    candidate = SCENARIOS / (name if name.endswith(".toml") else f"{name}.toml")
    return candidate if candidate.is_file() else path


def shipped_scenarios() -> str:
    return ", ".join(sorted(p.stem for p in SCENARIOS.glob("*.toml")))


def load_named_scenario(name: str) -> Scenario:
    """A scenario by path or shipped name; an unknown one lists the shipped scenarios."""
    path = resolve_scenario(name)
    if not path.is_file():
        raise ScenarioError(f"{name}: no such scenario file (shipped scenarios: {shipped_scenarios()})")
    return load_scenario(path)


def check_parameters(scenario: Scenario, fmu: Path) -> None:
    """The scenario's parameters against the FMU's, as a run checks them: ScenarioError names every bad one."""
    problems = Problems(parameter_problems(fmu, scenario.fmu_parameters(), scenario.duration_s))
    problems.raise_any(f"{scenario.path.name}: " if scenario.path else "")


def run_scenario(scenario: Scenario, out_dir: Path, realtime: bool = False, figures: bool = True,
                 show_progress: bool = True, fmu: Path | None = None) -> RunRecord:
    """Run one scenario with a progress bar and write its run folder (holding its lock throughout);
    `fmu`: a planner FMU to use instead of building the scenario's own."""
    if fmu is None:
        fmu = ensure_fmu(scenario.robot, scenario.fmi_version)
        if scenario.plant == KINEMATIC_FMU:
            ensure_fmu(scenario.robot, scenario.fmi_version, "plant")  # beside the planner's
    def announce(reason: str) -> None:
        console.print(f"[yellow]{reason}[/]: keeping the record up to here (again to abandon it)")

    # the first Ctrl-C ends the run with its record; a second, until the record is written, abandons it
    with StopOnSignal(announce) as operator, run_folder_lock(out_dir), CoSimulation(scenario, fmu) as cosim, Progress(
            TextColumn(f"[bold]{scenario.name}[/] on {scenario.plant}"), BarColumn(), TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(), console=console, disable=not (show_progress and console.is_terminal),
            transient=True) as bar:  # off the terminal a transient bar leaves only blank lines
        task = bar.add_task("run", total=scenario.duration_s, status="")

        def progress(p) -> None:
            bar.update(task, completed=p.sim_time, status=f"t = {p.sim_time:5.1f} s  {PHASES[p.phase]}")

        record = cosim.run(progress=progress, realtime=realtime or None, stop=lambda: operator.reason)
        write_run(record, out_dir, figures=figures)
    if show_progress and not console.is_terminal:  # a log gets a line per run instead of a bar
        console.print(f"{scenario.name} on {plant_label(scenario.plant)}: {record.summary['sim_time_s']:.1f} s simulated "
                      f"in {record.summary['wall_time_s']:.1f} s, run folder {out_dir}")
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
                      f"{1000 * s['max_offset_in_entry_m']:.1f}", f"yes: {FAULTS[s['fault']]}" if s["safe_stop"] else "no",
                      ("[green]met[/]" if ok else "[red]NOT MET[/]") if exp else "-", f"{s['realtime_factor']:.0f}")
    return table


def report_console() -> Console:
    """Tables on stdout: the terminal's width, or wide enough when piped to a file."""
    return Console() if sys.stdout.isatty() else Console(width=160)


def _expectations_met(records) -> bool:
    return all(e["ok"] is not False for r, _ in records for e in r.summary["expectations"].values())


def cmd_run(args: argparse.Namespace) -> int:
    try:
        scenario = load_named_scenario(args.scenario).with_overrides(args.plant, args.seed, args.fmi)
    except ScenarioError as exc:
        console.print(f"[red]scenario rejected:[/] {exc}")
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
        console.print(f"[red]scenario rejected:[/] {exc}")
        return 2
    report_console().print(summary_table([(record, out)]))
    console.print(f"run folder: {out}  (summary.json, timeseries.csv, run.mcap, report.md"
                  f"{')' if args.no_figures else ', figures *.png)'}")
    if interrupted(record, out):
        return 130
    return 0 if _expectations_met([(record, out)]) else 1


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
    if records and interrupted(*records[-1]):
        return 130
    console.print(f"figures: {out_root}/<scenario>/path_xy.png, attitudes.png, overview.png; reports: report.md")
    return 0 if _expectations_met(records) else 1


def _resolve_base(name: str, relative_to: Path) -> Path:
    """A sweep's base scenario: a path relative to the sweep file, or a name in hil_scenarios/."""
    candidate = relative_to / name
    return candidate if candidate.is_file() else resolve_scenario(name)


def load_campaign(args: argparse.Namespace):
    """The sweep of `grapple campaign`: a sweep file, or a scenario name or file run over --seeds."""
    from grapple.spec.sweep import Axis, is_sweep_file, load_sweep, parse_sweep

    path = resolve_scenario(args.scenario)
    if is_sweep_file(path):
        sweep = load_sweep(path, _resolve_base)
    else:
        if not path.is_file():
            raise ScenarioError(f"{args.scenario}: no such scenario or sweep file (shipped scenarios: "
                                f"{shipped_scenarios()})")
        sweep = parse_sweep({"sweep": {"name": f"{path.stem}_seeds", "base": str(path.resolve()),
                                       "seed": args.first_seed, "seeds_per_point": args.seeds}}, None, _resolve_base)
    if args.plant:  # the plant as a one-value axis: every run on it
        sweep.axes = [a for a in sweep.axes if a.key != "scenario.plant"] + [Axis("scenario.plant", (args.plant,))]
        sweep.scenario(sweep.runs()[0])  # the plant must model the base scenario's robot (else ScenarioError)
    return sweep


def cmd_campaign(args: argparse.Namespace) -> int:
    """A sweep (or one scenario over seeds) on every core or a Dask cluster: the campaign folder holds
    campaign.parquet / campaign.csv (one row per run), campaign.json (totals), rates.png,
    outcomes.png and report.md (the worst runs, each with the command that reruns it alone)."""
    from grapple.campaign.runner import CampaignError, fmus_needed, run_campaign

    try:
        sweep = load_campaign(args)
    except ScenarioError as exc:
        console.print(f"[red]sweep rejected:[/] {escape(str(exc))}")
        return 2
    runs = sweep.run_count()
    if args.run is not None:
        return _rerun_one(sweep, args)
    if runs > args.max_runs and not args.yes:
        console.print(f"[red]sweep rejected:[/] {runs} runs is more than --max-runs {args.max_runs}; "
                      "pass --yes to run them anyway")
        return 2
    out = args.out or runs_folder() / f"campaign_{sweep.name}"
    if refuse_unwritable(out):
        return 2
    fmus = {key: ensure_fmu(*key) for key in fmus_needed(sweep)}
    unknown = _unknown_parameters(sweep, fmus)
    if unknown:
        console.print(f"[red]sweep rejected:[/] {unknown}")
        return 2
    try:
        check_parameters(sweep.base, next(path for (_, _, kind), path in fmus.items() if kind == "planner"))
    except ScenarioError as exc:
        console.print(f"[red]sweep rejected:[/] base scenario {escape(str(exc))}")
        return 2
    workers = args.workers or os.cpu_count() or 1
    executor = "dask" if (args.dask or args.scheduler) else "local"
    captured = done = 0
    with Progress(TextColumn(f"[bold]campaign {sweep.name}[/]"), BarColumn(),
                  TextColumn("{task.completed}/{task.total} runs, {task.fields[status]}"), TimeElapsedColumn(),
                  TextColumn("left"), TimeRemainingColumn(), console=console) as bar:
        task = bar.add_task("campaign", total=runs, status="")

        def on_result(result: dict) -> None:
            nonlocal captured, done
            done += 1
            captured += bool(result["summary"] and result["summary"]["captured"])
            bar.update(task, advance=1, status=f"{captured} captured")

        try:
            result = run_campaign(sweep, out, fmus, workers, executor, args.scheduler, args.resume,
                                  dashboard=args.dashboard, on_result=on_result, log=console.print,
                                  figures=not args.no_figures)
        except CampaignError as exc:
            console.print(f"[red]campaign refused:[/] {exc}")
            return 2
        except OSError as exc:  # a scheduler that cannot be reached
            console.print(f"[red]campaign: cannot reach the Dask scheduler {args.scheduler}: {exc}[/]")
            return 3
    total = result.totals
    report_console().print(campaign_table(sweep, result.rows, total))
    if result.interrupted:
        console.print(f"[yellow]interrupted[/]: {total['runs']} of {total['planned_runs']} runs done, their table is in "
                      f"{out}; `--resume` with the same --out runs the rest")
        return 130
    console.print(f"campaign folder: {out} ({', '.join(p.name for p in result.files)}); "
                  f"{total['runs']} runs in {result.wall_time_s:.1f} s on {workers} {executor} worker(s)")
    bad = total["expectation_failures"] + total["failed"]
    if bad:
        console.print(f"[red]{total['expectation_failures']} run(s) did not meet \\[expect], {total['failed']} failed[/]")
    return 1 if bad else 0


def _unknown_parameters(sweep, fmus: dict) -> str | None:
    """An FMU parameter axis that the FMU does not have, named; None if all exist."""
    from fmpy import read_model_description

    for (_, _, kind), path in fmus.items():
        if kind != "planner":
            continue
        names = {v.name.split("[")[0] for v in read_model_description(str(path)).modelVariables
                 if v.causality == "parameter"}
        for axis in sweep.axes:
            parts = axis.key.split(".")
            if parts[:2] == ["controller", "parameters"] and parts[2].split("[")[0] not in names:
                return f"{axis.key}: {path.name} has no parameter {parts[2].split('[')[0]!r}"
    return None


def _rerun_one(sweep, args: argparse.Namespace) -> int:
    """--run INDEX: one run of the campaign alone, with its full run folder and figures."""
    runs = sweep.runs()
    if not 0 <= args.run < len(runs):
        console.print(f"[red]--run {args.run}: the campaign has runs 0 to {len(runs) - 1}[/]")
        return 2
    spec = runs[args.run]
    scenario = sweep.scenario(spec)
    out = args.out or runs_folder() / f"campaign_{sweep.name}_run{spec.index}"
    if refuse_unwritable(out):
        return 2
    console.print(f"run {spec.index}: " + ", ".join(f"{k} = {v}" for k, v in spec.point.items()) + f", seed {spec.seed}")
    record = run_scenario(scenario, out)
    report_console().print(summary_table([(record, out)]))
    console.print(f"run folder: {out}")
    if interrupted(record, out):
        return 130
    return 0 if _expectations_met([(record, out)]) else 1


def campaign_table(sweep, rows: list[dict], total: dict) -> Table:
    done = [r for r in rows if r["error"] is None]
    times = np.array([r["time_to_capture_s"] for r in done if r["time_to_capture_s"] is not None])
    offsets = np.array([r["max_offset_in_entry_m"] for r in done if r["max_offset_in_entry_m"] is not None]) * 1000
    clear = np.array([r["min_clearance_before_capture_m"] for r in done
                      if r["min_clearance_before_capture_m"] is not None]) * 1000
    n = total["runs"]
    table = Table(title=f"campaign: {sweep.name} ({sweep.base.name}), {n} runs")
    table.add_column("quantity")
    table.add_column("value", justify="right")

    def spread(x: np.ndarray, unit: str) -> str:
        return f"{x.mean():.2f} {unit} (min {x.min():.2f}, max {x.max():.2f})" if x.size else "-"

    table.add_row("captured", f"{total['captured']} / {n}")
    table.add_row("contact before capture", f"{total['contacts_before_capture']} / {n}")
    table.add_row("HOLD without capture", f"{total['hold_without_capture']} / {n}")
    table.add_row("safe stop", f"{total['safe_stops']} / {n}")
    table.add_row("failed (error)", f"{total['failed']} / {n}")
    table.add_row("expectations not met", f"{total['expectation_failures']} / {n}")
    table.add_row("time to capture", spread(times, "s"))
    table.add_row("max offset in the entry", spread(offsets, "mm"))
    table.add_row("min clearance before capture", spread(clear, "mm"))
    return table


def cmd_envelope(args: argparse.Namespace) -> int:
    """Every campaigns/envelope_*.toml sweep, then docs/envelope.md (the envelope table)."""
    from grapple.campaign.envelope import corridor_width, envelope_markdown, envelope_sweeps, possible_verdicts
    from grapple.campaign.runner import CampaignError, fmus_needed, run_campaign

    try:
        sweeps = envelope_sweeps(args.campaigns, _resolve_base)
    except ScenarioError as exc:
        console.print(f"[red]sweep rejected:[/] {escape(str(exc))}")
        return 2
    if not sweeps:
        console.print(f"[red]no envelope_*.toml sweeps in {args.campaigns}[/]")
        return 2
    out_root = args.out or runs_folder() / "envelope"
    if refuse_unwritable(out_root) or refuse_unwritable(args.doc):
        return 2
    workers = args.workers or os.cpu_count() or 1
    results = []
    for sweep in sweeps:
        fmus = {key: ensure_fmu(*key) for key in fmus_needed(sweep)}
        with Progress(TextColumn(f"[bold]{sweep.name}[/]"), BarColumn(), TextColumn("{task.completed}/{task.total} runs"),
                      TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(), console=console) as bar:
            task = bar.add_task("envelope", total=sweep.run_count())
            try:
                result = run_campaign(sweep, out_root / sweep.name, fmus, workers, resume=args.resume,
                                      on_result=lambda _, task=task: bar.update(task, advance=1), log=console.print)
            except CampaignError as exc:
                console.print(f"[red]campaign refused:[/] {exc}")
                return 2
        fmu = fmus[(sweep.base.robot, sweep.base.fmi_version, "planner")]
        with Progress(TextColumn(f"[bold]{sweep.name}[/] reach check"), BarColumn(),
                      TextColumn("{task.completed}/{task.total} questions"), TimeElapsedColumn(), console=console) as bar:
            task = bar.add_task("reach", total=None)
            verdicts = possible_verdicts(sweep, fmu, workers, on_judged=lambda done, total, task=task: bar.update(
                task, completed=done, total=total))
        results.append((sweep, result.rows, verdicts, corridor_width(sweep, fmu)))
    args.doc.parent.mkdir(parents=True, exist_ok=True)
    args.doc.write_text(envelope_markdown(results, "grapple envelope"))
    console.print(f"envelope table: {args.doc}; campaign folders under {out_root}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """Feed a run.mcap's recorded FMU inputs to a fresh instance of its FMU and compare the outputs."""
    from grapple.records.replay import ReplayError, locate_fmu, read_record, replay

    search = [DIST, *sorted(fmu_cache().glob("*"))]
    try:
        recorded = read_record(args.record)
        fmu, same = locate_fmu(recorded, args.fmu, search)
        if not same:
            console.print(f"[yellow]note:[/] {fmu.name} is not the FMU the run was recorded with (another sha256): "
                          "differences show how the two FMUs differ")
        steps, divergence = replay(recorded, fmu)
    except ReplayError as exc:
        console.print(f"[red]cannot replay:[/] {exc}")
        return 2
    if divergence is None:
        console.print(f"replayed {steps} steps on {fmu}: every output identical to the record")
        return 0
    d = divergence
    console.print(f"[red]diverged[/] at step {d.step} (t = {d.time:.3f} s): {d.variable} recorded {d.recorded!r}, "
                  f"replayed {d.replayed!r}")
    return 1


def cmd_export_can(args: argparse.Namespace) -> int:
    from grapple.export.can_export import export_can
    from grapple.records.replay import ReplayError

    out = args.out or args.record.with_name(f"can.{args.format}")
    if refuse_unwritable(out):
        return 2
    try:
        count = export_can(args.record, out, args.format)
    except ReplayError as exc:
        console.print(f"[red]cannot export:[/] {exc}")
        return 2
    console.print(f"{count} CAN frames written to {out} ({args.format.upper()})")
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    code = 0
    for name in args.scenarios:
        try:
            s = load_named_scenario(name)
            check_parameters(s, ensure_fmu(s.robot, s.fmi_version))  # what `run` would check
            table = split_ref(s.robot)[0]
            robot = s.robot_name if table is None else f"{s.robot_name} ({table})"
            console.print(f"[green]ok[/] {name}: {s.name} ({s.plant} plant, {robot} robot, {s.duration_s:g} s)")
        except ScenarioError as exc:
            console.print(f"[red]rejected[/] {exc}")
            code = 2
    return code


def _zenoh_config(args: argparse.Namespace, listen_port: int, peer_port: int, role: str, prefix: str):
    """--zenoh-config FILE (taken as it is), else --zenoh-router ENDPOINT (client mode), else loopback
    peer mode; the last two authenticate with credentials derived from the rig key."""
    from bus_adapters import zenoh_topics as zt
    from bus_adapters.can_link import default_key_path

    if args.zenoh_config is not None:
        config = zt.load_config(args.zenoh_config, None)
        if not zt.check_credentials(config, args.zenoh_config):
            console.print(f"[yellow]warning:[/] {args.zenoh_config} sets no Zenoh authentication: any process that "
                          "reaches these endpoints can publish on the rig's keys")
        return config
    key_path = args.can_key or default_key_path()
    auth = zt.rig_auth(load_or_create_key(key_path, create=role == zt.RIG_USER), role, key_path.parent)
    if args.zenoh_router:
        return zt.router_config(args.zenoh_router, listen_port, auth)
    return zt.loopback_config(listen_port, (peer_port,), auth=auth, prefix=prefix)


def _pin_to_cpu(cpu: int | None) -> None:
    """Pin this process to one CPU (--cpu), as a rig's control computer would."""
    if cpu is None:
        return
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise ValueError(f"--cpu {cpu}: this process may run on CPUs {allowed} only")
    os.sched_setaffinity(0, {cpu})


def _hil_setup(args: argparse.Namespace, own_port: str, peer_port: str, role: str):
    """The scenario, the CPU pin and the Zenoh config of an HIL process: (scenario, config), or the exit
    code 2 after saying what is wrong with the input."""
    try:
        scenario = load_named_scenario(args.scenario)
    except ScenarioError as exc:
        console.print(f"[red]scenario rejected:[/] {exc}")
        return 2
    try:
        _pin_to_cpu(args.cpu)
        return scenario, _zenoh_config(args, scenario.hil[own_port], scenario.hil[peer_port], role,
                                       scenario.hil["zenoh_prefix"])
    except (ValueError, PermissionError) as exc:
        console.print(f"[red]{exc}[/]")
        return 2


def cmd_rig_emulator(args: argparse.Namespace) -> int:
    from bus_adapters.can_transport import emulator_bus_config
    from grapple.fmi.fmu_plant import PlantFmuError
    from grapple.hil.rig_emulator import run_emulator

    setup = _hil_setup(args, "zenoh_emulator_port", "zenoh_bridge_port", "grapple-rig")
    if isinstance(setup, int):
        return setup
    scenario, zenoh_config = setup
    out = args.out or runs_folder() / f"{scenario.name}_emulator"
    if refuse_unwritable(out):
        return 2
    try:
        final = run_emulator(scenario, emulator_bus_config(args.can_interface, args.can_channel, args.can_key), zenoh_config, out,
                             serve_can=args.can_interface is None, log=console.print)
    except KeyFileError as exc:
        console.print(f"[red]rig emulator: {escape(str(exc))}[/]")
        return 2
    except OSError as exc:  # a CAN channel or port that cannot be opened or served
        if exc.errno in UNWRITABLE:
            raise  # the records' folder: main says which file and why
        console.print(f"[red]rig emulator: {escape(str(exc))}[/]")
        return 3
    except PlantFmuError as exc:  # scenario.plant = "fmu:PATH" that breaks the plant contract
        console.print(f"[red]scenario rejected:[/] scenario.plant: {exc}")
        return 2
    return 0 if final["started"] or final["stopped_by_signal"] else 3  # 3: no bridge ever enabled the drives


def cmd_rig_key(args: argparse.Namespace) -> int:
    """Provision the rig key on the rig: create it when missing (mode 600, in a folder of mode 700)."""
    from bus_adapters.can_link import default_key_path

    path = args.key or default_key_path()
    existed = path.exists()
    try:
        load_or_create_key(path, create=True)
    except KeyFileError as exc:
        console.print(f"[red]rig key: {escape(str(exc))}[/]")
        return 2
    console.print(f"rig key: {path} ({'exists' if existed else 'created'}, mode 600); copy it to the bridge computer "
                  "over an authenticated channel (scp), mode 600 there too")
    return 0


def cmd_hil(args: argparse.Namespace) -> int:
    from bus_adapters.can_transport import bridge_bus_config
    from grapple.hil.bridge import run_bridge

    setup = _hil_setup(args, "zenoh_bridge_port", "zenoh_emulator_port", "grapple-bridge")
    if isinstance(setup, int):
        return setup
    scenario, zenoh_config = setup
    hil = scenario.hil
    out = args.out or runs_folder() / f"{scenario.name}_hil"
    if refuse_unwritable(out):
        return 2
    fmu = ensure_fmu(scenario.robot, scenario.fmi_version)
    # a slow refresh: the bar's thread shares the GIL with a 100 Hz loop
    with Progress(TextColumn(f"[bold]HIL {scenario.name}[/]"), BarColumn(), TextColumn("{task.fields[status]}"),
                  TimeElapsedColumn(), console=console, refresh_per_second=2, transient=True,
                  disable=not console.is_terminal) as bar:
        task = bar.add_task("hil", total=scenario.duration_s, status="waiting for the rig")

        def progress(t: float, phase: int, stop_reason: str | None) -> None:
            bar.update(task, completed=t, status=f"t = {t:5.1f} s  {PHASES[phase]}"
                       + (f"  (stop: {stop_reason})" if stop_reason else ""))

        try:
            can_config = bridge_bus_config(args.can_interface, args.can_channel, hil["can_remote_port"], args.can_key,
                                           hil["can_profile"])
            summary = run_bridge(scenario, fmu, can_config,
                                 zenoh_config, out, log=console.print, progress=progress)
        except ConnectionError as exc:  # no rig on the bus: nothing ran, nothing is written
            console.print(f"[red]HIL bridge: {escape(str(exc))}[/]")
            return 3
        except (KeyFileError, ProfileMismatch) as exc:  # the bridge's own set-up: mended by the user, not by waiting
            console.print(f"[red]HIL bridge: {escape(str(exc))}[/]")
            return 2
        except ScenarioError as exc:
            console.print(f"[red]scenario rejected:[/] {escape(str(exc))}")
            return 2
    t = summary["timing"]
    console.print(f"HIL: captured {summary['captured']}, contact {summary['contact_before_capture']}, "
                  f"safe stop {summary['safe_stop']} (fault {FAULTS[summary['fault']]}; {summary['stop_reason'] or 'no stop request'}); "
                  f"latency p50/p99 {t['pose_to_command_latency_p50_ms']}/{t['pose_to_command_latency_p99_ms']} ms, "
                  f"jitter p99 {t['period_jitter_p99_ms']} ms, deadline misses {t['deadline_misses']}; run folder {out}")
    return 0 if all(e["ok"] is not False for e in summary["expectations"].values()) else 1


def _folder(text: str) -> Path:
    """An --out folder: new, or an existing folder (not a file)."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} exists and is not a folder")
    return path


def _plant(text: str) -> str:
    """A plant name, or fmu:PATH with PATH made absolute here (a scenario resolves it from its own folder)."""
    if text.startswith(FMU_PLANT):
        return FMU_PLANT + str(Path(text[len(FMU_PLANT):]).expanduser().resolve())
    if text not in plant_choices():
        raise argparse.ArgumentTypeError(f"{text!r}: choose one of {', '.join(plant_choices())} or fmu:PATH")
    return text


def _fmu_file(text: str) -> Path:
    path = Path(text).expanduser().resolve()
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: no such FMU file")
    return path


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _transport_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario file, or a name in hil_scenarios/")
    parser.add_argument("--can-key", type=Path, help="the rig key file of the CAN link (default: $GRAPPLE_RIG_KEY, "
                        "else ~/.config/grapple/rig.key; the emulator or `grapple rig-key` creates it, mode 600; the bridge never does)")
    parser.add_argument("--can-interface", help="python-can interface (socketcan, virtual, ...); "
                        "default: the cross-process loopback transport")
    parser.add_argument("--can-channel", help="python-can channel (vcan0, tcp://127.0.0.1:54701 for the link, ...)")
    parser.add_argument("--zenoh-config", type=Path, help="Zenoh config file (JSON5); default: loopback peer mode")
    parser.add_argument("--zenoh-router", help="connect as a client to this Zenoh router (e.g. tcp/127.0.0.1:7447)")
    parser.add_argument("--out", type=_folder, help="run folder (default runs/<scenario>_hil for the bridge, "
                        "runs/<scenario>_emulator for the emulator)")
    parser.add_argument("--cpu", type=int, help="pin the process to this CPU (Linux; default: not pinned); keeps the emulator and the "
                        "bridge from preempting each other on a small machine")


def cmd_ssp(args: argparse.Namespace) -> int:
    from grapple.export.ssp import SspError, plant_fmu_of, write_ssp

    try:
        scenario = load_named_scenario(args.scenario).with_overrides(args.plant, None, args.fmi)
    except ScenarioError as exc:
        console.print(f"[red]scenario rejected:[/] {exc}")
        return 2
    if refuse_unwritable(args.out):
        return 2
    version = scenario.fmi_version
    if not scenario.plant.startswith(FMU_PLANT):
        if scenario.plant != "kinematic":
            console.print(f"[yellow]note:[/] the {scenario.plant} plant (pybullet) has no FMU: the package carries the "
                          f"kinematic plant FMU of the {scenario.robot_name} robot")
        ensure_fmu(scenario.robot, version, kind="plant")
    try:
        out = write_ssp(scenario, ensure_fmu(scenario.robot, version), plant_fmu_of(scenario, DIST, version), args.out)
    except SspError as exc:
        console.print(f"[red]cannot export:[/] {exc}")
        return 2
    console.print(f"SSP package: {out} (SystemStructure.ssd; resources/: the planner and plant FMUs, planner.ssv, plant.ssv)")
    return 0


def main(argv: list[str] | None = None) -> int:
    faulthandler.register(signal.SIGUSR1)  # `kill -USR1 PID` prints every thread's stack: for a stuck rig day
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["build"]:
        return build_fmus(argv[1:])
    parser = argparse.ArgumentParser(prog="grapple", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("build", help="build the planner and plant FMUs (same options as python build.py)")
    run = sub.add_parser("run", help="run one scenario and write its run folder")
    run.add_argument("scenario", help="scenario file, or a name in hil_scenarios/")
    run.add_argument("--plant", type=_plant, help="override the scenario's plant: " + PLANT_HELP)
    run.add_argument("--seed", type=int, help="override the scenario's seed")
    run.add_argument("--fmi", type=int, choices=(2, 3), help="override the scenario's FMI version")
    run.add_argument("--out", type=_folder, help="run folder (default runs/<scenario>_<plant>_seed<N>)")
    run.add_argument("--fmu", type=_fmu_file, help="the planner FMU to run (default: the scenario robot's, built on first "
                     "use; with kinematic-fmu the plant FMU is taken from beside it)")
    run.add_argument("--realtime", action="store_true", help="pace the run to wall-clock time")
    run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run.set_defaults(func=cmd_run)
    paper = sub.add_parser("paper", help="run the paper's experiments 1-4 and the tumbling space target")
    paper.add_argument("--out", type=_folder, help="folder for the run folders (default runs/paper)")
    paper.add_argument("--plant", type=_plant, help="run every scenario on this plant: " + PLANT_HELP)
    paper.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    paper.set_defaults(func=cmd_paper)
    campaign = sub.add_parser("campaign", help="a sweep file (or one scenario over seeds) on every core or a Dask cluster")
    campaign.add_argument("scenario", help="sweep file (docs/sweeps.md), or a scenario file or name run over --seeds")
    campaign.add_argument("--seeds", type=_positive_int, default=20, help="for a scenario: how many seeds (default 20)")
    campaign.add_argument("--first-seed", type=int, default=0, help="for a scenario: the campaign seed (default 0)")
    campaign.add_argument("--plant", type=_plant, help="run every run on this plant: " + PLANT_HELP)
    campaign.add_argument("--out", type=_folder, help="campaign folder (default runs/campaign_<name>)")
    campaign.add_argument("--workers", type=_positive_int, help="worker processes (default: one per CPU)")
    campaign.add_argument("--dask", action="store_true", help="run on a Dask LocalCluster on 127.0.0.1")
    campaign.add_argument("--scheduler", help="run on a running Dask cluster, e.g. tcp://127.0.0.1:8786")
    campaign.add_argument("--dashboard", action="store_true", help="with --dask: serve the Dask dashboard on 127.0.0.1")
    campaign.add_argument("--resume", action="store_true", help="continue the campaign in --out, skipping runs done")
    campaign.add_argument("--max-runs", type=_positive_int, default=100000, help="refuse bigger sweeps (default 100000)")
    campaign.add_argument("--yes", action="store_true", help="run a sweep bigger than --max-runs")
    campaign.add_argument("--run", type=int, help="rerun one run of the campaign alone, with its figures")
    campaign.add_argument("--no-figures", action="store_true", help="skip rates.png and outcomes.png")
    campaign.set_defaults(func=cmd_campaign)
    envelope = sub.add_parser("envelope", help="run the envelope sweeps (campaigns/envelope_*.toml) and write docs/envelope.md")
    envelope.add_argument("--campaigns", type=Path, default=PACKAGES / "campaigns",
                          help="folder of envelope_*.toml sweeps (default: the shipped campaigns/)")
    envelope.add_argument("--doc", type=Path, default=PACKAGES / "docs" / "envelope.md" if CHECKOUT else Path("envelope.md"),
                          help="where the table goes (default: docs/envelope.md in a checkout, else ./envelope.md)")
    envelope.add_argument("--out", type=_folder, help="folder for the campaign folders (default runs/envelope)")
    envelope.add_argument("--workers", type=_positive_int, help="worker processes (default: one per CPU)")
    envelope.add_argument("--resume", action="store_true", help="keep runs already done in --out")
    envelope.set_defaults(func=cmd_envelope)
    ssp = sub.add_parser("ssp", help="export a scenario as an SSP 1.0 package: planner and plant FMUs, connected")
    ssp.add_argument("scenario", help="scenario file, or a name in hil_scenarios/")
    ssp.add_argument("--out", type=Path, required=True, help="the .ssp file to write")
    ssp.add_argument("--plant", type=_plant, help="the plant FMU to package (fmu:PATH; default the kinematic plant's)")
    ssp.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version of the FMUs (default 2: libcosim)")
    ssp.set_defaults(func=cmd_ssp)
    replay_cmd = sub.add_parser("replay", help="replay a run.mcap's planner FMU inputs on a fresh FMU and compare its outputs")
    replay_cmd.add_argument("record", type=Path, help="a run folder's run.mcap")
    replay_cmd.add_argument("--fmu", type=Path, help="replay on this FMU (default: the recorded one, found by its sha256 "
                            "at its recorded path or in the FMU folder)")
    replay_cmd.set_defaults(func=cmd_replay)
    export = sub.add_parser("export-can", help="a HIL run.mcap's CAN frames as an ASC or BLF log for CAN tools")
    export.add_argument("record", type=Path, help="a HIL bridge's run.mcap")
    export.add_argument("--format", choices=("asc", "blf"), default="asc")
    export.add_argument("--out", type=Path, help="the log file (default: can.<format> beside the record)")
    export.set_defaults(func=cmd_export_can)
    validate = sub.add_parser("validate", help="check scenario files and say what is wrong")
    validate.add_argument("scenarios", nargs="+")
    validate.set_defaults(func=cmd_validate)
    rig_key = sub.add_parser("rig-key", help="provision the rig key (on the rig): create it when missing, mode 600")
    rig_key.add_argument("--key", type=Path, help="the key file (default: $GRAPPLE_RIG_KEY, else ~/.config/grapple/rig.key)")
    rig_key.set_defaults(func=cmd_rig_key)
    emulator = sub.add_parser("rig-emulator", help="serve the rig interface (CAN drives, Zenoh cameras) from a plant")
    _transport_options(emulator)
    emulator.set_defaults(func=cmd_rig_emulator)
    hil = sub.add_parser("hil", help="run the planner FMU against the rig interface at wall-clock rate")
    _transport_options(hil)
    hil.set_defaults(func=cmd_hil)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except RunFolderBusy as exc:
        console.print(f"[red]{exc}[/]: choose another --out, or wait for it to finish")
        return 2
    except OSError as exc:
        if exc.errno not in UNWRITABLE:
            raise
        console.print(f"[red]cannot write {exc.filename or 'the records'}: {exc.strerror}[/]; nothing half-written was left")
        return EXIT_UNWRITABLE
    except (KeyboardInterrupt, RunAbandoned):  # a Ctrl-C outside a run, or a second one (the first keeps the record)
        console.print("[yellow]interrupted[/]")
        return 130


if __name__ == "__main__":
    sys.exit(main())
