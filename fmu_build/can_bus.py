"""The CAN bus terminal of a network FMU (FMI-LS-BUS 1.0.0-beta.1, `build.py --bus can`, FMI 3 only).

An FMU built with it exchanges the rig's DBC frames (either profile, its bus_profile: plain, or secoc
with the rig key bus_key) as LS-BUS operations in two clocked binary variables, as the layered
standard's network abstraction defines them:
- the planner FMU is the bridge's side: joint and gripper commands out; the drives' states in, which
  set its q, qd and grasp_confirmed (outputs of this FMU: what it read from the bus), with the HIL
  bridge's health rules raising stop_request;
- the plant FMU is the drives' side: commands in (its qd_cmd and close_gripper become outputs: what
  the drives apply), the drives' states out.
This module turns a model (builder.FmuModel) into its bus variant: the variable table, the C defines
of the terminal (fmu_src/can_terminal.c: where its variables live, both DBC files' layouts from
cantools), the terminal's variables in modelDescription.xml, terminalsAndIcons/terminalsAndIcons.xml
and extra/org.fmi-standard.fmi-ls-bus/fmi-ls-manifest.xml.
"""

from __future__ import annotations

from dataclasses import replace
from enum import IntEnum

from bus_adapters.dbc import (
    BRIDGE_NODE,
    COMMAND_SYNC_BASE,
    ENABLE_ID,
    GRIPPER_COMMAND_ID,
    GRIPPER_NODE,
    GRIPPER_STATE_ID,
    HEARTBEAT_BASE,
    JOINT_COMMAND_BASE,
    JOINT_RATE_BASE,
    JOINT_STATE_BASE,
    MAX_JOINTS,
    SESSION_ENABLE_BASE,
    STATE_SYNC_BASE,
    database,
)
from controller.variables import Variable, ranged_variable

BUSES = ("can",)


class BusProfile(IntEnum):
    """The DBC profile a network FMU's terminal speaks (its bus_profile; docs/can_bus.md)."""

    PLAIN = 0  # rolling counters and CRC-8
    SECOC = 1  # freshness and MACs under keys derived from the rig key (bus_key)

LS_BUS_VERSION = "1.0.0-beta.1"
# the manifest's description, fixed by the layered standard's schema (fmi3LayeredStandardBusManifest.xsd)
LS_DESCRIPTION = ("Layered Standard for the simulation of bus communication on a signal or network abstraction based "
                  "level.")
MIME_TYPE = f'application/org.fmi-standard.fmi-ls-bus.can; version="{LS_BUS_VERSION}"'
TERMINAL = "Rig"  # the network's name: the terminal's and its variables' prefix
BAUDRATE = 1_000_000  # the rig's classic CAN bus, bit/s
BUFFER_BYTES = 16384  # can_terminal.h's BUS_BUFFER_BYTES
NOTIFICATIONS = "org.fmi_standard.fmi_ls_bus.Can_BusNotifications"
MANIFEST_PATH = "extra/org.fmi-standard.fmi-ls-bus/fmi-ls-manifest.xml"
TERMINALS_PATH = "terminalsAndIcons/terminalsAndIcons.xml"
MEMBERS = ("Rx_Data", "Tx_Data", "Rx_Clock", "Tx_Clock")  # value references N+1 .. N+4 after the table

