"""grapple export-can RUN.mcap: a HIL run's CAN traffic (/can/frames of its run.mcap) in python-can's
log formats, ASC or BLF, for CAN tools (CANalyzer, BUSMASTER, SavvyCAN, python-can's own readers)."""

from __future__ import annotations

from pathlib import Path

import can

from grapple.mcap_record import CAN_TOPIC
from grapple.replay import MCAP_MAGIC, ReplayError

WRITERS = {"asc": can.ASCWriter, "blf": can.BLFWriter}


def export_can(record: Path, out: Path, fmt: str) -> int:
    """Write the record's CAN frames to `out` in `fmt`; how many. ReplayError (with the reason) for a
    file that is not an MCAP run record or holds no CAN frames."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    record = Path(record)
    if not record.is_file() or record.read_bytes()[: len(MCAP_MAGIC)] != MCAP_MAGIC:
        raise ReplayError(f"{record}: not an MCAP file")
    frames = []
    with open(record, "rb") as f:
        try:
            for _, _, message, frame in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    topics=[CAN_TOPIC]):
                frames.append(can.Message(timestamp=message.log_time / 1e9, arbitration_id=frame.id,
                                          is_extended_id=frame.is_extended, is_rx=not frame.transmitted,
                                          data=bytes(frame.data), channel=0))
        except (McapError, EOFError, ValueError, KeyError) as exc:
            raise ReplayError(f"{record}: truncated or damaged MCAP ({type(exc).__name__}: {exc})") from None
    if not frames:
        raise ReplayError(f"{record}: holds no CAN frames ({CAN_TOPIC}: only HIL bridge records have them)")
    writer = WRITERS[fmt](str(out))
    try:
        for msg in frames:
            writer.on_message_received(msg)
    finally:
        writer.stop()
    return len(frames)
