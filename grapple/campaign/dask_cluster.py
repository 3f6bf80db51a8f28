"""The Dask executor of `grapple campaign`: a LocalCluster on 127.0.0.1, or a running scheduler.
Its own module so that the local pool's worker processes do not import Dask."""
from __future__ import annotations

import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import dask
from distributed import Client, LocalCluster, WorkerPlugin, as_completed

from grapple.campaign.tasks import CampaignError, Task, cache_fmu, run_one

# What each worker is asked before a campaign starts. Defined from source in a namespace no worker can
# import, so that it travels by value and runs on a worker without grapple too (standard library only).
_PROBE = """
def grapple_on_worker():
    try:
        import grapple  # noqa: F401
        from importlib.metadata import version
        return version("grapple"), None
    except Exception as exc:
        return None, f"{type(exc).__name__}: {exc}"
"""
_probe_namespace = {"__name__": "grapple_worker_probe"}
exec(_PROBE, _probe_namespace)  # noqa: S102 - a literal above, not input
grapple_on_worker = _probe_namespace["grapple_on_worker"]

# What a cluster that runs only campaigns can go without (measured idle, 2 workers: the master 5.2 % of a
# core and each worker 2.1 % with Dask's defaults; 1.0 % and 0.3 % with these):
QUIET_CLUSTER = {
    # a worker samples its threads' stacks every 10 ms for the dashboard's profile: with runs of a few tens
    # of milliseconds that costs a third of each run (the GIL)
    "distributed.worker.profile.enabled": False,
    # a 20 ms tick per server to detect a blocked event loop; memory (100 ms) and system (500 ms) monitors
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    # stealing's 100 ms balancing pass: runs are queued on the scheduler and handed to whichever worker is free
    "distributed.scheduler.work-stealing": False,
    # heap trimming at every 64 kB freed (Dask's MALLOC_TRIM_THRESHOLD_): runs allocate and free arrays all
    # the time, and handing pages back costs about 5 % of each run
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
}
# One run at a time on a one-thread worker. Dask's default (1.1) hands each worker a second run to hold,
# and when a run kills its worker the run held beside it is counted as a suspect too: an innocent run
# then fails as KilledWorker once its worker has died `allowed-failures` times under other runs.
ONE_RUN_PER_WORKER = {"distributed.scheduler.worker-saturation": 1.0}


class FmuShipment(WorkerPlugin):
    """A Dask worker plugin that writes the campaign's FMUs into each worker's cache, by hash. A
    plugin, not scattered data: a worker that is restarted after a run killed it gets the FMUs
    again, whereas a scattered copy dies with the workers that held it and fails every run left."""

    name = "grapple-fmus"

    def __init__(self, contents: dict[str, bytes]):
        self.contents = contents

    def setup(self, worker) -> None:
        for sha, content in self.contents.items():
            cache_fmu(sha, content)


def check_workers(client: Client, scheduler: str) -> None:
    """Refuse a cluster whose workers cannot run Grapple's tasks: none at all, or workers without
    grapple or with another version of it than this process's, named with what they lack."""
    from importlib.metadata import version

    ours = version("grapple")
    answers = client.run(grapple_on_worker)
    if not answers:
        raise CampaignError(f"the Dask scheduler {scheduler} has no workers: start some (dask worker {scheduler}) "
                            "in an environment with grapple installed")
    wrong = [f"{address} ({problem or f'grapple {found}'})" for address, (found, problem) in sorted(answers.items())
             if found != ours]
    if wrong:
        raise CampaignError(f"{len(wrong)} of {len(answers)} Dask workers cannot run this campaign's runs: "
                            f"{'; '.join(wrong)}. Install grapple {ours} on every worker (pip install grapple=={ours}, "
                            "or this checkout: pip install -e PATH) and start them from that environment")


class DaskExecutor:
    """Runs on a Dask cluster: a LocalCluster on 127.0.0.1, or a running scheduler's address."""

    def __init__(self, workers: int, retries: int, scheduler: str | None, dashboard: bool = False,
                 log: Callable[[str], None] = print):
        self.retries = retries
        self.cluster = None
        self.scratch = None
        if scheduler is None:
            # the workers' scratch space: a private folder of this campaign's, not Dask's shared default
            self.scratch = tempfile.TemporaryDirectory(prefix="grapple-dask-")
            with dask.config.set({"distributed.scheduler.allowed-failures": retries, **QUIET_CLUSTER,
                                  **ONE_RUN_PER_WORKER}):
                self.cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True,
                                            host="127.0.0.1", dashboard_address="127.0.0.1:0" if dashboard else None,
                                            silence_logs=40, local_directory=self.scratch.name)
            self.client = Client(self.cluster)
        else:
            self.client = Client(scheduler, timeout="10s")
            try:
                check_workers(self.client, scheduler)
            except CampaignError:
                self.client.close()
                raise
        if self.client.dashboard_link and (dashboard or scheduler):
            log(f"Dask dashboard: {self.client.dashboard_link}")

    def map(self, tasks: Iterable[Task]) -> Iterator[dict]:
        tasks = list(tasks)
        fmus = {sha: path for task in tasks for sha, path in task.fmu_files().items()}
        self.client.register_plugin(FmuShipment({sha: Path(path).read_bytes() for sha, path in fmus.items()}))
        futures = {self.client.submit(run_one, task, pure=False, key=f"grapple-run-{task.index}"): task
                   for task in tasks}
        for future in as_completed(futures):
            task = futures[future]
            try:
                yield future.result()
            except Exception as exc:  # KilledWorker: the run took down its worker more often than allowed
                yield {"index": task.index, "summary": None, "error": f"{type(exc).__name__}: {exc}"}
            future.release()  # a result held on a worker is lost, and recomputed, if that worker dies

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        if self.scratch is not None:
            self.scratch.cleanup()
