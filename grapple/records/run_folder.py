"""Run folders, for the co-simulation and the HIL bridge alike: the one writer of their files
(RunWriter; the folder's lock and its publication whole are grapple/records/folders.py's).

A run folder holds summary.json (grapple.records.summary.RunSummary), timeseries.csv, run.mcap
(grapple.records.mcap_record), the figures and report.md. RunWriter writes them into a hidden sibling of the
folder and renames it into place once complete, so no reader ever sees half a run. Its sinks take
blocks of rows: a HIL bridge streams them while the rig moves (a killed bridge leaves the rows and
the MCAP chunks written so far in the hidden folder, for `mcap` readers to recover), a co-simulation
hands over its whole record when it ends (write_run). A write that fails (a full disk) is kept as
`RunWriter.error` and later writes are dropped, so that a bridge can go on braking; `finish` raises
it and leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import csv
import queue
import shutil
import threading
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from grapple.records.folders import partial_folder, publish_folder
from grapple.records.mcap_record import RunMcap, record_cosimulation
from grapple.records.report import write_report
from grapple.records.run_record import RunRecord, dump_json
from grapple.spec.realtime import below_the_loop


class RunWriter:
    """A run folder being written: timeseries.csv with `columns`, run.mcap (`mcap`, whose topics the
    caller opens), then summary.json, the figures and report.md at `finish`, which publishes it."""

    def __init__(self, out_dir: Path, columns: Sequence[str], compression: str = "zstd"):
        """`compression`: run.mcap's chunks' (grapple.records.mcap_record.COMPRESSIONS)."""
        self.out_dir = Path(out_dir)
        self.out_dir.parent.mkdir(parents=True, exist_ok=True)
        self.folder = partial_folder(self.out_dir)
        self.error: OSError | None = None
        self._series = None
        try:
            self._series = open(self.folder / "timeseries.csv", "w", newline="")
            self._csv = csv.writer(self._series)
            self._csv.writerow(columns)
            self.mcap = RunMcap(self.folder / "run.mcap", compression)
        except BaseException:
            self.discard()
            raise

    def _kept(self, write: Callable, *args, **kwargs) -> None:
        if self.error is None:
            try:
                write(*args, **kwargs)
            except OSError as exc:
                self.error = exc

    def rows(self, rows: Iterable[Sequence], flush: bool = False) -> None:
        """timeseries.csv rows, in order; `flush`: hand them to the system now (a streaming run)."""
        self._kept(self._write_rows, rows, flush)

    def _write_rows(self, rows: Iterable[Sequence], flush: bool) -> None:
        self._csv.writerows(rows)
        if flush:
            self._series.flush()

    def steps(self, times: Sequence[float], input_rows, output_rows, captured: np.ndarray | None = None) -> None:
        """Planner FMU steps onto run.mcap's step topics (RunMcap.step_block)."""
        self._kept(self.mcap.step_block, times, input_rows, output_rows, captured)

    def traffic(self, frames: list, samples: list) -> None:
        """Bus traffic, byte for byte, onto run.mcap (RunMcap.traffic_block)."""
        self._kept(self.mcap.traffic_block, frames, samples)

    def fmu_metadata(self, file: str, sha256: str, step_s: float, parameters: dict) -> None:
        """The planner FMU run.mcap's steps came from (what grapple replay needs)."""
        self._kept(self.mcap.fmu_metadata, file, sha256, step_s, parameters)

    def finish(self, summary: dict, scenario_raw: dict, figures: Callable[[Path], list[Path]] | None = None) -> list[Path]:
        """summary.json, run.mcap's metadata and index, the figures `figures(folder)` draws and report.md;
        then the folder in place of `out_dir`. A write that failed, now or before, removes it all and is
        raised. Returns the files written."""
        try:
            if self.error is not None:
                raise self.error
            self._series.close()
            summary_path = self.folder / "summary.json"
            summary_path.write_text(dump_json(summary))
            written = [summary_path, self.folder / "timeseries.csv", self.mcap.finish(scenario_raw, summary)]
            written += figures(self.folder) if figures is not None else []
            written.append(write_report(summary, self.folder, [p.name for p in written]))
            publish_folder(self.folder, self.out_dir)
        except BaseException:
            self.discard()
            raise
        return [self.out_dir / p.name for p in written]

    def close(self) -> None:
        """Close the files and leave the hidden folder as it is (a crashed run's records; the next run
        on the same folder removes them). Raises nothing: a write that failed was kept, or is on its way
        up already."""
        for handle in (self._series, getattr(self, "mcap", None)):
            if handle is not None:
                with contextlib.suppress(OSError):  # a full disk: the last buffered bytes cannot go
                    handle.close()

    def discard(self) -> None:
        """Close the files and remove the hidden folder."""
        try:
            self.close()
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)


class WriterThread:
    """Writes handed over by a real-time loop (the HIL bridge's), done in order by one thread of their
    own: `submit` never blocks; when `capacity` writes are already waiting it drops this one and
    counts it (`dropped`). `drain` waits for what was handed over and ends the thread."""

    def __init__(self, capacity: int = 256, name: str = "run-writer"):
        self.dropped = 0
        self.failure: Exception | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=capacity)
        self._thread = threading.Thread(target=self._work, name=name, daemon=True)
        self._thread.start()

    def submit(self, write: Callable, *args) -> bool:
        try:
            self._queue.put_nowait((write, args))
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def _work(self) -> None:
        below_the_loop()  # started by a real-time loop: the writes must not compete with it
        while (job := self._queue.get()) is not None:
            write, args = job
            if self.failure is None:
                try:
                    write(*args)
                except Exception as exc:  # noqa: BLE001 - kept, raised by drain on the loop's thread
                    self.failure = exc

    def drain(self) -> None:
        """Wait for every write handed over; the first that raised is raised here."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        failure, self.failure = self.failure, None  # raised once, also when drain is called again on the way out
        if failure is not None:
            raise failure


def write_run(record: RunRecord, out_dir: Path, figures: bool = True) -> list[Path]:
    """A co-simulation's run folder from its record, written at once. Returns the files written."""
    from grapple.records.figures import write_figures

    writer = RunWriter(out_dir, list(record.series))
    try:
        writer.rows(zip(*record.series.values(), strict=True))
        record_cosimulation(writer.mcap, record)
    except BaseException:
        writer.discard()
        raise
    return writer.finish(record.summary, record.scenario_raw, (lambda folder: write_figures(record, folder)) if figures else None)
