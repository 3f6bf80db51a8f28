"""Which CAN bus a process opens: python-can's own configuration (interface, channel) selects it.

- `socketcan` on the rig and on Linux hosts with vcan (e.g. channel `vcan0`): both sides open it directly.
- `virtual`: within one process (unit tests).
- Across processes on a kernel without CAN (the default here): the rig emulator serves its in-process
  `virtual` channel on loopback with the authenticated CAN link (`bus_adapters.can_link`), and the
  bridge opens it as interface `grapple`, channel `tcp://127.0.0.1:<port>`, proving it holds the rig
  key. The server listens on 127.0.0.1 only and serves CAN frames and nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can

from bus_adapters.can_link import CanLinkBus, KeyFileError

DEFAULT_REMOTE_PORT = 54701
DEFAULT_VIRTUAL_CHANNEL = "grapple_rig"
LINK_INTERFACE = "grapple"


@dataclass(frozen=True)
class BusConfig:
    interface: str
    channel: str
    key_file: Path | None = None  # the rig key of a CAN link (default: can_link.default_key_path())
    profile: str = "secoc"  # the CAN profile the link's handshake announces (hil.can_profile)

    def describe(self) -> str:
        return f"{self.interface}:{self.channel}"


def emulator_bus_config(interface: str | None, channel: str | None, key_file: Path | None = None) -> BusConfig:
    """The emulator's side: given options, or the in-process virtual channel that it serves on loopback."""
    if interface is None:
        return BusConfig("virtual", channel or DEFAULT_VIRTUAL_CHANNEL, key_file)
    return BusConfig(interface, channel or ("vcan0" if interface == "socketcan" else DEFAULT_VIRTUAL_CHANNEL), key_file)


def bridge_bus_config(interface: str | None, channel: str | None, port: int = DEFAULT_REMOTE_PORT,
                      key_file: Path | None = None, profile: str = "secoc") -> BusConfig:
    """The bridge's side: given options, or the emulator's authenticated loopback link."""
    if interface is None:
        return BusConfig(LINK_INTERFACE, channel or f"tcp://127.0.0.1:{port}", key_file, profile)
    return BusConfig(interface, channel or ("vcan0" if interface == "socketcan" else DEFAULT_VIRTUAL_CHANNEL), key_file,
                     profile)


def open_bus(config: BusConfig) -> can.BusABC:
    """A python-can bus for the configuration; a clear error when it cannot be opened (a key file that
    is not private and a CAN profile the rig does not speak are raised as they are: no retry mends them)."""
    try:
        if config.interface == LINK_INTERFACE:
            return CanLinkBus(config.channel, key_file=str(config.key_file) if config.key_file else None,
                              profile=config.profile)
        return can.Bus(interface=config.interface, channel=config.channel, receive_own_messages=False)
    except KeyFileError:
        raise
    except (OSError, can.CanError, ValueError, ImportError) as exc:
        raise ConnectionError(f"cannot open CAN bus {config.describe()}: {exc}") from exc
