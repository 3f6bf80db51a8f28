"""The rig's CAN message sets, written as DBC files: two profiles of one bus.

Classic CAN, 11-bit identifiers; one node per joint drive (1..6), a gripper node (7) and the bridge.
- `secoc` (bus_adapters/grapple_rig.dbc, the default): in the manner of AUTOSAR SecOC, every command,
  enable and state frame carries a truncated freshness value and a truncated MAC (HMAC-SHA256) under
  a key derived from the rig secret, within the 8 bytes (bus_adapters/secoc.py says how). The MAC
  replaces the CRC (a corrupted frame does not verify) and the freshness replaces the rolling counter
  (a replayed or reordered frame does not verify; a skipped value is a lost frame). Enabling is per
  node (SessionEnable1..7), each opening a session under that node's current challenge, which the
  node publishes in its heartbeat.
- `plain` (bus_adapters/grapple_rig_plain.dbc): for drives that cannot verify a MAC. Command frames
  (enable/e-stop, joint command, gripper command) end in a 4-bit rolling counter and a CRC-8 (SAE
  J1850) byte; drives reject a frame whose CRC is wrong or whose counter did not advance. Anyone on
  the bus can forge these: chosen explicitly, and warned about.
`python -m bus_adapters.dbc` rewrites both files; a test fails while one is stale.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import cantools

PROFILES = ("secoc", "plain")
DBC_PATHS = {"secoc": Path(__file__).resolve().parent / "grapple_rig.dbc",
             "plain": Path(__file__).resolve().parent / "grapple_rig_plain.dbc"}
MAX_JOINTS = 6
GRIPPER_NODE = 7
ENABLE_ID = 0x010
JOINT_COMMAND_BASE = 0x100  # + joint number (1..6)
GRIPPER_COMMAND_ID = 0x120
JOINT_STATE_BASE = 0x180  # + joint number
GRIPPER_STATE_ID = 0x1A0
SESSION_ENABLE_BASE = 0x020  # + node number (secoc): opens, enables, disables or e-stops one node's session
COMMAND_SYNC_BASE = 0x040  # + node number (secoc): the bridge's whole command freshness, at 10 Hz
JOINT_RATE_BASE = 0x190  # + joint number (secoc): the measured rate, beside the JointState
STATE_SYNC_BASE = 0x1B0  # + node number (secoc): the node's whole state freshness, at 10 Hz
HEARTBEAT_BASE = 0x700  # + node number; the bridge is node 0x70
BRIDGE_NODE = 0x70



@cache
def database(profile: str = "plain") -> cantools.database.can.Database:
    """A profile's message set, as cantools reads its DBC file."""
    return cantools.database.load_file(str(DBC_PATHS[profile]))


def state_node(frame_id: int) -> int | None:
    """The node a state frame (JointState, JointRate, GripperState, StateSync) comes from; None for
    any other frame."""
    for base in (JOINT_STATE_BASE, JOINT_RATE_BASE):
        if base < frame_id <= base + MAX_JOINTS:
            return frame_id - base
    if frame_id == GRIPPER_STATE_ID:
        return GRIPPER_NODE
    if STATE_SYNC_BASE < frame_id <= STATE_SYNC_BASE + GRIPPER_NODE:
        return frame_id - STATE_SYNC_BASE
    return None


def state_frame_ids(node: int) -> tuple[int, ...]:
    """The frames a node reports its state in, signed with its one state freshness counter."""
    if node == GRIPPER_NODE:
        return (GRIPPER_STATE_ID,)
    return (JOINT_STATE_BASE + node, JOINT_RATE_BASE + node)


def command_frame_id(node: int) -> int:
    """The frame the bridge commands a node with."""
    return GRIPPER_COMMAND_ID if node == GRIPPER_NODE else JOINT_COMMAND_BASE + node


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

