"""Campaigns: the runs of a sweep on every local core or on a Dask cluster, one table of outcomes.

A run is a pure function of (base scenario, design point, seed, FMU): `run_one`. Executors only
decide where it runs: `LocalPool` (worker processes, one run at a time each; a worker that dies is
replaced and its run tried again up to `retries` times) or Dask (`LocalCluster` on 127.0.0.1, or a
running scheduler). The parent writes each finished run's summary under `runs/<index>/`, so
`--resume` can skip it, and at the end the table (Parquet and CSV), `campaign.json` with totals,
the figures and `report.md`.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import signal
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import wait
from pathlib import Path

from grapple.fmi.fmu import file_sha256
from grapple.spec.plant_names import KINEMATIC_FMU
from grapple.spec.sweep import VARIANT_KEY, RunSpec, Sweep

# test hook: "raise:3,kill:5" makes run 3 raise and run 5 kill its worker (every time it is tried)
FAULTS_ENV = "GRAPPLE_CAMPAIGN_FAULTS"
ROW_SUMMARY_KEYS = ("captured", "contact_before_capture", "hold_without_capture", "safe_stop", "fault", "final_phase",
                    "attempts", "aborts", "time_to_capture_s", "max_offset_in_entry_m", "max_offset_in_entry_fmu_m",
                    "min_clearance_before_capture_m", "contact_steps", "capture_gap_at_close_m",
                    "max_joint_rate_ratio", "max_joint_accel_ratio", "min_joint_limit_margin_rad",
                    "reached_tracking_point", "time_to_tracking_point_s", "momentum_drift_linear",
                    "momentum_drift_angular", "sim_time_s", "wall_time_s", "realtime_factor")


@dataclass(frozen=True)
class Task:
    """What a worker needs for one run: the scenario as raw TOML (already overridden), the planner FMU
    and, for a run on kinematic-fmu, the plant FMU (each as its path here and its content's hash)."""

    index: int
    raw: dict
    base_path: str
    fmu_path: str
    fmu_sha256: str
    plant_fmu_path: str | None = None
    plant_fmu_sha256: str | None = None

    def fmu_files(self) -> dict[str, str]:
        """sha256 -> path of every FMU the run needs."""
        files = {self.fmu_sha256: self.fmu_path}
        if self.plant_fmu_path is not None:
            files[self.plant_fmu_sha256] = self.plant_fmu_path
        return files


def _injected_fault(index: int) -> str | None:
    for item in filter(None, os.environ.get(FAULTS_ENV, "").split(",")):
        kind, _, at = item.partition(":")
        if int(at) == index:
            return kind
    return None


def _cached_fmu(sha: str) -> Path:
    return Path(tempfile.gettempdir()) / "grapple-fmu-cache" / f"{sha}.fmu"


def cache_fmu(sha: str, content: bytes) -> None:
    cached = _cached_fmu(sha)
    if not cached.is_file():
        cached.parent.mkdir(parents=True, exist_ok=True)
        partial = cached.with_suffix(f".{os.getpid()}.part")
        partial.write_bytes(content)
        partial.replace(cached)


def _fmu_file(path: str, sha: str) -> str:
    """The FMU on this worker: the given path if it is there with that content, else the copy that
    `FmuShipment` put in the worker's cache."""
    if os.path.isfile(path) and file_sha256(path) == sha:
        return path
    if _cached_fmu(sha).is_file():
        return str(_cached_fmu(sha))
    raise FileNotFoundError(f"FMU {path} (sha256 {sha[:12]}) is not on this worker")


def run_one(task: Task) -> dict:
    """Run one campaign run; never raises for a failing run: the error goes into the result."""
    from grapple.cosim.master import CoSimulation
    from grapple.spec.scenario import parse_scenario

    fault = _injected_fault(task.index)
    if fault == "kill":
        os._exit(17)
    try:
        if fault == "raise":
            raise RuntimeError(f"injected failure in run {task.index}")
        scenario = parse_scenario(task.raw, Path(task.base_path))
        plant = None
        if task.plant_fmu_path is not None:
            from grapple.fmi.fmu_plant import FmuPlant

            plant = FmuPlant(_fmu_file(task.plant_fmu_path, task.plant_fmu_sha256))
        with CoSimulation(scenario, Path(_fmu_file(task.fmu_path, task.fmu_sha256)), plant) as cosim:
            summary = cosim.run().summary
        return {"index": task.index, "summary": summary, "error": None}
    except Exception as exc:  # a run that fails is a result of the campaign, not its end
        return {"index": task.index, "summary": None,
                "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(limit=5)}


# ---------------------------------------------------------------- executors
def _pool_worker(conn) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the campaign's to handle: it keeps what is done
    while True:
        task = conn.recv()
        if task is None:
            return
        conn.send(run_one(task))


class LocalPool:
    """Worker processes, one run each at a time. A worker that dies is replaced; the run it held is
    tried again, up to `retries` more times, then recorded as failed."""

    def __init__(self, workers: int, retries: int):
        self.workers, self.retries = max(1, workers), retries
        self._ctx = mp.get_context("spawn")  # pybullet and fmpy state must not be forked

    def _start(self):
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_pool_worker, args=(child,), daemon=True)
        proc.start()
        child.close()
        return proc, parent

    def map(self, tasks: Iterable[Task]) -> Iterator[dict]:
        pending = list(tasks)[::-1]
        deaths: dict[int, int] = {}
        idle, busy = [], {}  # busy: conn -> (proc, task)
        try:
            for _ in range(min(self.workers, len(pending))):
                idle.append(self._start())
            while pending or busy:
                while idle and pending:
                    proc, conn = idle.pop()
                    task = pending.pop()
                    conn.send(task)
                    busy[conn] = (proc, task)
                ready = wait(list(busy) + [p.sentinel for p, _ in busy.values()])
                for conn in list(busy):
                    proc, task = busy[conn]
                    if conn in ready and conn.poll():
                        try:
                            result = conn.recv()
                        except EOFError:
                            result = None
                        if result is not None:
                            del busy[conn]
                            idle.append((proc, conn))
                            yield result
                            continue
                    if proc.sentinel in ready or not proc.is_alive():
                        proc.join()
                        del busy[conn]
                        conn.close()
                        deaths[task.index] = deaths.get(task.index, 0) + 1
                        if deaths[task.index] > self.retries:
                            yield {"index": task.index, "summary": None,
                                   "error": f"its worker died {deaths[task.index]} times (exit code {proc.exitcode})"}
                        else:
                            pending.append(task)
                        if pending:
                            idle.append(self._start())
        finally:
            for proc, conn in idle:
                conn.send(None)
                proc.join(timeout=5)
            for proc, _ in busy.values():  # abandoned (an interrupt): nothing to wait for
                proc.kill()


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


class CampaignError(RuntimeError):
    """A campaign that cannot start; the message says why."""


@dataclass
class CampaignResult:
    rows: list[dict]
    totals: dict
    files: list[Path]
    wall_time_s: float
    interrupted: bool = False  # Ctrl-C: the runs done by then are in the folder; --resume does the rest
    ran: int = 0  # runs this invocation ran (a resumed campaign's others were done before)


FMU_KEYS = ("scenario.robot", "scenario.fmi_version", "scenario.plant")  # what decides a run's FMUs


def fmus_needed(sweep: Sweep) -> set[tuple[str, int, str]]:
    """(robot, FMI version, kind) of every FMU the sweep's runs need: the planner's, and the plant FMU
    where a run is on kinematic-fmu. Each distinct setting of the axes that decide them (robot, FMI
    version, plant, or a variant bundling any of them) is parsed as its runs will be."""
    deciding = [a.key for a in sweep.axes if a.key in FMU_KEYS
                or (a.key == VARIANT_KEY and any(k in FMU_KEYS for v in a.values or () for k in v))]
    settings = {}
    for point in sweep.points() if deciding else [{}]:
        settings.setdefault(tuple(repr(point.get(k)) for k in deciding), point)
    needed = set()
    for point in settings.values():
        scenario = sweep.scenario(RunSpec(0, point, 0, 0)) if point else sweep.base
        kinds = ("planner", "plant") if scenario.plant == KINEMATIC_FMU else ("planner",)
        needed |= {(scenario.robot, scenario.fmi_version, kind) for kind in kinds}
    return needed


def run_campaign(sweep: Sweep, out: Path, fmus: dict[tuple[str, int, str], Path], workers: int, executor: str = "local",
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
        fmu = fmus[(scenario.robot, scenario.fmi_version, "planner")]
        plant = fmus[(scenario.robot, scenario.fmi_version, "plant")] if scenario.plant == KINEMATIC_FMU else None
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


def worst_runs(rows: list[dict], n: int = 10) -> list[dict]:
    """Failed runs first, then contacts, HOLD without capture, missed captures, expectation failures;
    within each, the largest entry offset first."""
    def badness(r: dict) -> tuple:
        return (r["error"] is not None, bool(r["contact_before_capture"]), bool(r["hold_without_capture"]),
                not r["captured"], r["expectations_failed"] > 0, r["max_offset_in_entry_m"] or 0.0)
    bad = [r for r in rows if badness(r)[:5] != (False, False, False, False, False)]
    return sorted(bad, key=badness, reverse=True)[:n]


def write_campaign_report(sweep: Sweep, rows: list[dict], total: dict, out: Path) -> Path:
    sweep_arg = sweep.path if sweep.path is not None else sweep.name
    lines = [f"# Campaign {sweep.name}", "", sweep.description, "",
             f"Base scenario `{sweep.base.name}` ({sweep.base.plant}), design {sweep.design}, "
             f"{len(rows)} runs, {sweep.seeds_per_point} seed(s) per point.", "",
             "| runs | captured | contacts before capture | HOLD without capture | safe stops | failed | expectations not met |",
             "|---|---|---|---|---|---|---|",
             f"| {total['runs']} | {total['captured']} | {total['contacts_before_capture']} | {total['hold_without_capture']} "
             f"| {total['safe_stops']} | {total['failed']} | {total['expectation_failures']} |", ""]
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
