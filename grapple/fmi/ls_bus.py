"""FMI-LS-BUS (CAN, network abstraction) as Grapple's master sees it: the bus operations written and read
by the same C as inside the network FMUs (fmu_src/ls_bus_can.c, through ctypes), and an FMU's CAN bus
terminal found in its terminalsAndIcons.xml and modelDescription.xml, checked as the layered standard
defines it (docs/fmi_ls_bus.md).
"""

from __future__ import annotations

import ctypes
import hashlib
import hmac
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree

from fmu_build.can_bus import BUS_FAULTS, COUNTERS, FED_BY_BUS, MANIFEST_PATH, BusProfile
from fmu_build.locations import PACKAGES
from fmu_build.native import compiled_library

SOURCE = PACKAGES / "fmu_src" / "ls_bus_can.c"
CFLAGS = ("-O2", "-std=c99", "-fPIC", "-Wall", "-Werror")
MIME_PREFIX = "application/org.fmi-standard.fmi-ls-bus.can"
NETWORK_TERMINAL = "org.fmi-ls-bus.network-terminal"
MEMBERS = ("Rx_Data", "Tx_Data", "Rx_Clock", "Tx_Clock")

FORMAT_ERROR, CAN_TRANSMIT, CANFD_TRANSMIT, CANXL_TRANSMIT = 0x01, 0x10, 0x11, 0x12
CONFIRM, ARBITRATION_LOST, BUS_ERROR = 0x20, 0x30, 0x31
CONFIGURATION, STATUS, WAKEUP = 0x40, 0x41, 0x42
CAN_BAUDRATE, CANFD_BAUDRATE, CANXL_BAUDRATE, ARBITRATION_LOST_BEHAVIOR = 1, 2, 3, 4
BUFFER_AND_RETRANSMIT, DISCARD_AND_NOTIFY = 1, 2
ERROR_ACTIVE, ERROR_PASSIVE, BUS_OFF = 1, 2, 3
NAMES = {FORMAT_ERROR: "Format Error", CAN_TRANSMIT: "CAN Transmit", CANFD_TRANSMIT: "CAN FD Transmit",
         CANXL_TRANSMIT: "CAN XL Transmit", CONFIRM: "Confirm", ARBITRATION_LOST: "Arbitration Lost",
         BUS_ERROR: "Bus Error", CONFIGURATION: "Configuration", STATUS: "Status", WAKEUP: "Wakeup"}


# Grapple's network FMUs (fmu_build/can_bus.py): the planner's readings its bus terminal sets (outputs of
# it), the counters both terminals keep, and the planner's bus_fault codes with what each means
NETWORK_PLANNER_READINGS = FED_BY_BUS["planner"]
TERMINAL_COUNTERS = tuple(name for name, _ in COUNTERS)
BUS_FAULT_REASONS = {int(code): text for code, text in BUS_FAULTS}


class _Operation(ctypes.Structure):  # ls_bus_can.h's lsb_operation
    _fields_ = [("op", ctypes.c_uint32), ("id", ctypes.c_uint32), ("ide", ctypes.c_uint8), ("rtr", ctypes.c_uint8),
                ("brs", ctypes.c_uint8), ("esi", ctypes.c_uint8), ("sec", ctypes.c_uint8), ("sdt", ctypes.c_uint8),
                ("vcid", ctypes.c_uint8), ("af", ctypes.c_uint32), ("error_code", ctypes.c_uint8),
                ("error_flag", ctypes.c_uint8), ("is_sender", ctypes.c_uint8), ("status", ctypes.c_uint8),
                ("parameter", ctypes.c_uint8), ("value", ctypes.c_uint32), ("data_length", ctypes.c_uint16),
                ("data", ctypes.POINTER(ctypes.c_uint8))]


class _Buffer(ctypes.Structure):
    _fields_ = [("bytes", ctypes.POINTER(ctypes.c_uint8)), ("capacity", ctypes.c_size_t), ("used", ctypes.c_size_t)]


_SCALARS = tuple(name for name, _ in _Operation._fields_ if name not in ("data", "data_length"))  # Operation's but data

_library: ctypes.CDLL | None = None


