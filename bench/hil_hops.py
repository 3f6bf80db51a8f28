"""Where a rig tick's time goes, hop by hop, as the kernel sees it: the secoc rehearsal of
bench/hil_latency.py at 100 Hz and at 500 Hz, with `perf trace` recording every sendto and recvfrom of
both processes for a few seconds in the middle of each run.

Per tick the trace holds the rig's Zenoh samples leaving (its Zenoh transmit thread's sendto), its
drives' state frames leaving (the emulator loop's sendto on the CAN link), both arriving at the bridge
(its Zenoh receive thread's and its loop's recvfrom) and the bridge's command frames leaving (its loop's
sendto). From these, p50 and p99 of each hop, beside the bridge's own figures for the same run: the
Zenoh samples reach the bridge's process well before its subscriber's handler has them.

Needs `perf` (linux-tools) with permission to trace the whole system (root, or
kernel.perf_event_paranoid <= -1).

    python bench/hil_hops.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import bisect
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hil_latency import PERIODS_S, RehearsalFailed, rehearsal  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

TRACE_S = 3.0  # of each rehearsal, in its middle
# "  90.193 ( 0.135 ms): tx-0/1430 sendto(fd: 18, buff: 0x55.., len: 348, flags: NOSIGNAL) = 348"
_CALL = re.compile(r"^\s*(?P<at>[\d.]+) \(\s*(?P<took>[\d.]+) ms\): (?P<comm>[^/]+)/(?P<tid>\d+) "
                   r"(?P<call>sendto|recvfrom)\(fd: (?P<fd>\d+).*\)\s+= (?P<bytes>\d+)$")
HOPS = ("rig's Zenoh send to the bridge's Zenoh read", "rig's CAN send to the bridge's CAN read",
        "bridge's CAN read to its command send", "rig's first send of the tick to the bridge's command send")


@dataclass(frozen=True)
class Call:
    """One finished socket call: its start and end (ms on the trace's clock), thread, and bytes moved."""

    start: float
    end: float
    comm: str
    tid: int
    call: str
    n: int


def parse_trace(text: str) -> list[Call]:
    """The finished sendto and recvfrom calls of a `perf trace` output that moved bytes (the calls that
    failed, EAGAIN, and the halves of an interrupted call are left out), in the order they began."""
    calls = []
    for line in text.splitlines():
        m = _CALL.match(line)
        if m is not None and int(m["bytes"]) > 0:
            start = float(m["at"])
            calls.append(Call(start, start + float(m["took"]), m["comm"], int(m["tid"]), m["call"], int(m["bytes"])))
    return sorted(calls, key=lambda c: c.start)


def hops(calls: list[Call], emulator_pid: int, bridge_pid: int, tids: dict[int, int], period_ms: float) -> dict[str, np.ndarray]:
    """Per tick, each of HOPS (ms). A tick is the emulator loop's sendto (its drives' state frames, on
    the CAN link); its Zenoh samples are the emulator's Zenoh transmit sends within half a period of
    it (before or after it: the rig's order); the bridge's reads and its command send are the first after
    them. `tids`: thread id -> pid."""

    def of(pid: int, main: bool, call: str, prefix: str = "") -> list[Call]:
        return [c for c in calls if tids.get(c.tid) == pid and c.call == call and (c.tid == pid) == main
                and c.comm.startswith(prefix)]

    rig_can = of(emulator_pid, True, "sendto")
    rig_zenoh = of(emulator_pid, False, "sendto", "tx-")
    # Zenoh reads a batch's 2-byte length before the batch itself: the batch's read is the arrival
    bridge_zenoh = [c for c in of(bridge_pid, False, "recvfrom", "rx-") if c.n > 2]
    bridge_can = of(bridge_pid, True, "recvfrom")
    bridge_sends = of(bridge_pid, True, "sendto")

    def first_after(series: list[Call], t: float, within: float) -> Call | None:
        """The first call of `series` (in the order they began) starting in [t, t + within)."""
        i = bisect.bisect_left(series, t, key=lambda c: c.start)
        return series[i] if i < len(series) and series[i].start < t + within else None

    rows = []
    last_tick = -np.inf
    for tick in rig_can:
        if tick.start - last_tick < period_ms / 2:  # a second write of the same tick's frames
            continue
        last_tick = tick.start
        zenoh = [c for c in rig_zenoh if abs(c.start - tick.start) < period_ms / 2]  # before or after, as the rig orders them
        if not zenoh:
            continue
        sent = zenoh[0].start
        first = min(sent, tick.start)
        zenoh_in = first_after(bridge_zenoh, sent, period_ms / 2)
        can_in = first_after(bridge_can, tick.start, period_ms / 2)
        if zenoh_in is None or can_in is None:
            continue
        # the command answers this tick only if it leaves before the next tick's states are read
        next_read = first_after(bridge_can, can_in.end + 0.05, np.inf)
        command = first_after(bridge_sends, can_in.end, min(period_ms, (next_read.start if next_read else np.inf) - can_in.end))
        if command is None:
            continue
        rows.append((zenoh_in.end - sent, can_in.end - tick.start, command.start - can_in.end, command.start - first))
    table = np.array(rows).reshape(-1, len(HOPS))
    return {hop: table[:, i] for i, hop in enumerate(HOPS)}


def _rehearsal_pids() -> tuple[int, int] | None:
    """(emulator, bridge) of the running rehearsal, from the process table."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"grapple.cli" in argv and b"rig-emulator" in argv:
            found["emulator"] = int(entry.name)
        elif b"grapple.cli" in argv and b"hil" in argv:
            found["bridge"] = int(entry.name)
    return (found["emulator"], found["bridge"]) if len(found) == 2 else None


def _threads(pids: tuple[int, ...]) -> dict[int, int]:
    return {int(tid): pid for pid in pids for tid in os.listdir(f"/proc/{pid}/task")}


def traced_rehearsal(seconds: float, cpus: tuple[int, ...], period_s: float) -> tuple[dict, dict[str, np.ndarray]]:
    """The secoc rehearsal with `perf trace` over TRACE_S in its middle: its summary, and HOPS per tick."""
    caught: dict = {}

    def trace() -> None:
        time.sleep(seconds / 2)
        pids = _rehearsal_pids()
        if pids is None:
            caught["error"] = "the rehearsal's processes were not found"
            return
        with tempfile.NamedTemporaryFile(suffix=".txt") as out:
            done = subprocess.run(["perf", "trace", "-a", "-e", "sendto,recvfrom", "-o", out.name, "sleep", str(TRACE_S)],
                                  capture_output=True, text=True)
            caught.update(pids=pids, tids=_threads(pids), text=Path(out.name).read_text(), perf=done)

    tracer = threading.Thread(target=trace, daemon=True)
    tracer.start()
    summary = rehearsal(seconds, cpus, "secoc", period_s=period_s)
    tracer.join()
    if "error" in caught:
        raise RehearsalFailed(caught["error"])
    if caught["perf"].returncode != 0:
        raise RehearsalFailed(f"perf trace failed: {caught['perf'].stderr.strip().splitlines()[-1:]}")
    emulator, bridge = caught["pids"]
    return summary, hops(parse_trace(caught["text"]), emulator, bridge, caught["tids"], period_s * 1e3)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args(argv)
    if shutil.which("perf") is None:
        print("bench/hil_hops.py needs perf (linux-tools): not found", file=sys.stderr)
        return 2
    console = Console(width=140)
    cpus = tuple(sorted(os.sched_getaffinity(0)))[:2]
    table = Table(title=f"secoc rehearsal, a tick hop by hop (p50 / p99, ms; perf trace over {TRACE_S:g} s of "
                        f"{args.seconds:.0f} s per period)")
    table.add_column("hop", justify="right")
    results = {}
    for period in PERIODS_S:
        console.print(f"rehearsal at {1 / period:.0f} Hz under perf trace ...")
        try:
            results[period] = traced_rehearsal(args.seconds, cpus, period)
        except RehearsalFailed as exc:
            console.print(f"[red]the rehearsal at {1 / period:.0f} Hz did not run:[/] {exc}")
            return 2
        table.add_column(f"{1 / period:.0f} Hz", justify="right")

    def cell(values: np.ndarray) -> str:
        return f"{np.percentile(values, 50):.3f} / {np.percentile(values, 99):.3f}" if len(values) else "-"

    for hop in HOPS:
        table.add_row(hop, *(cell(results[p][1][hop]) for p in PERIODS_S))
    table.add_row("ticks matched", *(str(len(results[p][1][HOPS[0]])) for p in PERIODS_S))
    for name, key in (("the bridge's pose transport (stamp to handler)", "pose_transport"),
                      ("the bridge's pose-to-command latency", "pose_to_command_latency")):
        table.add_row(name, *(f"{results[p][0]['timing'][key + '_p50_ms']:.3f} / {results[p][0]['timing'][key + '_p99_ms']:.3f}"
                              for p in PERIODS_S))
    console.print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