# the secoc profile: every MAC is the frame's last bytes; freshness values are the low bits of a 64-bit counter
_FRESH = "low bits of the sender's freshness counter for this identifier (the MAC covers all 64 bits)"
_MAC = "HMAC-SHA256 over identifier, full freshness and the bytes before the MAC, truncated"
SECOC_JOINT_COMMAND_SIGNALS = (
    ("VelocityCmd", 0, 20, True, 2e-5, 0, -10, 10, "rad/s", "commanded joint rate"),
    ("AccelCmd", 20, 11, True, 0.02, 0, -20, 20, "rad/s2", "commanded joint acceleration (feed-forward)"),
    ("Enable", 31, 1, False, 1, 0, 0, 1, "", "1: drive the joint; 0: hold"),
    ("Freshness", 32, 8, False, 1, 0, 0, 255, "", _FRESH),
    ("MAC", 40, 24, False, 1, 0, 0, 2**24 - 1, "", _MAC + " to 24 bits, under the session key"),
)
SECOC_SESSION_SIGNALS = (
    ("Command", 0, 2, False, 1, 0, 0, 2, "", "0 disable, 1 enable, 2 emergency stop"),
    ("Freshness", 2, 6, False, 1, 0, 0, 63, "", _FRESH + "; 0 in the frame that opens a session"),
    ("BridgeNonce", 8, 24, False, 1, 0, 0, 2**24 - 1, "", "the bridge's random number for this session"),
    ("MAC", 32, 32, False, 1, 0, 0, 2**32 - 1, "", _MAC + " to 32 bits, under the session key"),
)
SECOC_GRIPPER_COMMAND_SIGNALS = (
    ("Close", 0, 1, False, 1, 0, 0, 1, "", "1: close the fingers"),
    ("Freshness", 8, 8, False, 1, 0, 0, 255, "", _FRESH),
    ("MAC", 16, 24, False, 1, 0, 0, 2**24 - 1, "", _MAC + " to 24 bits, under the session key"),
)
SECOC_JOINT_STATE_SIGNALS = (
    ("Position", 0, 21, True, 5e-5, 0, -50, 50, "rad", "measured joint angle"),
    ("Enabled", 21, 1, False, 1, 0, 0, 1, "", "the drive follows commands"),
    ("WatchdogTripped", 22, 1, False, 1, 0, 0, 1, "", "no valid command within the timeout: holding"),
    ("EStopped", 23, 1, False, 1, 0, 0, 1, "", "emergency stop latched"),
    ("CounterEcho", 24, 4, False, 1, 0, 0, 15, "", "low 4 bits of the freshness of the last accepted command"),
    ("Freshness", 28, 4, False, 1, 0, 0, 15, "", _FRESH + " (the node's one state counter)"),
    ("MAC", 32, 32, False, 1, 0, 0, 2**32 - 1, "", _MAC + " to 32 bits, under the node's state key"),
)
SECOC_JOINT_RATE_SIGNALS = (
    ("Velocity", 0, 20, True, 1e-5, 0, -5, 5, "rad/s", "measured joint rate (sent with the JointState of the same tick)"),
    ("Freshness", 20, 4, False, 1, 0, 0, 15, "", _FRESH + " (the node's one state counter: the JointState's value)"),
    ("MAC", 24, 32, False, 1, 0, 0, 2**32 - 1, "", _MAC + " to 32 bits, under the node's state key"),
)
SECOC_GRIPPER_STATE_SIGNALS = GRIPPER_STATE_SIGNALS + (
    ("Freshness", 12, 4, False, 1, 0, 0, 15, "", _FRESH + " (the node's one state counter)"),
    ("MAC", 16, 32, False, 1, 0, 0, 2**32 - 1, "", _MAC + " to 32 bits, under the node's state key"),
)
_SYNC = ("the low 32 bits of the sender's whole freshness counter (its last value sent): resynchronises a receiver "
         "that lost more frames than the truncated freshness tells apart")
