"""The joint bus on CAN (transport "can", bus_adapters/transports.py): the bridge's JointLink and the
rig's DriveSet on one python-can bus, in the CAN profile of hil.can_profile (secoc: signed with the rig
key; plain: CRC only). Without --can-interface the rig serves its in-process bus on loopback through
the authenticated CAN link (bus_adapters/can_link.py) and the bridge connects to it.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

from bus_adapters.transports import BRIDGE, RigFacts

# python-can, cantools and the codecs load when a side opens (configure, open_*), not for --help


def add_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--can-interface", help="python-can interface (socketcan, virtual, ...); "
                        "default: the cross-process loopback transport")
    parser.add_argument("--can-channel", help="python-can channel (vcan0, tcp://127.0.0.1:54701 for the link, ...)")


@dataclass(frozen=True)
class CanSettings:
    bus: object  # bus_adapters.can_transport.BusConfig
    key: bytes | None  # the rig key (secoc, or a served link), None for a plain bus of its own
    serve: bool  # the rig's side serves its in-process bus on loopback


def configure(options: argparse.Namespace, hil: dict, role: str, log=print) -> CanSettings:
    """The bus to open, and the rig key it needs (loaded here: a missing or loose key is said at once;
    only the rig's side creates it)."""
    from bus_adapters.can_link import load_or_create_key
    from bus_adapters.can_transport import bridge_bus_config, emulator_bus_config

    profile = hil["can_profile"]
    if role == BRIDGE:
        bus = bridge_bus_config(options.can_interface, options.can_channel, hil["can_remote_port"], options.can_key,
                                profile)
        key = load_or_create_key(bus.key_file, create=False) if profile == "secoc" else None
        return CanSettings(bus, key, serve=False)
    bus = emulator_bus_config(options.can_interface, options.can_channel, options.can_key)
    serve = options.can_interface is None
    key = load_or_create_key(bus.key_file, create=True) if serve or profile == "secoc" else None
    return CanSettings(bus, key, serve)


def open_bridge(settings: CanSettings, rig: RigFacts):
    """The bridge's JointLink (bus_adapters/bridge_io.py), once the rig's bus answers (retried until
    hil.startup_timeout_s)."""
    import numpy as np

    from bus_adapters.bridge_io import JointLink
    from bus_adapters.can_protocol import bridge_side

    hil, n, profile = rig.hil, rig.n_joints, rig.hil["can_profile"]
    if profile == "plain":
        rig.log("HIL bridge: WARNING: CAN profile 'plain' (hil.can_profile): command and state frames carry no MAC, "
                "anyone on the bus can drive the joints or feed the planner")
    rig.log(f"HIL bridge: CAN {settings.bus.describe()}; waiting up to {hil['startup_timeout_s']:g} s for the rig "
            "(hil.startup_timeout_s)")
    bus = _connect(settings.bus, hil["startup_timeout_s"])
    link = JointLink(bus, n, _transmit_faults(rig), seed=rig.seed, side=bridge_side(profile, settings.key, n),
                     traffic=rig.traffic, qd_max=np.asarray(rig.qd_max))
    rig.stack.callback(link.close)
    warm = bridge_side(profile, settings.key, n)  # the codecs' first use is slow: warm them off the loop (throwaway)
    for j in range(1, n + 1):
        warm.joint_command(j, 0.0)
    warm.gripper_command(False)
    return link


def _connect(config, timeout_s: float):
    """Open the bus, retrying while the emulator's loopback server comes up."""
    from bus_adapters.can_transport import open_bus

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return open_bus(config)
        except ConnectionError as exc:
            if time.monotonic() > deadline:
                raise ConnectionError(f"{exc} (is the rig, or `grapple rig-emulator`, up?)") from exc
            time.sleep(0.2)


def _transmit_faults(rig: RigFacts) -> list:
    """The scenario's faults on the bridge's command frames (can_loss, can_corrupt, can_delay)."""
    from bus_adapters.bridge_io import TransmitFaults

    out = []
    for f in rig.faults_of("can_loss", "can_corrupt", "can_delay"):
        window = {"start_s": f["start_s"], "end_s": f["end_s"]}
        if f["kind"] == "can_loss":
            out.append(TransmitFaults(loss=f["probability"], **window))
        elif f["kind"] == "can_corrupt":
            out.append(TransmitFaults(corrupt=f["probability"], **window))
        else:
            out.append(TransmitFaults(delay_s=f["delay_s"], **window))
    return out


def open_rig(settings: CanSettings, rig: RigFacts):
    """The rig's drives (bus_adapters/drives.py CanDrives), serving the loopback link when asked."""
    from bus_adapters.drives import CanDrives

    return CanDrives(settings, rig)