# the variables each side's bus feeds, and the frames' signals the terminal reads or writes: (C name, message, signal)
FED_BY_BUS = {"planner": ("q", "qd", "grasp_confirmed"), "plant": ("qd_cmd", "close_gripper")}
SIGNALS = (
    ("ENABLE_COMMAND", "EnableEStop", "Command"), ("ENABLE_COUNTER", "EnableEStop", "Counter"),
    ("COMMAND_VELOCITY", "JointCommand1", "VelocityCmd"), ("COMMAND_ACCELERATION", "JointCommand1", "AccelCmd"),
    ("COMMAND_ENABLE", "JointCommand1", "Enable"), ("COMMAND_COUNTER", "JointCommand1", "Counter"),
    ("GRIPPER_COMMAND_CLOSE", "GripperCommand", "Close"), ("GRIPPER_COMMAND_COUNTER", "GripperCommand", "Counter"),
    ("STATE_POSITION", "JointState1", "Position"), ("STATE_VELOCITY", "JointState1", "Velocity"),
    ("STATE_ENABLED", "JointState1", "Enabled"), ("STATE_WATCHDOG", "JointState1", "WatchdogTripped"),
    ("STATE_ESTOPPED", "JointState1", "EStopped"), ("STATE_COUNTER_ECHO", "JointState1", "CounterEcho"),
    ("STATE_COMMAND_ERRORS", "JointState1", "CommandErrors"),
    ("GRIPPER_STATE_CLOSED", "GripperState", "ClosedFraction"), ("GRIPPER_STATE_CLOSING", "GripperState", "Closing"),
    ("GRIPPER_STATE_WATCHDOG", "GripperState", "WatchdogTripped"), ("GRIPPER_STATE_GRASPED", "GripperState", "Grasped"),
)
FRAME_BYTES = (("ENABLE", "EnableEStop"), ("COMMAND", "JointCommand1"), ("GRIPPER_COMMAND", "GripperCommand"),
               ("STATE", "JointState1"), ("GRIPPER_STATE", "GripperState"))
# the secoc profile's (grapple_rig.dbc): every signed frame ends in its MAC, whose bytes SEC_<frame>_MAC_BYTES say
SECOC_SIGNALS = (
    ("SE_COMMAND", "SessionEnable1", "Command"), ("SE_FRESH", "SessionEnable1", "Freshness"),
    ("SE_NONCE", "SessionEnable1", "BridgeNonce"), ("CS_FRESH", "CommandSync1", "Freshness"),
    ("JC_VELOCITY", "JointCommand1", "VelocityCmd"), ("JC_ACCELERATION", "JointCommand1", "AccelCmd"),
    ("JC_ENABLE", "JointCommand1", "Enable"), ("JC_FRESH", "JointCommand1", "Freshness"),
    ("GC_CLOSE", "GripperCommand", "Close"), ("GC_FRESH", "GripperCommand", "Freshness"),
    ("JS_POSITION", "JointState1", "Position"), ("JS_ENABLED", "JointState1", "Enabled"),
    ("JS_WATCHDOG", "JointState1", "WatchdogTripped"), ("JS_ESTOPPED", "JointState1", "EStopped"),
    ("JS_ECHO", "JointState1", "CounterEcho"), ("JS_FRESH", "JointState1", "Freshness"),
    ("JR_VELOCITY", "JointRate1", "Velocity"), ("JR_FRESH", "JointRate1", "Freshness"),
    ("GS_CLOSED", "GripperState", "ClosedFraction"), ("GS_CLOSING", "GripperState", "Closing"),
    ("GS_WATCHDOG", "GripperState", "WatchdogTripped"), ("GS_GRASPED", "GripperState", "Grasped"),
    ("GS_FRESH", "GripperState", "Freshness"), ("SS_FRESH", "StateSync1", "Freshness"),
    ("HB_STATE", "HeartbeatDrive1", "State"), ("HB_COUNTER", "HeartbeatDrive1", "Counter"),
    ("HB_CHALLENGE", "HeartbeatDrive1", "Challenge"), ("HB_ERRORS", "HeartbeatDrive1", "CommandErrors"),
)
SECOC_FRAMES = (("SE", "SessionEnable1"), ("CS", "CommandSync1"), ("JC", "JointCommand1"), ("GC", "GripperCommand"),
                ("JS", "JointState1"), ("JR", "JointRate1"), ("GS", "GripperState"), ("SS", "StateSync1"),
                ("HB", "HeartbeatDrive1"), ("BHB", "HeartbeatBridge"))
KEY_BYTES = 32  # the rig key's (bus_adapters/can_link.py)
class BusFault(IntEnum):
    """Why the planner's CAN terminal stopped the run (its bus_fault): the HIL bridge's health rules."""

    NONE = 0
    DRIVE_SILENT = 1
    DRIVE_ESTOPPED = 2
    ECHO_LAG = 3
    COMMAND_ERRORS = 4
    STATE_ERRORS = 5


