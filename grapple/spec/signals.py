"""SIGINT and SIGTERM as an operator's request to stop: runs (co-simulations, the HIL bridge and the
rig emulator) end cleanly on the first signal, with their records up to it, and are abandoned on the second."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable


class RunAbandoned(BaseException):
    """The operator's second stop: the run is abandoned, nothing more is written. Not a
    KeyboardInterrupt, which CPython would turn into a death by SIGINT at exit even once handled."""


class StopOnSignal:
    """While entered, the first SIGINT or SIGTERM sets `reason` ("operator stop (SIGINT)") and calls
    `announce` with it; a second raises RunAbandoned. The previous handlers come back on exit."""

    def __init__(self, announce: Callable[[str], None] | None = None):
        self.reason: str | None = None
        self._announce = announce
        self._previous: dict = {}

    def _handle(self, signum, _frame) -> None:
        if self.reason is not None:
            raise RunAbandoned(self.reason)
        self.reason = f"operator stop ({signal.Signals(signum).name})"
        if self._announce is not None:
            self._announce(self.reason)

    def __enter__(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():  # handlers can only be set there
            self._previous = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