SECOC_STATE_SYNC_SIGNALS = (
    ("Freshness", 0, 32, False, 1, 0, 0, 2**32 - 1, "", _SYNC),
    ("MAC", 32, 32, False, 1, 0, 0, 2**32 - 1, "", _MAC + " to 32 bits, under the node's state key"),
)
SECOC_COMMAND_SYNC_SIGNALS = (
    ("Freshness", 0, 32, False, 1, 0, 0, 2**32 - 1, "", _SYNC + " for the node's command frame"),
    ("MAC", 32, 32, False, 1, 0, 0, 2**32 - 1, "", _MAC + " to 32 bits, under the session key"),
)
SECOC_HEARTBEAT_SIGNALS = HEARTBEAT_SIGNALS + (
    ("Challenge", 16, 32, False, 1, 0, 0, 2**32 - 1, "", "the node's random challenge: new at boot and after each session"),
    ("CommandErrors", 48, 8, False, 1, 0, 0, 255, "", "command frames rejected or missed (freshness gaps), modulo 256"),
)


def _signal(sig, receivers: str) -> str:
    name, start, length, signed, scale, offset, lo, hi, unit, _ = sig
    return (f' SG_ {name} : {start}|{length}@1{"-" if signed else "+"} ({scale:.12g},{offset:g}) '
            f'[{lo:.12g}|{hi:.12g}] "{unit}" {receivers}')


def _dlc(signals) -> int:
    return (max(s[1] + s[2] for s in signals) + 7) // 8


def dbc_text(profile: str = "secoc") -> str:
    secoc = profile == "secoc"
    drives = [f"Drive{j}" for j in range(1, MAX_JOINTS + 1)]
    lines = [f'VERSION "grapple-rig 3 {profile}"', "", "NS_ :", "", "BS_:", "", "BU_: Bridge " + " ".join(drives) + " Gripper", ""]
    comments = []
    nodes = [(j, f"Drive{j}") for j in range(1, MAX_JOINTS + 1)] + [(GRIPPER_NODE, "Gripper")]
    if secoc:
        messages = [(SESSION_ENABLE_BASE + node, f"SessionEnable{node}", SECOC_SESSION_SIGNALS, "Bridge", name)
                    for node, name in nodes]
        messages += [(COMMAND_SYNC_BASE + node, f"CommandSync{node}", SECOC_COMMAND_SYNC_SIGNALS, "Bridge", name)
                     for node, name in nodes]
    else:
        messages = [(ENABLE_ID, "EnableEStop", ENABLE_SIGNALS, "Bridge", ",".join(drives + ["Gripper"]))]
    messages += [(JOINT_COMMAND_BASE + j, f"JointCommand{j}", SECOC_JOINT_COMMAND_SIGNALS if secoc else JOINT_COMMAND_SIGNALS,
                  "Bridge", f"Drive{j}") for j in range(1, MAX_JOINTS + 1)]
    messages.append((GRIPPER_COMMAND_ID, "GripperCommand", SECOC_GRIPPER_COMMAND_SIGNALS if secoc else GRIPPER_COMMAND_SIGNALS,
                     "Bridge", "Gripper"))
    messages += [(JOINT_STATE_BASE + j, f"JointState{j}", SECOC_JOINT_STATE_SIGNALS if secoc else JOINT_STATE_SIGNALS,
                  f"Drive{j}", "Bridge") for j in range(1, MAX_JOINTS + 1)]
    messages.append((GRIPPER_STATE_ID, "GripperState", SECOC_GRIPPER_STATE_SIGNALS if secoc else GRIPPER_STATE_SIGNALS,
                     "Gripper", "Bridge"))
    if secoc:
        messages += [(JOINT_RATE_BASE + j, f"JointRate{j}", SECOC_JOINT_RATE_SIGNALS, f"Drive{j}", "Bridge")
                     for j in range(1, MAX_JOINTS + 1)]
        messages += [(STATE_SYNC_BASE + node, f"StateSync{node}", SECOC_STATE_SYNC_SIGNALS, name, "Bridge")
                     for node, name in nodes]
    beat = SECOC_HEARTBEAT_SIGNALS if secoc else HEARTBEAT_SIGNALS
    messages += [(HEARTBEAT_BASE + j, f"HeartbeatDrive{j}", beat, f"Drive{j}", "Bridge") for j in range(1, MAX_JOINTS + 1)]
    messages.append((HEARTBEAT_BASE + GRIPPER_NODE, "HeartbeatGripper", beat, "Gripper", "Bridge"))
    messages.append((HEARTBEAT_BASE + BRIDGE_NODE, "HeartbeatBridge", HEARTBEAT_SIGNALS, "Bridge",
                     ",".join(drives + ["Gripper"])))
    for frame_id, name, signals, sender, receivers in messages:
        lines.append(f"BO_ {frame_id} {name}: {_dlc(signals)} {sender}")
        lines += [_signal(sig, receivers) for sig in signals]
        lines.append("")
        comments += [f'CM_ SG_ {frame_id} {sig[0]} "{sig[9]}";' for sig in signals]
    return "\n".join(lines + comments) + "\n"


