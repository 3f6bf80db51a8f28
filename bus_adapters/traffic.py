"""What crossed the rig's buses, byte for byte, for the run's record: every CAN frame the bridge sent
or received and every Zenoh sample it received, with the time it saw each (seconds on the bridge's
monotonic clock since the record began). The bus threads and the loop append without a lock, and the
record takes what has come in a block at a time (a deque's append and popleft are atomic), so a long
rig day does not pile up in memory."""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field


@dataclass
class Traffic:
    t0: float = field(default_factory=time.monotonic)
    frames: deque[tuple[float, int, bool, bool, bytes]] = field(default_factory=deque)  # t, id, extended, sent, data
    samples: deque[tuple[float, str, bytes]] = field(default_factory=deque)  # t, key, payload

    def frame_array(self, frames, sent: bool) -> None:
        """A frame array (bus_adapters.frame_core) the bridge sent or received, all at one time."""
        t, data = time.monotonic() - self.t0, frames["data"].tobytes()
        for i, (ident, ext, dlc) in enumerate(zip(frames["id"].tolist(), frames["extended"].tolist(),
                                                 frames["dlc"].tolist(), strict=True)):
            self.frames.append((t, ident, bool(ext), sent, data[8 * i:8 * i + dlc]))

    def sample(self, key: str, payload: bytes) -> None:
        self.samples.append((time.monotonic() - self.t0, key, payload))

    def take(self) -> tuple[list, list]:
        """The frames and samples that came since the last take, in order of arrival."""
        return _drain(self.frames), _drain(self.samples)


def _drain(queue: deque) -> list:
    return [queue.popleft() for _ in range(len(queue))]  # only what is there now: the bus threads go on adding
