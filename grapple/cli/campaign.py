"""`grapple campaign` and `grapple envelope`: sweeps on local processes or Dask, and the envelope table."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from grapple.cli.common import (
    console,
    ensure_fmu,
    refuse_unwritable,
    report_console,
    resolve_scenario,
    runs_folder,
    shipped_scenarios,
    shipped_sweeps,
)
from grapple.cli.run import expectations_met, interrupted, run_scenario, summary_table
from grapple.spec.scenario import ScenarioError


def resolve_base(name: str, relative_to: Path) -> Path:
    """A sweep's base scenario: a path relative to the sweep file, or a name in hil_scenarios/."""
    candidate = relative_to / name
    return candidate if candidate.is_file() else resolve_scenario(name)


def load_campaign(args: argparse.Namespace):
    """The sweep of `grapple campaign`: a sweep file, or a scenario name or file run over --seeds."""
    from grapple.spec.sweep import Axis, is_sweep_file, load_sweep, parse_sweep

    path = resolve_scenario(args.scenario)
    if is_sweep_file(path):
        sweep = load_sweep(path, resolve_base)
    else:
        if not path.is_file():
            raise ScenarioError(f"{args.scenario}: no such scenario or sweep file (shipped scenarios: "
                                f"{shipped_scenarios()}; shipped sweeps: {shipped_sweeps()})")
        sweep = parse_sweep({"sweep": {"name": f"{path.stem}_seeds", "base": str(path.resolve()),
                                       "seed": args.first_seed, "seeds_per_point": args.seeds}}, None, resolve_base)
    if args.plant:  # the plant as a one-value axis: every run on it
        sweep.axes = [a for a in sweep.axes if a.key != "scenario.plant"] + [Axis("scenario.plant", (args.plant,))]
        sweep.scenario(sweep.runs()[0])  # the plant must model the base scenario's robot (else ScenarioError)
    return sweep


def cmd_campaign(args: argparse.Namespace) -> int:
    """A sweep (or one scenario over seeds) on every core or a Dask cluster: the campaign folder holds
    campaign.parquet / campaign.csv (one row per run), campaign.json (totals), rates.png,
    outcomes.png and report.md (the worst runs, each with the command that reruns it alone)."""
    from grapple.campaign.runner import check_sweep_parameters, fmus_needed, run_campaign
    from grapple.campaign.tasks import CampaignError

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
    try:
        check_sweep_parameters(sweep, fmus)
    except ScenarioError as exc:
        console.print(f"[red]sweep rejected:[/] {escape(str(exc))}")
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
            console.print(f"[red]campaign refused:[/] {escape(str(exc))}")
            return 2
        except OSError as exc:  # a scheduler that cannot be reached
            console.print(f"[red]campaign: cannot reach the Dask scheduler {args.scheduler}: {escape(str(exc))}[/]")
            return 3
    total = result.totals
    report_console().print(campaign_table(sweep, result.rows, total))
    if result.interrupted:
        console.print(f"[yellow]interrupted[/]: {total['runs']} of {total['planned_runs']} runs done, their table is in "
                      f"{out}; `--resume` with the same --out runs the rest")
        return 130
    console.print(f"campaign folder: {out} ({', '.join(p.name for p in result.files)}); "
                  f"{result.ran} runs in {result.wall_time_s:.1f} s on {workers} {executor} worker(s)"
                  + (f", {total['runs'] - result.ran} done before (resumed)" if total["runs"] > result.ran else ""))
    bad = total["expectation_failures"] + total["failed"]
    console.print(f"every run held to {escape(sweep.held_to())}")
    if bad:
        console.print(f"[red]{total['expectation_failures']} run(s) did not meet \\[expect], {total['failed']} failed[/]")
    return 1 if bad else 0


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
    return 0 if expectations_met([(record, out)]) else 1


def campaign_table(sweep, rows: list[dict], total: dict) -> Table:
    from grapple.campaign.runner import outcome_lines

    table = Table(title=f"campaign: {sweep.name} ({sweep.base.name}), {total['runs']} runs")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for quantity, value in outcome_lines(rows, total):
        table.add_row(quantity, value)
    return table