DOC_PATH = Path(__file__).resolve().parents[1] / "docs" / "can_bus.md"
_DOC_INTRO = """# The rig's CAN bus

Generated by `python -m bus_adapters.dbc` from `bus_adapters/dbc.py`, with the two DBC files
(`bus_adapters/grapple_rig.dbc`: secoc, `bus_adapters/grapple_rig_plain.dbc`: plain). Classic CAN,
11-bit identifiers, at most 8 bytes; signals little-endian (Intel), start bits counted from bit 0 of
byte 0. `hil.can_profile` in a scenario picks the profile for the bridge and the emulated drives.

## secoc (the default): authenticated frames

In the manner of AUTOSAR SecOC; keys derived from the rig secret K (the key file, see the README):
- Every node (drives 1..6, gripper 7) draws a random 32-bit **challenge** at start and after every
  session it ends, and sends it in its heartbeat (the heartbeat is not signed: a forged one can only
  stop a run).
- What a node sends is signed with its **state key** HMAC-SHA256(K, "state" | node | challenge).
- The bridge **opens a session** on each node with `SessionEnable<node>`: its own random 24-bit nonce,
  freshness 0, and a 32-bit MAC under the **session key** HMAC-SHA256(K, "session" | node | challenge |
  nonce). Later commands to the node (joint and gripper commands, disable, e-stop) are signed with it.
  A node takes commands only from the session that enabled it; a disable or an e-stop ends the session
  and the node draws a new challenge, so no recorded frame of an earlier session verifies again. An
  e-stop latches every drive (one e-stop chain).
- **Freshness**: each signed frame carries the low bits of a 64-bit counter (per identifier for
  commands; one per node for its state frames: the JointState and JointRate of a tick share a value);
  the receiver takes the next value with those bits after the last one it accepted. The **MAC** is
  HMAC-SHA256(key, identifier | full freshness | the bytes before the MAC), truncated, in the frame's
  last bytes. A corrupted, forged, replayed or reordered frame does not verify and is counted
  (`rejected_bad_mac`, `rejected_no_session`); a skipped freshness value is a lost frame
  (`counter_gaps`). This replaces the plain profile's CRC (transmission errors fail the MAC too) and
  rolling counter.
- **Resync**: a receiver that lost more frames than the low bits tell apart (16 states, 256
  commands) would verify nothing again. So at 10 Hz each node sends `StateSync<node>` and the bridge
  `CommandSync<node>`: the low 32 bits of the whole counter (the last value sent), MAC'd under the
  state or session key. A receiver moves forward to it (never back: a replayed older sync is stale)
  and counts the frames between as lost (`resyncs`, `counter_gaps`), so it verifies again within one
  heartbeat period.
- **States** carry 32-bit MACs: the measured angle (JointState, 21 bits, 5e-5 rad, with the drive's
  flags and the command echo) and the measured rate (JointRate, 20 bits, 1e-5 rad/s) are two frames
  of one tick; the gripper's state (with the grasp sensor) one. The bridge also gates what verifies:
  a rate above 1.5 x the joint's limit + 0.1 rad/s, or a position farther from the last one than that
  rate allows since it came (+ 50 ms of arrival jitter + 1 mrad), is no drive's and is not taken.
  A failed MAC or a refused state is a failed state frame; more than `hil.max_state_errors_per_s`
  (3) within a second stops the run (a safe stop naming the reason), as failed commands do through
  the drives' `CommandErrors`.
- **Forgery odds.** A frame forged without the key carries a guessed MAC: it verifies with
  probability 2^-32 = 2.3e-10 for states and syncs, 2^-24 = 6.0e-8 for joint and gripper commands
  (2^-32 for SessionEnable). At full load of a 1 Mbit/s classic bus (about 8 000 frames/s of 8 bytes,
  all forged), the expected time to one accepted forgery is 2^32 / 8000 s = 6.2 days for a state and
  2^24 / 8000 s = 35 min for a command, were nothing to stop the run. But the fourth failed state
  within a second stops it, so a run gives a state forger about four guesses (4 x 2^-32 = 9e-10), and
  a forged state must also pass the gate; failed commands reach the bridge in the drives' next
  heartbeat (within 0.1 s), so a command forger gets about 800 guesses at full load before the stop
  (800 x 2^-24 = 4.8e-5 a run). A forged command that does verify is still clamped by the drive to
  its rate limit.
- Precision traded for the MAC: commanded rate 20 bits (2e-5 rad/s), measured angle 21 bits
  (5e-5 rad, +-50 rad), measured rate 20 bits (1e-5 rad/s, +-5 rad/s); the drives report rejected
  command frames in their heartbeat.

## plain: for drives that cannot verify a MAC

Command frames carry a 4-bit rolling counter and a CRC-8 (SAE J1850) over the identifier's low byte
and the payload; drives reject a wrong CRC or a counter that did not advance. Anyone who can put a
frame on the bus can forge these: the bridge and the emulator warn at start when this profile is
chosen.
"""


