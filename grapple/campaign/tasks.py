"""One campaign run, wherever it runs: the task a worker gets (`Task`), the pure function that runs it
(`run_one`: never raises, a failing run is a result) and the local executor (`LocalPool`: worker
processes, one run at a time each; a worker that dies is replaced and its run tried again up to
`retries` times). Dask workers run the same `run_one` (grapple/campaign/dask_cluster.py)."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import tempfile
import time
import traceback
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import wait
from pathlib import Path

from fmu_build.locations import cache_root
from grapple.fmi.fmu import file_sha256

# test hook: "raise:3,kill:5" makes run 3 raise and run 5 kill its worker (every time it is tried)
FAULTS_ENV = "GRAPPLE_CAMPAIGN_FAULTS"
# a killed run dies this long after it starts, as a run that crashes mid-way does: at its first
# instruction it took down, with its worker, the result the worker had just made for another run and
# not yet handed over (Dask then blamed that run too, and gave up on it after its retries)
KILL_AFTER_S = 0.5


class CampaignError(RuntimeError):
    """A campaign that cannot start; the message says why."""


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
    """Where a worker keeps an FMU shipped to it: the user's own cache (not a shared /tmp folder, where
    another user could plant a file under the name a run would load)."""
    return cache_root() / "worker-fmus" / f"{sha}.fmu"


def cache_fmu(sha: str, content: bytes) -> None:
    cached = _cached_fmu(sha)
    if not (cached.is_file() and file_sha256(cached) == sha):
        cached.parent.mkdir(parents=True, exist_ok=True)
        fd, partial = tempfile.mkstemp(dir=cached.parent, suffix=".part")  # private, unguessable
        with os.fdopen(fd, "wb") as f:
            f.write(content)
        os.replace(partial, cached)


def _fmu_file(path: str, sha: str) -> str:
    """The FMU on this worker: the given path if it is there with that content, else the copy that
    `FmuShipment` put in the worker's cache."""
    if os.path.isfile(path) and file_sha256(path) == sha:
        return path
    if _cached_fmu(sha).is_file() and file_sha256(_cached_fmu(sha)) == sha:  # loaded only as shipped
        return str(_cached_fmu(sha))
    raise FileNotFoundError(f"FMU {path} (sha256 {sha[:12]}) is not on this worker")


def run_one(task: Task) -> dict:
    """Run one campaign run; never raises for a failing run: the error goes into the result."""
    from grapple.cosim.master import CoSimulation
    from grapple.spec.scenario import parse_scenario

    fault = _injected_fault(task.index)
    if fault == "kill":
        time.sleep(KILL_AFTER_S)
        os._exit(17)
    try:
        if fault == "raise":
            raise RuntimeError(f"injected failure in run {task.index}")
        scenario = parse_scenario(task.raw, Path(task.base_path))
        plant = None
        if task.plant_fmu_path is not None:
            from grapple.fmi.fmu_plant import FmuPlant
            from grapple.fmi.ls_bus import network_setup

            plant = FmuPlant(_fmu_file(task.plant_fmu_path, task.plant_fmu_sha256), network=network_setup(scenario))
        with CoSimulation(scenario, Path(_fmu_file(task.fmu_path, task.fmu_sha256)), plant) as cosim:
            summary = cosim.run().summary
        return {"index": task.index, "summary": summary, "error": None}
    except Exception as exc:  # a run that fails is a result of the campaign, not its end
        return {"index": task.index, "summary": None,
                "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(limit=5)}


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