BUS_FAULTS = ((BusFault.DRIVE_SILENT, "a drive silent for bus_drive_timeout"), (BusFault.DRIVE_ESTOPPED, "a drive e-stopped"),
              (BusFault.ECHO_LAG, "a drive lags our commands by more than bus_max_echo_lag frames"),
              (BusFault.COMMAND_ERRORS, "drives rejected or missed more than bus_max_command_errors_per_s commands in a second"),
              (BusFault.STATE_ERRORS, "more than bus_max_state_errors_per_s state frames failed the plausibility gate in a second"))


class BusBuildError(ValueError):
    """A model that cannot have the CAN terminal; the message says why."""


COUNTERS = (("bus_frames_sent", "CAN frames this FMU put into Tx_Data"),
            ("bus_frames_received", "CAN frames from Rx_Data taken"),
            ("bus_frames_rejected", "CAN frames from Rx_Data refused: a wrong CRC, a counter that did not move on, "
                                    "the plausibility gate, a frame of no known layout"),
            ("bus_format_errors", "Rx_Data operations that were not well formed (each answered with a Format Error)"))


def _terminal_variables(kind: str) -> list[Variable]:
    """What the terminal adds after the model's own variables (the step function never sees them)."""
    extra = [Variable(NOTIFICATIONS, "structuralParameter", "boolean", (0.0,), "",
                      "Whether this network FMU waits for Confirm, Bus Error or Arbitration Lost operations after a "
                      "Transmit (FMI-LS-BUS). It never does: it sends fire-and-forget, either way"),
             Variable("bus_profile", "parameter", "integer", (float(BusProfile.PLAIN),), "",
                      "The DBC profile on the bus: PLAIN (counters and CRC) or SECOC (freshness and MACs under keys "
                      "derived from bus_key, which it then needs)", enumeration=BusProfile)]
    if kind == "planner":
        extra += [
            ranged_variable("bus_drive_timeout", "parameter", 0.25, "s", "A drive whose state is older than this stops the run",
                            lo=1e-3, hi=60),
            ranged_variable("bus_max_echo_lag", "parameter", 3, "", "Command frames a drive may lag behind before the run stops",
                            "integer", 1, 7),
            ranged_variable("bus_max_command_errors_per_s", "parameter", 3, "",
                            "Command frames the drives may reject or miss within a second before the run stops", "integer", 0, 1000),
            ranged_variable("bus_max_state_errors_per_s", "parameter", 3, "",
                            "State frames the plausibility gate may refuse within a second before the run stops", "integer", 0, 1000),
            Variable("bus_fault", "output", "integer", (0.0,), "", "Why the bus stopped the run (NONE: it did not; latched): "
                     + "; ".join(f"{code.name} {text}" for code, text in BUS_FAULTS), enumeration=BusFault),
        ]
    else:
        extra.append(ranged_variable("drive_watchdog", "parameter", 0.25, "s",
                                     "A drive without a valid command for this long holds its joint", lo=1e-3, hi=60))
    extra += [ranged_variable(name, "output", 0, "", text, "integer") for name, text in COUNTERS]
    return extra


def bus_table(kind: str, table: list[Variable]) -> list[Variable]:
    """The bus variant's variable table: the variables the bus feeds become outputs (in place: the step
    function reads them where it always did), and the terminal's own variables come last."""
    n_joints = next(v.size for v in table if v.name in ("q", "qd_cmd"))
    if n_joints > MAX_JOINTS:
        raise BusBuildError(f"--bus can: the rig's DBC has frames for {MAX_JOINTS} joints; this arm has {n_joints}")
    fed = FED_BY_BUS[kind]
    side = "from the drives' state frames" if kind == "planner" else "from the bridge's command frames"
    out = [replace(v, causality="output", description=f"{v.description} ({side}, CAN bus terminal {TERMINAL})")
           if v.name in fed else v for v in table]
    return out + _terminal_variables(kind)


def _offsets(table: list[Variable]) -> dict[str, int]:
    offsets, at = {}, 0
    for v in table:
        offsets[v.name] = at
        at += v.size
    return offsets


