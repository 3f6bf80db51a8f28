"""Real-time scheduling for the HIL processes, as a rig's control computer runs its loop: SCHED_FIFO
at a fixed priority (the loop preempts anything at normal priority on its CPU; threads started after
it inherit it, so the transports' receive threads do too), memory locked (mlockall: no page fault
stalls the loop), the CPU of --cpu, and the CPUs kept out of their idle states while the process runs
(/dev/cpu_dma_latency held at 0 us, as cyclictest does: a CPU woken from an idle state, or a virtual
CPU its host descheduled while it idled, starts the loop's tick late and with cold caches; it costs
power, on every CPU, which is why --allow-idle-states leaves them be). Where the machine refuses (no
CAP_SYS_NICE, an RLIMIT_RTPRIO of 0, no CAP_IPC_LOCK and a low RLIMIT_MEMLOCK, no write access to
/dev/cpu_dma_latency), it says so once and runs on at normal priority.

Threads that work for the loop (the record writer) step one priority below it (`below_the_loop()`): the
loop preempts them, and processes at normal priority do not, for a thread preempted while it holds
the interpreter would keep the loop waiting for it (a priority inversion through the GIL).
Inside the loop (`loop_begins` to `loop_ends`, real-time or not) the collector is off and the
interpreter hands over between threads every 0.1 ms instead of 5: a loop thread woken while the
writer thread or a transport's callback runs Python waits for the interpreter at most that long.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import struct
import sys
import time
from collections.abc import Iterator

# below the kernel's own threaded interrupts (50) on a PREEMPT_RT kernel would starve them: above
# them, as ros2_control's realtime loop documents; the emulator one below the bridge
BRIDGE_PRIORITY, RIG_PRIORITY = 80, 79
MCL_CURRENT, MCL_FUTURE = 1, 2
NOT_ASKED = {"policy": "SCHED_OTHER", "asked": False}  # what a process run without --realtime reports
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"  # the kernel's PM QoS limit on CPU wake-up latency (us)
_cpu_latency_hold: list[int] = []  # the open file that holds the limit: the kernel drops it when it closes
LOOP_SWITCH_INTERVAL_S = 1e-4
_DEFAULT_SWITCH_INTERVAL_S = sys.getswitchinterval()


def enter_realtime(priority: int, hold_cpus_awake: bool = True) -> dict:
    """SCHED_FIFO at `priority` for this thread (and the threads it starts), mlockall and, with
    `hold_cpus_awake`, the CPUs' wake-up latency held at 0 for the life of the process; what was
    granted and what refused, for summary.json (timing.realtime) and one line to the console."""
    granted: dict = {"policy": "SCHED_OTHER", "priority": 0, "memory_locked": False, "cpus_held_awake": False,
                     "refused": []}
    if hold_cpus_awake:
        try:
            hold_cpu_latency(0)
            granted["cpus_held_awake"] = True
        except OSError as exc:
            granted["refused"].append(f"{CPU_LATENCY_DEVICE} ({exc.strerror or exc}: needs write access to it; "
                                      "--allow-idle-states does not ask)")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        granted.update(policy="SCHED_FIFO", priority=priority)
    except (PermissionError, OSError) as exc:
        granted["refused"].append(f"SCHED_FIFO {priority} ({exc.strerror or exc}: needs CAP_SYS_NICE or an RLIMIT_RTPRIO "
                                  f"of at least {priority})")
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        granted["memory_locked"] = True
    else:
        granted["refused"].append(f"mlockall ({os.strerror(ctypes.get_errno())}: needs CAP_IPC_LOCK or a larger "
                                  "RLIMIT_MEMLOCK)")
    return granted


def _latency_request(microseconds: int) -> int:
    """An open request to the kernel for CPU wake-up latency at most `microseconds`, held while the
    file is open (OSError where the device is missing or not writable)."""
    fd = os.open(CPU_LATENCY_DEVICE, os.O_WRONLY | os.O_CLOEXEC)
    try:
        os.write(fd, struct.pack("=i", microseconds))  # the kernel reads a native s32
    except OSError:
        os.close(fd)
        raise
    return fd


def hold_cpu_latency(microseconds: int) -> None:
    """Hold every CPU's wake-up latency at most `microseconds` until this process ends (OSError where
    the device is missing or not writable). At 0 the kernel's idle loop polls rather than halts."""
    if not _cpu_latency_hold:
        _cpu_latency_hold.append(_latency_request(microseconds))


@contextlib.contextmanager
def cpu_latency_held(microseconds: int) -> Iterator[None]:
    """As hold_cpu_latency, for the block only (a benchmark's measurement beside a rehearsal's)."""
    fd = _latency_request(microseconds)
    try:
        yield
    finally:
        os.close(fd)


def stage_budget(rows, names: tuple[str, ...], skip: int) -> dict:
    """A loop's time by stage (`rows`: seconds, a row per cycle, a column per name, the first `skip`
    rows left out, as the loops' statistics leave out their first cycles): p50 and p99 in
    microseconds, by name; {} when no cycle is left."""
    import numpy as np

    rows = np.asarray(rows)[skip:] * 1e6
    if not len(rows):
        return {}
    return {name: {"p50": round(float(np.percentile(rows[:, i], 50)), 1),
                   "p99": round(float(np.percentile(rows[:, i], 99)), 1)} for i, name in enumerate(names)}


def loop_begins() -> None:
    """This process set for its control loop: garbage collected once, then the collector off (the loops
    make no reference cycles) and the short switch interval."""
    gc.collect()
    gc.disable()
    sys.setswitchinterval(LOOP_SWITCH_INTERVAL_S)


def loop_ends() -> None:
    """The loop is over (or never began): collector, switch interval and this thread's priority as usual."""
    gc.enable()
    sys.setswitchinterval(_DEFAULT_SWITCH_INTERVAL_S)
    normal_priority()


def below_the_loop() -> None:
    """This thread (started by a real-time loop, so at its priority) one priority below it; a no-op at
    normal priority."""
    if os.sched_getscheduler(0) == os.SCHED_FIFO:
        priority = os.sched_getparam(0).sched_priority
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(priority - 1, 1)))


def normal_priority() -> None:
    """This thread back at normal priority (a no-op where it never left it)."""
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def describe(granted: dict) -> str:
    if not granted["refused"]:
        awake = ", CPUs held out of idle states" if granted["cpus_held_awake"] else ""
        return f"real-time: SCHED_FIFO priority {granted['priority']}, memory locked{awake}"
    done = f"SCHED_FIFO priority {granted['priority']}" if granted["policy"] == "SCHED_FIFO" else "normal priority"
    return f"real-time partly refused, running at {done}: " + "; ".join(granted["refused"])


def wait_until(instant: float, lead_s: float) -> None:
    """Return at `instant` (time.monotonic()), not a wake-up's latency after it (a sleep here ends 0.11
    ms late at the median, 0.26 ms at p99): sleep until `lead_s` before, then spin. The spin yields the
    CPU at every turn, so the process's other threads at the loop's own SCHED_FIFO priority (the
    transports', which do not time-slice with it) still run."""
    if (early := instant - lead_s - time.monotonic()) > 0:
        time.sleep(early)
    while time.monotonic() < instant:
        os.sched_yield()