def _lib() -> ctypes.CDLL:
    global _library
    if _library is None:
        lib = ctypes.CDLL(str(compiled_library(SOURCE, CFLAGS, (SOURCE.with_suffix(".h"),))))
        lib.lsb_write.argtypes = [ctypes.POINTER(_Buffer), ctypes.POINTER(_Operation)]
        lib.lsb_read.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.POINTER(ctypes.c_size_t),
                                 ctypes.POINTER(_Operation)]
        _library = lib
    return _library


@dataclass(frozen=True)
class Operation:
    """One bus operation; `op` says which fields mean something (ls_bus_can.h)."""

    op: int
    id: int = 0
    ide: int = 0
    rtr: int = 0
    brs: int = 0
    esi: int = 0
    sec: int = 0
    sdt: int = 0
    vcid: int = 0
    af: int = 0
    error_code: int = 0
    error_flag: int = 0
    is_sender: int = 0
    status: int = 0
    parameter: int = 0
    value: int = 0
    data: bytes = field(default=b"")

    @property
    def name(self) -> str:
        return NAMES.get(self.op, f"operation 0x{self.op:X}")


def transmit(frame_id: int, data: bytes, extended: bool = False, remote: bool = False) -> Operation:
    return Operation(CAN_TRANSMIT, id=frame_id, ide=int(extended), rtr=int(remote), data=bytes(data))


def encode(operations: list[Operation]) -> bytes:
    """The operations as Tx_Data or Rx_Data bytes; ValueError names the first one the standard does not allow."""
    lib = _lib()
    size = sum(32 + len(o.data) for o in operations)
    store = (ctypes.c_uint8 * max(1, size))()
    buffer = _Buffer(store, size, 0)
    for o in operations:
        data = (ctypes.c_uint8 * max(1, len(o.data))).from_buffer_copy(o.data.ljust(1, b"\0"))
        c_op = _Operation(**{k: getattr(o, k) for k in _SCALARS}, data_length=len(o.data), data=data)
        if len(o.data) > 0xFFFF or lib.lsb_write(ctypes.byref(buffer), ctypes.byref(c_op)) != 0:
            raise ValueError(f"{o.name}: not a well-formed FMI-LS-BUS CAN operation: {o}")
    return bytes(store[: buffer.used])


def decode(data: bytes) -> list[Operation]:
    """Every operation in Tx_Data or Rx_Data bytes, in order; what is not well formed comes back as the
    Format Error that answers it (its data: the refused bytes)."""
    lib = _lib()
    out, pos, c_op = [], ctypes.c_size_t(0), _Operation()
    while lib.lsb_read(data, len(data), ctypes.byref(pos), ctypes.byref(c_op)) != 0:
        payload = ctypes.string_at(c_op.data, c_op.data_length) if c_op.data_length else b""
        out.append(Operation(**{k: getattr(c_op, k) for k in _SCALARS}, data=payload))
    return out


@dataclass(frozen=True)
class NetworkSetup:
    """What Grapple's network FMUs are given before initialization: their parameters (bus_profile) and,
    for the secoc profile, the key (bus_key)."""

    parameters: dict
    key: bytes | None = None


def initialize_fmu(fmu, parameters: dict, network: NetworkSetup | None) -> None:
    """Initialize an instantiated FMU (a grapple.fmi.fmu.PlannerFmu) at t = 0 with `parameters`; a network
    FMU (`network` given) gets its key first and its setup's parameters beside these."""
    if network is not None:
        if network.key is not None:
            vr = next(v.valueReference for v in fmu.md.modelVariables if v.name == "bus_key")
            fmu.slave.setBinary([vr], [network.key])
        parameters = parameters | network.parameters
    fmu.initialize(0.0, parameters)


def network_setup(scenario) -> NetworkSetup | None:
    """A scenario's network FMUs' setup (scenario.bus); None off the bus. The secoc profile's key is the
    run's own, derived from its seed: the MACs are real, the secret is no secret (a co-simulation has no
    one to keep it from), and a run repeats bit for bit."""
    if scenario.bus_terminal is None:
        return None
    if scenario.bus["profile"] == "plain":
        return NetworkSetup({"bus_profile": int(BusProfile.PLAIN)})
    key = hmac.new(b"grapple co-simulation bus key", scenario.seed.to_bytes(8, "big"), hashlib.sha256).digest()
    return NetworkSetup({"bus_profile": int(BusProfile.SECOC)}, key)


