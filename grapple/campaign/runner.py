"""Campaigns: the runs of a sweep on every local core or on a Dask cluster, one table of outcomes.

A run is a pure function of (base scenario, design point, seed, FMU): `tasks.run_one`. Executors
only decide where it runs: `tasks.LocalPool` (worker processes) or Dask (`dask_cluster.DaskExecutor`:
`LocalCluster` on 127.0.0.1, or a running scheduler). The parent writes each finished run's summary under `runs/<index>/`, so
`--resume` can skip it, and at the end the table (Parquet and CSV), `campaign.json` with totals,
the figures and `report.md`.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from grapple.campaign.tasks import CampaignError, LocalPool, Task
from grapple.fmi.fmu import check_parameters, file_sha256, model_description, variables_of
from grapple.spec.plant_names import KINEMATIC_FMU
from grapple.spec.scenario import ScenarioError
from grapple.spec.sweep import VARIANT_KEY, RunSpec, Sweep

ROW_SUMMARY_KEYS = ("captured", "contact_before_capture", "hold_without_capture", "safe_stop", "fault", "final_phase",
                    "attempts", "aborts", "time_to_capture_s", "max_offset_in_entry_m", "max_offset_in_entry_fmu_m",
                    "min_clearance_before_capture_m", "contact_steps", "capture_gap_at_close_m",
                    "max_joint_rate_ratio", "max_joint_accel_ratio", "min_joint_limit_margin_rad",
                    "reached_tracking_point", "time_to_tracking_point_s", "momentum_drift_linear",
                    "momentum_drift_angular", "sim_time_s", "wall_time_s", "realtime_factor")


# ---------------------------------------------------------------- rows and totals
def table_row(sweep: Sweep, run: RunSpec, result: dict) -> dict:
    """One row: index, seed, axis values, the summary's outcome keys, the error if any."""
    def cell(value):  # a table cell: lists and tables as JSON text
        return json.dumps(value) if isinstance(value, list | dict) else value

    row: dict = {"index": run.index, "replicate": run.replicate, "seed": run.seed}
    row.update({axis.key: cell(run.point[axis.key]) for axis in sweep.axes})
    s = result.get("summary")
    row.update({key: cell(s.get(key) if s else None) for key in ROW_SUMMARY_KEYS})
    expectations = s.get("expectations", {}) if s else {}
    row["expectations_failed"] = sum(e["ok"] is False for e in expectations.values())
    row["error"] = result.get("error")
    return row


def totals(rows: list[dict]) -> dict:
    done = [r for r in rows if r["error"] is None]
    return {
        "runs": len(rows), "completed": len(done), "failed": len(rows) - len(done),
        "captured": sum(bool(r["captured"]) for r in done),
        "contacts_before_capture": sum(bool(r["contact_before_capture"]) for r in done),
        "hold_without_capture": sum(bool(r["hold_without_capture"]) for r in done),
        "safe_stops": sum(bool(r["safe_stop"]) for r in done),
        "expectation_failures": sum(r["expectations_failed"] > 0 for r in done),
        "wall_time_s_sum": sum(r["wall_time_s"] or 0 for r in done),
    }


def write_table(rows: list[dict], out: Path) -> list[Path]:
    """campaign.csv and campaign.parquet, rows by index."""
    import csv

    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = sorted(rows, key=lambda r: r["index"])
    names = list(rows[0]) if rows else ["index"]
    csv_path, parquet_path = out / "campaign.csv", out / "campaign.parquet"
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, names)
        writer.writeheader()
        writer.writerows(rows)
    columns = {n: [r.get(n) for r in rows] for n in names}
    for n, values in columns.items():  # one type per column: mixed numbers become floats
        if any(isinstance(v, float) for v in values) and all(isinstance(v, int | float) or v is None for v in values):
            columns[n] = [None if v is None else float(v) for v in values]
    pq.write_table(pa.table(columns), parquet_path)
    return [csv_path, parquet_path]


