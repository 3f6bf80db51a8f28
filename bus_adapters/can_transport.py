"""Which CAN bus a process opens: python-can's own configuration (interface, channel) selects it.

- `socketcan` on the rig and on Linux hosts with vcan (e.g. channel `vcan0`): both sides open it directly.
- `virtual`: within one process (unit tests).
- Across processes on a kernel without CAN (the default here): the rig emulator serves its in-process
  `virtual` channel on loopback with python-can-remote's server, and the bridge opens python-can's
  `remote` interface on `ws://127.0.0.1:<port>/`. The server listens on 127.0.0.1 only.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import can

DEFAULT_REMOTE_PORT = 54701
DEFAULT_VIRTUAL_CHANNEL = "grapple_rig"


@dataclass(frozen=True)
class BusConfig:
    interface: str
    channel: str

    def describe(self) -> str:
        return f"{self.interface}:{self.channel}"


def emulator_bus_config(interface: str | None, channel: str | None) -> BusConfig:
    """The emulator's side: given options, or the in-process virtual channel that it serves on loopback."""
    if interface is None:
        return BusConfig("virtual", channel or DEFAULT_VIRTUAL_CHANNEL)
    return BusConfig(interface, channel or ("vcan0" if interface == "socketcan" else DEFAULT_VIRTUAL_CHANNEL))


def bridge_bus_config(interface: str | None, channel: str | None, port: int = DEFAULT_REMOTE_PORT) -> BusConfig:
    """The bridge's side: given options, or the emulator's loopback server."""
    if interface is None:
        return BusConfig("remote", channel or f"ws://127.0.0.1:{port}/")
    return BusConfig(interface, channel or ("vcan0" if interface == "socketcan" else DEFAULT_VIRTUAL_CHANNEL))


def open_bus(config: BusConfig) -> can.BusABC:
    """A python-can bus for the configuration; a clear error when it cannot be opened."""
    try:
        return can.Bus(interface=config.interface, channel=config.channel, receive_own_messages=False)
    except (OSError, can.CanError, ValueError, ImportError) as exc:
        raise ConnectionError(f"cannot open CAN bus {config.describe()}: {exc}") from exc


class LoopbackCanServer:
    """python-can-remote's server for an in-process virtual channel, on 127.0.0.1 only, in a thread."""

    def __init__(self, channel: str = DEFAULT_VIRTUAL_CHANNEL, port: int = DEFAULT_REMOTE_PORT):
        from can_remote.server import RemoteServer

        try:
            self.server = RemoteServer(host="127.0.0.1", port=port, interface="virtual", channel=channel)
        except OSError as exc:
            raise ConnectionError(f"cannot serve CAN on 127.0.0.1:{port}: {exc.strerror or exc} (another rig "
                                  f"emulator? the port is the scenario's hil.can_remote_port)") from exc
        self.port = self.server.server_port
        self._thread = threading.Thread(target=self.server.serve_forever, name="can-remote-server", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self._thread.join(timeout=2)
