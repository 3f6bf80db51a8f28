"""grapple export-can RUN.mcap: a HIL run's CAN traffic, or a co-simulation's on FMI-LS-BUS (/can/frames of
its run.mcap), in python-can's log formats, ASC or BLF, for CAN tools (CANalyzer, BUSMASTER, SavvyCAN,
python-can's own readers)."""

from __future__ import annotations

from pathlib import Path

import can

from grapple.records.mcap_record import CAN_TOPIC
from grapple.records.replay import ReplayError, decoded_messages

WRITERS = {"asc": can.ASCWriter, "blf": can.BLFWriter}


def export_can(record: Path, out: Path, fmt: str) -> int:
    """Write the record's CAN frames to `out` in `fmt`; how many. ReplayError (with the reason) for a
    file that is not an MCAP run record or holds no CAN frames."""
    _, messages = decoded_messages(record, [CAN_TOPIC])
    frames = [can.Message(timestamp=message.log_time / 1e9, arbitration_id=frame.id, is_extended_id=frame.is_extended,
                          is_rx=not frame.transmitted, data=bytes(frame.data), channel=0) for _, message, frame in messages]
    if not frames:
        raise ReplayError(f"{record}: holds no CAN frames ({CAN_TOPIC}: HIL bridge records and runs on FMI-LS-BUS have them)")
    writer = WRITERS[fmt](str(out))
    try:
        for msg in frames:
            writer.on_message_received(msg)
    finally:
        writer.stop()
    return len(frames)