def doc_markdown() -> str:
    """docs/can_bus.md: the profiles, then the messages of each (one row group per kind: a message
    repeated per node is shown once with its identifier range), signal by signal."""
    import cantools

    lines = [_DOC_INTRO]
    for profile in PROFILES:
        db = cantools.database.load_string(dbc_text(profile), "dbc")
        kinds: dict[str, list] = {}
        for m in db.messages:
            kinds.setdefault(m.name.rstrip("0123456789") if m.name[-1].isdigit() else m.name, []).append(m)
        lines += [f"## Messages: {profile}", "", "| ID | message | bytes | sender | signal | bits | scale | range | unit | meaning |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for kind, group in kinds.items():
            m = group[0]
            ids = f"0x{m.frame_id:03X}" + (f"..0x{group[-1].frame_id:03X}" if len(group) > 1 else "")
            name = f"{kind}<n>" if len(group) > 1 else kind
            for k, sig in enumerate(m.signals):
                head = f"| {ids} | {name} | {m.length} | {m.senders[0].rstrip('0123456789')} |" if k == 0 else "| | | | |"
                lines.append(f"{head} {sig.name} | {sig.start}..{sig.start + sig.length - 1} | {sig.scale:.6g} | "
                             f"{sig.minimum:.12g} .. {sig.maximum:.12g} | {sig.unit or ''} | {sig.comment or ''} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    for name, path in DBC_PATHS.items():
        path.write_text(dbc_text(name))
        print(f"wrote {path}")
    DOC_PATH.write_text(doc_markdown())
    print(f"wrote {DOC_PATH}")