class TerminalError(ValueError):
    """An FMU without a usable CAN bus terminal; the message says what is missing."""


@dataclass(frozen=True)
class CanTerminal:
    """An FMU's CAN bus terminal: its name and the value references of its four members."""

    name: str
    rx_data: int
    tx_data: int
    rx_clock: int
    tx_clock: int
    mime_type: str
    variables: dict[str, str] = field(default_factory=dict)  # member name (Rx_Data, ...) -> the FMU's variable name
    deviations: tuple[str, ...] = ()  # where the FMU departs from the layered standard in ways the master tolerates


def can_terminal(fmu: str | Path) -> CanTerminal:
    """The one CAN bus terminal of a network FMU, as terminalsAndIcons.xml lists it, with its members'
    types, causalities, clocks and MIME type checked against modelDescription.xml. Tolerated, and said
    in `deviations`: member names that carry the terminal's name (`Channel.Rx_Data` for `Rx_Data`),
    hasEventMode="false", no layered-standard manifest (what the Rust fmi-export 0.3.0 writes)."""
    path = Path(fmu)
    with zipfile.ZipFile(path) as z:
        names = set(z.namelist())
        md = ElementTree.fromstring(z.read("modelDescription.xml"))
        icons = "terminalsAndIcons/terminalsAndIcons.xml"
        if icons not in names:
            raise TerminalError(f"{path.name} has no {icons}: it declares no bus terminal")
        terminals = ElementTree.fromstring(z.read(icons))
    deviations = [] if MANIFEST_PATH in names else [f"no {MANIFEST_PATH}"]
    cosim = md.find("CoSimulation")
    if cosim is not None and cosim.get("hasEventMode") != "true":
        deviations.append('hasEventMode is not "true" (a network FMU\'s clocks need event mode)')
    found = [t for t in terminals.iter("Terminal") if t.get("terminalKind") == NETWORK_TERMINAL]
    variables = {v.get("name"): v for v in md.find("ModelVariables")}
    by_vr = {v.get("valueReference"): v for v in variables.values()}
    cans = []
    for terminal in found:
        members = {}
        for m in terminal.findall("TerminalMemberVariable"):
            member = m.get("memberName")
            if member.startswith(f"{terminal.get('name')}.") and member.split(".", 1)[1] in MEMBERS:
                deviations.append(f"memberName {member} (the standard's is {member.split('.', 1)[1]})")
                member = member.split(".", 1)[1]
            members[member] = m.get("variableName")
        rx = variables.get(members.get("Rx_Data", ""))
        if rx is not None and (rx.get("mimeType") or "").startswith(MIME_PREFIX):
            cans.append((terminal, members))
    if len(cans) != 1:
        raise TerminalError(f"{path.name} has {len(cans)} CAN bus terminals ({NETWORK_TERMINAL} with a CAN Rx_Data); "
                            "the master connects FMUs with exactly one")
    terminal, members = cans[0]
    wanted = {"Rx_Data": ("Binary", "input"), "Tx_Data": ("Binary", "output"), "Rx_Clock": ("Clock", "input"),
              "Tx_Clock": ("Clock", "output")}
    vrs = {}
    for member, (tag, causality) in wanted.items():
        var = variables.get(members.get(member, ""))
        if var is None:
            raise TerminalError(f"{path.name}: terminal {terminal.get('name')} has no {member} variable")
        if var.tag != tag or var.get("causality") != causality:
            raise TerminalError(f"{path.name}: {var.get('name')} ({member}) is a {var.get('causality')} {var.tag}, "
                                f"the layered standard needs a {causality} {tag}")
        vrs[member] = int(var.get("valueReference"))
    for data, clock in (("Rx_Data", "Rx_Clock"), ("Tx_Data", "Tx_Clock")):
        clocked = by_vr.get((variables[members[data]].get("clocks") or "").strip())
        if clocked is None or clocked.get("name") != members[clock]:
            raise TerminalError(f"{path.name}: {members[data]} is not clocked by {members[clock]}")
    return CanTerminal(terminal.get("name"), vrs["Rx_Data"], vrs["Tx_Data"], vrs["Rx_Clock"], vrs["Tx_Clock"],
                       variables[members["Rx_Data"]].get("mimeType"), {m: members[m] for m in MEMBERS}, tuple(deviations))
