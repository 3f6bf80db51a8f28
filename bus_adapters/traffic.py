"""What crossed the rig's buses, byte for byte, for the run's record: every CAN frame the bridge sent
or received and every Zenoh sample it received, with the time it saw each (seconds on the bridge's
monotonic clock since the record began). Appends only: the bus threads and the loop add to it
without a lock (a list append is atomic), the record is written once the run is over."""

from __future__ import annotations

import time
from dataclasses import dataclass, field


@dataclass
class Traffic:
    t0: float = field(default_factory=time.monotonic)
    frames: list[tuple[float, int, bool, bool, bytes]] = field(default_factory=list)  # t, id, extended, sent, data
    samples: list[tuple[float, str, bytes]] = field(default_factory=list)  # t, key, payload

    def frame(self, msg, sent: bool) -> None:
        """A python-can Message the bridge sent (sent=True) or received."""
        self.frames.append((time.monotonic() - self.t0, msg.arbitration_id, msg.is_extended_id, sent, bytes(msg.data)))

    def sample(self, key: str, payload: bytes) -> None:
        self.samples.append((time.monotonic() - self.t0, key, payload))