def _c_signal(name: str, message: str, signal: str, profile: str = "plain", prefix: str = "BUS") -> str:
    sig = database(profile).get_message_by_name(message).get_signal_by_name(signal)
    lo = sig.minimum if sig.minimum is not None else -1e300
    hi = sig.maximum if sig.maximum is not None else 1e300
    return (f"static const can_signal {prefix}_{name} = {{{sig.start}, {sig.length}, {int(sig.is_signed)}, 0, "
            f"{float(sig.scale)!r}, {float(sig.offset)!r}, {float(lo)!r}, {float(hi)!r}}};")


def bus_defines(kind: str, table: list[Variable]) -> tuple[str, ...]:
    """grapple_model.h's lines for the terminal: the side, the frames' identifiers and layouts, and the
    offsets of every variable the terminal reads or writes."""
    at = _offsets(table)
    n_joints = next(v.size for v in table if v.name in ("q", "qd_cmd"))
    names = {"Q": "q", "QD": "qd", "FRAMES_SENT": "bus_frames_sent", "FRAMES_RECEIVED": "bus_frames_received",
             "FRAMES_REJECTED": "bus_frames_rejected", "FORMAT_ERRORS": "bus_format_errors",
             "QD_CMD": "qd_cmd", "CLOSE": "close_gripper"}
    if kind == "planner":
        names |= {"GRASP": "grasp_confirmed", "STOP": "stop_request", "QDD_CMD": "qdd_cmd", "QD_MAX": "qd_max",
                  "FAULT": "bus_fault", "DRIVE_TIMEOUT": "bus_drive_timeout", "MAX_ECHO_LAG": "bus_max_echo_lag",
                  "MAX_COMMAND_ERRORS": "bus_max_command_errors_per_s",
                  "MAX_STATE_ERRORS": "bus_max_state_errors_per_s"}
    else:
        names |= {"GRASP": "grasp_confirmed", "GRIPPER_CLOSED": "gripper_closed", "WATCHDOG": "drive_watchdog",
                  "SEED": "seed"}
    names["PROFILE"] = "bus_profile"
    missing = sorted(v for v in names.values() if v not in at)
    if missing:
        raise BusBuildError(f"--bus can: the {kind} FMU has no variable {', '.join(missing)}")
    db, secoc = database("plain"), database("secoc")

    def mac_bytes(message: str) -> int:
        mac = next((s for s in secoc.get_message_by_name(message).signals if s.name == "MAC"), None)
        return 0 if mac is None else mac.length // 8

    lines = ["#define GRAPPLE_BUS_CAN 1", '#include "can_signals.h"', *(["#define GRAPPLE_BUS_BRIDGE 1"] if kind == "planner" else []),
             f"#define BUS_JOINTS {n_joints}", f"#define BUS_BAUDRATE {BAUDRATE}",
             f"#define BUS_ENABLE_ID 0x{ENABLE_ID:X}u", f"#define BUS_JOINT_COMMAND_BASE 0x{JOINT_COMMAND_BASE:X}u",
             f"#define BUS_GRIPPER_COMMAND_ID 0x{GRIPPER_COMMAND_ID:X}u", f"#define BUS_JOINT_STATE_BASE 0x{JOINT_STATE_BASE:X}u",
             f"#define BUS_GRIPPER_STATE_ID 0x{GRIPPER_STATE_ID:X}u",
             *[f"#define BUS_{c}_BYTES {db.get_message_by_name(m).length}" for c, m in FRAME_BYTES],
             *[_c_signal(*s) for s in SIGNALS],
             *[f"#define BUS_{c}_VALUE {at[v]}" for c, v in names.items()],
             f"#define SEC_SESSION_ENABLE_BASE 0x{SESSION_ENABLE_BASE:X}u", f"#define SEC_COMMAND_SYNC_BASE 0x{COMMAND_SYNC_BASE:X}u",
             f"#define SEC_JOINT_RATE_BASE 0x{JOINT_RATE_BASE:X}u", f"#define SEC_STATE_SYNC_BASE 0x{STATE_SYNC_BASE:X}u",
             f"#define SEC_HEARTBEAT_BASE 0x{HEARTBEAT_BASE:X}u", f"#define SEC_GRIPPER_NODE {GRIPPER_NODE}",
             f"#define SEC_BRIDGE_NODE 0x{BRIDGE_NODE:X}u", f"#define SEC_KEY_BYTES {KEY_BYTES}",
             *[f"#define SEC_{c}_BYTES {secoc.get_message_by_name(m).length}\n#define SEC_{c}_MAC_BYTES {mac_bytes(m)}"
               for c, m in SECOC_FRAMES],
             *[_c_signal(*s, profile="secoc", prefix="SEC") for s in SECOC_SIGNALS]]
    return tuple(lines)


