"""A loaded machine for the tests that must hold on one: busy processes at normal priority."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Iterator


@contextlib.contextmanager
def busy_cpus(per_cpu: int = 2) -> Iterator[None]:
    """`per_cpu` processes per CPU of this one's affinity that keep it busy, each stopped by its PID."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(per_cpu * len(os.sched_getaffinity(0)))]
    try:
        yield
    finally:
        for hog in hogs:
            os.kill(hog.pid, signal.SIGKILL)
            hog.wait()