def _campaign_with_bar(sweep, out: Path, fmus: dict, workers: int, resume: bool):
    """One sweep of a doc-writing command, with a progress bar; its CampaignResult, or None once said."""
    from grapple.campaign.runner import run_campaign
    from grapple.campaign.tasks import CampaignError

    with Progress(TextColumn(f"[bold]{sweep.name}[/]"), BarColumn(), TextColumn("{task.completed}/{task.total} runs"),
                  TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(), console=console) as bar:
        task = bar.add_task(sweep.name, total=sweep.run_count())
        try:
            return run_campaign(sweep, out, fmus, workers, resume=resume,
                                on_result=lambda _: bar.update(task, advance=1), log=console.print)
        except CampaignError as exc:
            console.print(f"[red]campaign refused:[/] {escape(str(exc))}")
            return None


def _write_doc(args: argparse.Namespace, name: str, find, pattern: str, entry, markdown, what: str) -> int:
    """`grapple NAME`, a doc-writing command: the shipped sweeps matching `pattern` (`find`), each run as a campaign
    with a progress bar, `entry(sweep, fmus, result, workers)` of each handed to `markdown`, written
    to --doc; 2 once said when a sweep, an output or a campaign is refused."""
    from grapple.campaign.runner import fmus_needed

    args.out = args.out or runs_folder() / name
    try:
        sweeps = find(args.campaigns, resolve_base)
    except ScenarioError as exc:
        console.print(f"[red]sweep rejected:[/] {escape(str(exc))}")
        return 2
    if not sweeps:
        console.print(f"[red]no {pattern} sweeps in {args.campaigns}[/]")
        return 2
    if refuse_unwritable(args.out) or refuse_unwritable(args.doc):
        return 2
    workers = args.workers or os.cpu_count() or 1
    results = []
    for sweep in sweeps:
        fmus = {key: ensure_fmu(*key) for key in fmus_needed(sweep)}
        result = _campaign_with_bar(sweep, args.out / sweep.name, fmus, workers, args.resume)
        if result is None:
            return 2
        results.append(entry(sweep, fmus, result, workers))
    args.doc.parent.mkdir(parents=True, exist_ok=True)
    args.doc.write_text(markdown(results, f"grapple {name}"))
    console.print(f"{what}: {args.doc}; campaign folders under {args.out}")
    return 0


def cmd_envelope(args: argparse.Namespace) -> int:
    """Every campaigns/envelope_*.toml and reach_*.toml sweep and the witness of its cells, then docs/envelope.md."""
    from grapple.campaign.envelope import (
        REACH_MAPS,
        corridor_width,
        envelope_markdown,
        envelope_sweeps,
        possible_verdicts,
        write_reach_maps,
    )

    def entry(sweep, fmus: dict, result, workers: int) -> tuple:
        fmu = fmus[(sweep.base.robot, sweep.base.fmi_version, "planner", sweep.base.bus_terminal)]
        with Progress(TextColumn(f"[bold]{sweep.name}[/] reach check"), BarColumn(),
                      TextColumn("{task.completed}/{task.total} questions"), TimeElapsedColumn(), console=console) as bar:
            task = bar.add_task("reach", total=None)
            verdicts = possible_verdicts(sweep, fmu, workers, on_judged=lambda done, total: bar.update(
                task, completed=done, total=total))
        return sweep, result.rows, verdicts, corridor_width(sweep, fmu)

    def markdown(results: list, command: str) -> str:  # the reach maps' heat maps beside the document
        write_reach_maps(results, args.doc.parent / REACH_MAPS)
        return envelope_markdown(results, command, REACH_MAPS)

    return _write_doc(args, "envelope", envelope_sweeps, "envelope_*.toml or reach_*.toml", entry, markdown,
                      "envelope table and reach maps")


def cmd_claims(args: argparse.Namespace) -> int:
    """Every campaigns/paper_claim_*.toml sweep, then docs/paper_claims.md (captures per cell)."""
    from grapple.campaign.claims import claim_sweeps, claims_markdown

    return _write_doc(args, "claims", claim_sweeps, "paper_claim_*.toml",
                      lambda sweep, fmus, result, workers: (sweep, result.rows), claims_markdown, "claim tables")