# ---------------------------------------------------------------- the campaign
RUNS_FOLDER = "runs"


def _run_folder(out: Path, index: int) -> Path:
    return out / RUNS_FOLDER / f"{index:06d}"


def sweep_fingerprint(sweep: Sweep) -> str:
    """What a resumed campaign must share with the one it continues."""
    text = json.dumps({"base": sweep.base_raw, "axes": [a.__dict__ for a in sweep.axes], "seed": sweep.campaign_seed,
                       "seeds_per_point": sweep.seeds_per_point, "design": sweep.design, "samples": sweep.samples},
                      sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class CampaignResult:
    rows: list[dict]
    totals: dict
    files: list[Path]
    wall_time_s: float
    interrupted: bool = False  # Ctrl-C: the runs done by then are in the folder; --resume does the rest
    ran: int = 0  # runs this invocation ran (a resumed campaign's others were done before)


FMU_KEYS = ("scenario.robot", "scenario.fmi_version", "scenario.plant", "scenario.bus")  # what decides a run's FMUs


def fmus_needed(sweep: Sweep) -> set[tuple[str, int, str, str | None]]:
    """(robot, FMI version, kind, bus terminal) of every FMU the sweep's runs need: the planner's, and the
    plant FMU where a run is on kinematic-fmu (their network FMUs on FMI-LS-BUS). Each distinct setting
    of the axes that decide them (robot, FMI version, plant, bus, or a variant bundling any of them) is
    parsed as its runs will be."""
    deciding = [a.key for a in sweep.axes if a.key in FMU_KEYS
                or (a.key == VARIANT_KEY and any(k in FMU_KEYS for v in a.values or () for k in v))]
    settings = {}
    for point in sweep.points() if deciding else [{}]:
        settings.setdefault(tuple(repr(point.get(k)) for k in deciding), point)
    needed = set()
    for point in settings.values():
        scenario = sweep.scenario(RunSpec(0, point, 0, 0)) if point else sweep.base
        kinds = ("planner", "plant") if scenario.plant == KINEMATIC_FMU else ("planner",)
        needed |= {(scenario.robot, scenario.fmi_version, kind, scenario.bus_terminal) for kind in kinds}
    return needed


def check_sweep_parameters(sweep: Sweep, fmus: dict[tuple[str, int, str, str | None], Path]) -> None:
    """The sweep's FMU parameter axes and its base scenario's parameters against the planner FMUs it
    runs, before any run starts: ScenarioError naming an axis the FMU lacks, or every bad base value."""
    for (_, _, kind, _), path in fmus.items():
        if kind != "planner":
            continue
        variables = variables_of(model_description(path))
        names = {name for name, v in variables.items() if v.causality == "parameter"}
        for axis in sweep.axes:
            parts = axis.key.split(".")
            if parts[:2] == ["controller", "parameters"] and parts[2].split("[")[0] not in names:
                raise ScenarioError(f"{axis.key}: {path.name} has no parameter {parts[2].split('[')[0]!r}")
    planner = next(path for (_, _, kind, _), path in fmus.items() if kind == "planner")
    check_parameters(sweep.base, planner)


def run_campaign(sweep: Sweep, out: Path, fmus: dict[tuple[str, int, str, str | None], Path], workers: int, executor: str = "local",
                 scheduler: str | None = None, resume: bool = False, dashboard: bool = False,
                 on_result: Callable[[dict], None] | None = None, log: Callable[[str], None] = print,
                 figures: bool = True) -> CampaignResult:
    """Run every run of the sweep not already done (with resume) and write the campaign folder."""
    from grapple.records.run_record import dump_json

    runs = sweep.runs()
    fingerprint = sweep_fingerprint(sweep)
    marker = out / "sweep.json"
    if marker.is_file():
        previous = json.loads(marker.read_text()).get("fingerprint")
        if not resume:
            raise CampaignError(f"{out} holds a campaign already: --resume continues it, or choose another --out")
        if previous != fingerprint:
            raise CampaignError(f"{out} holds another sweep's campaign (the sweep changed): not resumed")
    results: dict[int, dict] = {}
    todo = []
    for run in runs:
        done = _run_folder(out, run.index) / "summary.json"
        if resume and done.is_file():
            results[run.index] = {"index": run.index, "summary": json.loads(done.read_text()), "error": None}
        else:
            todo.append(run)
    if results:
        log(f"resuming: {len(results)} of {len(runs)} runs already done")
    by_index = {run.index: run for run in runs}
    tasks = []
    for run in todo:
        scenario = sweep.scenario(run)
        key = (scenario.robot, scenario.fmi_version)
        fmu = fmus[(*key, "planner", scenario.bus_terminal)]
        plant = fmus[(*key, "plant", scenario.bus_terminal)] if scenario.plant == KINEMATIC_FMU else None
        tasks.append(Task(run.index, scenario.raw, str(sweep.base_path), str(fmu), file_sha256(fmu),
                          None if plant is None else str(plant), None if plant is None else file_sha256(plant)))
    for result in results.values():
        if on_result:
            on_result(result)
    t0 = time.perf_counter()
    if executor == "local":
        stream = LocalPool(workers, sweep.retries).map(tasks)
        closer = None
    else:
        from grapple.campaign.dask_cluster import DaskExecutor

        dask_exec = DaskExecutor(workers, sweep.retries, scheduler, dashboard, log)  # first: an unreachable
        closer = dask_exec.close  # scheduler must leave nothing behind
        stream = dask_exec.map(tasks) if tasks else iter(())
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps({"name": sweep.name, "fingerprint": fingerprint, "sweep": str(sweep.path),
                                  "runs": len(runs)}, indent=1) + "\n")
    interrupted = False
    try:
        for result in stream:
            results[result["index"]] = result
            if result["summary"] is not None:
                folder = _run_folder(out, result["index"])
                folder.mkdir(parents=True, exist_ok=True)
                (folder / "summary.json").write_text(dump_json(result["summary"], indent=1))
            if on_result:
                on_result(result)
    except KeyboardInterrupt:
        interrupted = True
        log(f"interrupted: {len(results)} of {len(runs)} runs done; writing their table (--resume runs the rest)")
    finally:
        getattr(stream, "close", lambda: None)()  # stops the workers of runs in progress
        if closer:
            closer()
    wall = time.perf_counter() - t0
    rows = [table_row(sweep, by_index[i], results[i]) for i in sorted(results)]
    files = write_table(rows, out)
    total = totals(rows) | {"name": sweep.name, "wall_time_s": wall, "workers": workers, "executor": executor,
                            "planned_runs": len(runs), "interrupted": interrupted}
    (out / "campaign.json").write_text(dump_json(total, indent=1))
    files.append(out / "campaign.json")
    if figures and rows:
        from grapple.campaign.figures import campaign_figures

        files += campaign_figures(sweep, rows, out)
    files.append(write_campaign_report(sweep, rows, total, out))
    return CampaignResult(rows, total, files, wall, interrupted, ran=len(todo))