def model_variables(first_vr: int) -> list[str]:
    """The terminal's clocks and binaries in modelDescription.xml, value references from first_vr
    (Rx_Data, Tx_Data, Rx_Clock, Tx_Clock, then the parameter bus_key)."""
    rx_data, tx_data, rx_clock, tx_clock = range(first_vr, first_vr + 4)
    mime = MIME_TYPE.replace('"', "&quot;")
    return [
        f'    <Binary name="{TERMINAL}.Rx_Data" valueReference="{rx_data}" causality="input" variability="discrete" '
        f'clocks="{rx_clock}" mimeType="{mime}" maxSize="{BUFFER_BYTES}" description="LS-BUS operations received">'
        '<Start value=""/></Binary>',
        f'    <Binary name="{TERMINAL}.Tx_Data" valueReference="{tx_data}" causality="output" variability="discrete" '
        f'clocks="{tx_clock}" mimeType="{mime}" maxSize="{BUFFER_BYTES}" initial="calculated" '
        'description="LS-BUS operations to send"/>',
        f'    <Clock name="{TERMINAL}.Rx_Clock" valueReference="{rx_clock}" causality="input" variability="discrete" '
        'intervalVariability="triggered" description="Ticks when Rx_Data holds operations"/>',
        f'    <Clock name="{TERMINAL}.Tx_Clock" valueReference="{tx_clock}" causality="output" variability="discrete" '
        'intervalVariability="triggered" description="Ticks at a communication point when Tx_Data holds operations"/>',
        f'    <Binary name="bus_key" valueReference="{first_vr + 4}" causality="parameter" variability="fixed" '
        f'maxSize="{KEY_BYTES}" description="The rig key ({KEY_BYTES} bytes) the secoc profile derives its keys from; '
        'write-only (reading it is refused)"><Start value=""/></Binary>',
    ]


def model_structure(first_vr: int) -> list[str]:
    """The terminal's lines of ModelStructure: its outputs (Tx_Data, Tx_Clock), then the output clock,
    which has no start value, as an initial unknown."""
    return [f'    <Output valueReference="{first_vr + 1}"/>', f'    <Output valueReference="{first_vr + 3}"/>',
            f'    <InitialUnknown valueReference="{first_vr + 3}"/>']


def terminals_and_icons() -> str:
    members = "\n".join(f'      <TerminalMemberVariable variableKind="signal" variableName="{TERMINAL}.{m}" memberName="{m}"/>'
                        for m in MEMBERS)
    return "\n".join([
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<fmiTerminalsAndIcons fmiVersion="3.0">',
        "  <Terminals>",
        f'    <Terminal terminalKind="org.fmi-ls-bus.network-terminal" name="{TERMINAL}" '
        'matchingRule="org.fmi-ls-bus.transceiver" description="The rig\'s CAN bus (classic CAN, the DBC\'s plain profile)">',
        members,
        '      <Terminal terminalKind="org.fmi-ls-bus.network-terminal.configuration" name="Configuration" matchingRule="bus">',
        f'        <TerminalMemberVariable variableKind="signal" variableName="{NOTIFICATIONS}" memberName="BusNotifications"/>',
        "      </Terminal>",
        "    </Terminal>",
        "  </Terminals>",
        "</fmiTerminalsAndIcons>", ""])


def ls_manifest() -> str:
    return "\n".join([
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<fmiLayeredStandardManifest xmlns:fmi-ls="http://fmi-standard.org/fmi-ls-manifest" '
        'fmi-ls:fmi-ls-name="org.fmi-standard.fmi-ls-bus" '
        f'fmi-ls:fmi-ls-version="{LS_BUS_VERSION}" '
        f'fmi-ls:fmi-ls-description="{LS_DESCRIPTION}" isBusSimulationFMU="false"/>', ""])
