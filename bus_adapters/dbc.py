"""The rig's CAN message set, written as a DBC file (bus_adapters/grapple_rig.dbc).

Classic CAN, 11-bit identifiers; one node per joint drive (1..6), a gripper node (7) and the bridge.
Command frames (enable/e-stop, joint command, gripper command) end in a 4-bit rolling counter and a
CRC-8 (SAE J1850) byte; drives reject a frame whose CRC is wrong or whose counter did not advance.
`python -m bus_adapters.dbc` rewrites the file; a test fails while it is stale.
"""

from __future__ import annotations

from pathlib import Path

DBC_PATH = Path(__file__).resolve().parent / "grapple_rig.dbc"
MAX_JOINTS = 6
GRIPPER_NODE = 7
ENABLE_ID = 0x010
JOINT_COMMAND_BASE = 0x100  # + joint number (1..6)
GRIPPER_COMMAND_ID = 0x120
JOINT_STATE_BASE = 0x180  # + joint number
GRIPPER_STATE_ID = 0x1A0
HEARTBEAT_BASE = 0x700  # + node number; the bridge is node 0x70
BRIDGE_NODE = 0x70

# (name, start bit, length, signed, scale, offset, minimum, maximum, unit, comment)
JOINT_COMMAND_SIGNALS = (
    ("VelocityCmd", 0, 32, True, 1e-6, 0, -10, 10, "rad/s", "commanded joint rate"),
    ("AccelCmd", 32, 16, True, 1e-3, 0, -30, 30, "rad/s2", "commanded joint acceleration (feed-forward)"),
    ("Counter", 48, 4, False, 1, 0, 0, 15, "", "rolling counter, +1 per frame"),
    ("Enable", 52, 1, False, 1, 0, 0, 1, "", "1: drive the joint; 0: hold"),
    ("CRC", 56, 8, False, 1, 0, 0, 255, "", "CRC-8 SAE J1850 of the identifier's low byte and bytes 0-6"),
)
JOINT_STATE_SIGNALS = (
    ("Position", 0, 32, True, 1e-6, 0, -100, 100, "rad", "measured joint angle"),
    ("Velocity", 32, 16, True, 1e-4, 0, -3.2768, 3.2767, "rad/s", "measured joint rate"),
    ("Enabled", 48, 1, False, 1, 0, 0, 1, "", "the drive follows commands"),
    ("WatchdogTripped", 49, 1, False, 1, 0, 0, 1, "", "no valid command within the timeout: holding"),
    ("EStopped", 50, 1, False, 1, 0, 0, 1, "", "emergency stop latched"),
    ("CounterEcho", 52, 4, False, 1, 0, 0, 15, "", "counter of the last accepted command"),
    ("CommandErrors", 56, 8, False, 1, 0, 0, 255, "", "command frames rejected or missed (counter gaps), modulo 256"),
)
ENABLE_SIGNALS = (
    ("Command", 0, 8, False, 1, 0, 0, 2, "", "0 disable, 1 enable, 2 emergency stop"),
    ("Counter", 8, 4, False, 1, 0, 0, 15, "", "rolling counter"),
    ("CRC", 16, 8, False, 1, 0, 0, 255, "", "CRC-8 SAE J1850"),
)
GRIPPER_COMMAND_SIGNALS = (
    ("Close", 0, 1, False, 1, 0, 0, 1, "", "1: close the fingers"),
    ("Counter", 8, 4, False, 1, 0, 0, 15, "", "rolling counter"),
    ("CRC", 16, 8, False, 1, 0, 0, 255, "", "CRC-8 SAE J1850"),
)
GRIPPER_STATE_SIGNALS = (
    ("ClosedFraction", 0, 8, False, 1 / 255, 0, 0, 1, "", "0 open ... 1 closed"),
    ("Closing", 8, 1, False, 1, 0, 0, 1, "", "close commanded"),
    ("WatchdogTripped", 9, 1, False, 1, 0, 0, 1, "", "no valid command within the timeout"),
    ("Grasped", 10, 1, False, 1, 0, 0, 1, "", "the grasp sensor: the fingers are closed on the handle"),
)
HEARTBEAT_SIGNALS = (
    ("State", 0, 8, False, 1, 0, 0, 255, "", "NMT state: 0 boot, 4 stopped, 5 operational, 127 pre-operational"),
    ("Counter", 8, 8, False, 1, 0, 0, 255, "", "heartbeat counter"),
)


def _signal(sig, receivers: str) -> str:
    name, start, length, signed, scale, offset, lo, hi, unit, _ = sig
    return (f' SG_ {name} : {start}|{length}@1{"-" if signed else "+"} ({scale:.12g},{offset:g}) '
            f'[{lo:.12g}|{hi:.12g}] "{unit}" {receivers}')


def _dlc(signals) -> int:
    return (max(s[1] + s[2] for s in signals) + 7) // 8


def dbc_text() -> str:
    drives = [f"Drive{j}" for j in range(1, MAX_JOINTS + 1)]
    lines = ['VERSION "grapple-rig 1"', "", "NS_ :", "", "BS_:", "", "BU_: Bridge " + " ".join(drives) + " Gripper", ""]
    comments = []
    messages = [(ENABLE_ID, "EnableEStop", ENABLE_SIGNALS, "Bridge", ",".join(drives + ["Gripper"]))]
    messages += [(JOINT_COMMAND_BASE + j, f"JointCommand{j}", JOINT_COMMAND_SIGNALS, "Bridge", f"Drive{j}")
                 for j in range(1, MAX_JOINTS + 1)]
    messages.append((GRIPPER_COMMAND_ID, "GripperCommand", GRIPPER_COMMAND_SIGNALS, "Bridge", "Gripper"))
    messages += [(JOINT_STATE_BASE + j, f"JointState{j}", JOINT_STATE_SIGNALS, f"Drive{j}", "Bridge")
                 for j in range(1, MAX_JOINTS + 1)]
    messages.append((GRIPPER_STATE_ID, "GripperState", GRIPPER_STATE_SIGNALS, "Gripper", "Bridge"))
    messages += [(HEARTBEAT_BASE + j, f"HeartbeatDrive{j}", HEARTBEAT_SIGNALS, f"Drive{j}", "Bridge")
                 for j in range(1, MAX_JOINTS + 1)]
    messages.append((HEARTBEAT_BASE + GRIPPER_NODE, "HeartbeatGripper", HEARTBEAT_SIGNALS, "Gripper", "Bridge"))
    messages.append((HEARTBEAT_BASE + BRIDGE_NODE, "HeartbeatBridge", HEARTBEAT_SIGNALS, "Bridge",
                     ",".join(drives + ["Gripper"])))
    for frame_id, name, signals, sender, receivers in messages:
        lines.append(f"BO_ {frame_id} {name}: {_dlc(signals)} {sender}")
        lines += [_signal(sig, receivers) for sig in signals]
        lines.append("")
        comments += [f'CM_ SG_ {frame_id} {sig[0]} "{sig[9]}";' for sig in signals]
    return "\n".join(lines + comments) + "\n"


if __name__ == "__main__":
    DBC_PATH.write_text(dbc_text())
    print(f"wrote {DBC_PATH}")