def outcome_lines(rows: list[dict], total: dict) -> list[tuple[str, str]]:
    """The campaign's outcome as (quantity, value) lines: the totals out of the runs, then the spread
    of time to capture, entry offset and clearance over the runs that have them."""
    done = [r for r in rows if r["error"] is None]

    def spread(key: str, scale: float, unit: str) -> str:
        x = [r[key] * scale for r in done if r[key] is not None]
        return f"{sum(x) / len(x):.2f} {unit} (min {min(x):.2f}, max {max(x):.2f})" if x else "-"

    n = total["runs"]
    counts = (("captured", "captured"), ("contact before capture", "contacts_before_capture"),
              ("HOLD without capture", "hold_without_capture"), ("safe stop", "safe_stops"), ("failed (error)", "failed"),
              ("expectations not met", "expectation_failures"))
    return [*((label, f"{total[key]} / {n}") for label, key in counts),
            ("time to capture", spread("time_to_capture_s", 1.0, "s")),
            ("max offset in the entry", spread("max_offset_in_entry_m", 1000.0, "mm")),
            ("min clearance before capture", spread("min_clearance_before_capture_m", 1000.0, "mm"))]


def worst_runs(rows: list[dict], n: int = 10) -> list[dict]:
    """Failed runs first, then contacts, HOLD without capture, missed captures, expectation failures;
    within each, the largest entry offset first."""
    def badness(r: dict) -> tuple:
        return (r["error"] is not None, bool(r["contact_before_capture"]), bool(r["hold_without_capture"]),
                not r["captured"], r["expectations_failed"] > 0, r["max_offset_in_entry_m"] or 0.0)
    bad = [r for r in rows if badness(r)[:5] != (False, False, False, False, False)]
    return sorted(bad, key=badness, reverse=True)[:n]


def captures_by_cell(sweep: Sweep, rows: list[dict], heading: str = "##") -> list[str]:
    """Captured runs over the runs of each cell, as a Markdown table: the first axis with more than one
    value down, the second across (one such axis: one row); nothing for a sampled design or more
    than two such axes."""
    varying = [a for a in sweep.axes if len(a.grid()) > 1]
    if sweep.design != "grid" or not 1 <= len(varying) <= 2:
        return []
    down, across = (varying[0], varying[1]) if len(varying) == 2 else (None, varying[0])

    columns = [str(v) for v in across.grid()]  # a variant axis's values are its names
    lines = [f"{heading} Captured, per cell ({across.key} across" + (f", {down.key} down)" if down else ")"), "",
             f"| {down.key if down else ''} | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for value in (down.grid() if down else [None]):
        cells = []
        for column in columns:
            cell = [r for r in rows if str(r[across.key]) == column and (down is None or str(r[down.key]) == str(value))]
            cells.append(f"{sum(bool(r['captured']) for r in cell)}/{len(cell)}")
        lines.append(f"| {value if down else 'captured'} | " + " | ".join(cells) + " |")
    return lines + [""]


def write_campaign_report(sweep: Sweep, rows: list[dict], total: dict, out: Path) -> Path:
    sweep_arg = sweep.path if sweep.path is not None else sweep.name
    lines = [f"# Campaign {sweep.name}", "", sweep.description, "",
             f"Base scenario `{sweep.base.name}` ({sweep.base.plant}), design {sweep.design}, "
             f"{len(rows)} runs, {sweep.seeds_per_point} seed(s) per point. Every run is held to {sweep.held_to()}.", "",
             "| runs | captured | contacts before capture | HOLD without capture | safe stops | failed | expectations not met |",
             "|---|---|---|---|---|---|---|",
             f"| {total['runs']} | {total['captured']} | {total['contacts_before_capture']} | {total['hold_without_capture']} "
             f"| {total['safe_stops']} | {total['failed']} | {total['expectation_failures']} |", ""]
    lines += captures_by_cell(sweep, rows)
    worst = worst_runs(rows)
    if worst:
        axes = [a.key for a in sweep.axes]
        lines += ["## Worst runs", "", "| run | " + " | ".join(axes) + " | outcome | rerun alone |",
                  "|---|" + "---|" * len(axes) + "---|---|"]
        for r in worst:
            outcome = r["error"] or ", ".join(filter(None, [
                "contact" if r["contact_before_capture"] else "", "HOLD without capture" if r["hold_without_capture"] else "",
                "captured" if r["captured"] else f"not captured ({r['final_phase']})",
                f"{r['expectations_failed']} expectation(s) not met" if r["expectations_failed"] else ""]))
            values = " | ".join(str(r[a]) for a in axes)
            lines.append(f"| {r['index']} | {values} | {outcome} | `grapple campaign {sweep_arg} --run {r['index']}` |")
        lines.append("")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
