"""The CAN frames' hot path in compiled code (frame_core.c): every frame of both profiles made
(`MessageEncoder`), the CAN link's records sealed and opened at both ends (`LinkSealer`), the bridge's
usual state frames, heartbeats and syncs verified, decoded, gated and filed a run at a time
(`FrameCore`), and the drives' usual joint commands verified and applied (`DriveCore`).

Python keeps every rule of the protocol (bridge_io.JointLink._take, drives.DriveSet._take, the
profiles' read and accept): a core takes only the usual case and stops, untouched, at the first frame
that is not, which Python then takes. Both read and write one store, the core's table: the joints'
readings and targets, the secoc keys, challenges and freshness values, the counters and echoes. The
message layouts come from the DBC through cantools, so the C code knows no bit position of its own.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import struct
from collections.abc import Iterator, MutableMapping
from pathlib import Path
from typing import NamedTuple

import numpy as np

from bus_adapters.dbc import (
    GRIPPER_NODE,
    GRIPPER_STATE_ID,
    HEARTBEAT_BASE,
    JOINT_COMMAND_BASE,
    JOINT_RATE_BASE,
    JOINT_STATE_BASE,
    MAX_JOINTS,
    STATE_SYNC_BASE,
    database,
)
from fmu_build.native import compiled_library

SOURCE = Path(__file__).with_name("frame_core.c")
SIGNALS = Path(__file__).resolve().parents[1] / "fmu_src" / "can_signals.h"  # shared with the FMUs' CAN terminal
CFLAGS = ("-O2", "-std=c99", "-fPIC", "-Wall", "-Werror", f"-I{SIGNALS.parent}")
RECORD_BYTES, TAG_BYTES = 21, 8
RECORD = RECORD_BYTES + TAG_BYTES
LABEL_BYTES = 16
NODES, SLOTS = 8, 16
FIELDS = ("Position", "Velocity", "Enabled", "WatchdogTripped", "EStopped", "CounterEcho", "CommandErrors",
          "ClosedFraction", "Grasped", "Freshness", "MAC", "Challenge")
HEARTBEAT_NODES = 128
MAX_FIELDS = 12  # frame_core.c's, per message
# a frame as the core holds it; numpy's view of the same bytes (frame arrays are numpy arrays)
FRAME_DTYPE = np.dtype([("id", "<u4"), ("extended", "u1"), ("dlc", "u1"), ("data", "u1", 8), ("pad", "u1", 2),
                        ("stamp", "<f8")])


class _HmacKey(ctypes.Structure):
    _fields_ = [("inner", ctypes.c_uint8 * 128), ("outer", ctypes.c_uint8 * 128)]


class _Field(ctypes.Structure):
    _fields_ = [("start", ctypes.c_int32), ("length", ctypes.c_int32), ("is_signed", ctypes.c_int32),
                ("pad", ctypes.c_int32), ("scale", ctypes.c_double), ("offset", ctypes.c_double),
                ("minimum", ctypes.c_double), ("maximum", ctypes.c_double)]


class _Layout(ctypes.Structure):
    _fields_ = [("length", ctypes.c_int32), ("pad", ctypes.c_int32), ("f", _Field * len(FIELDS))]


class _Message(ctypes.Structure):
    _fields_ = [("length", ctypes.c_int32), ("n_fields", ctypes.c_int32), ("fresh", ctypes.c_int32),
                ("mac", ctypes.c_int32), ("counter", ctypes.c_int32), ("crc", ctypes.c_int32),
                ("f", _Field * MAX_FIELDS)]


_J = ctypes.c_double * MAX_JOINTS
_I = ctypes.c_int32 * MAX_JOINTS


class CoreTable(ctypes.Structure):
    """frame_core.c's gc_core: the configuration, the secoc receive state and the joint table."""

    _fields_ = [("secoc", ctypes.c_int32), ("n_joints", ctypes.c_int32), ("joint_state_base", ctypes.c_int32),
                ("joint_rate_base", ctypes.c_int32), ("gripper_state_id", ctypes.c_int32), ("pad0", ctypes.c_int32),
                ("joint_state", _Layout), ("joint_rate", _Layout), ("gripper_state", _Layout),
                ("state_key", (ctypes.c_uint8 * 16) * NODES), ("state_mac_key", _HmacKey * NODES),
                ("has_state_key", ctypes.c_int32 * NODES),
                ("received", ctypes.c_uint64 * SLOTS), ("has_received", ctypes.c_int32 * SLOTS),
                ("position", _J), ("velocity", _J), ("received_at", _J), ("rate_at", _J), ("gate_rate", _J),
                ("enabled", _I), ("watchdog", _I), ("estopped", _I), ("counter_echo", _I), ("sent_counter", _I),
                ("last_command", _I), ("reported_errors", _I),
                ("gate_slack", ctypes.c_double), ("gate_step", ctypes.c_double), ("gripper_closed", ctypes.c_double),
                ("grasped", ctypes.c_int32), ("pad1", ctypes.c_int32),
                ("counter_gaps", ctypes.c_int64), ("frames_taken", ctypes.c_int64),
                ("heartbeat_base", ctypes.c_int32), ("state_sync_base", ctypes.c_int32),
                ("heartbeat", _Layout), ("state_sync", _Layout),
                ("challenge", ctypes.c_uint32 * NODES), ("has_challenge", ctypes.c_int32 * NODES),
                ("heartbeat_at", ctypes.c_double * HEARTBEAT_NODES), ("heard_drives", ctypes.c_int32),
                ("pad2", ctypes.c_int32), ("resyncs", ctypes.c_int64)]


class _Sealer(ctypes.Structure):
    _fields_ = [("key", _HmacKey), ("label", ctypes.c_uint8 * LABEL_BYTES), ("label_len", ctypes.c_int32),
                ("pad", ctypes.c_int32), ("seq", ctypes.c_uint64)]


_library: ctypes.CDLL | None = None


def _load() -> ctypes.CDLL:
    global _library
    if _library is None:
        lib = ctypes.CDLL(str(compiled_library(SOURCE, CFLAGS, (SIGNALS,))))
        for name in ("gc_core_size", "gc_frame_size", "gc_sealer_size"):
            getattr(lib, name).restype = ctypes.c_size_t
        sizes = (lib.gc_core_size(), lib.gc_frame_size(), lib.gc_sealer_size())
        if sizes != (ctypes.sizeof(CoreTable), FRAME_DTYPE.itemsize, ctypes.sizeof(_Sealer)):
            raise RuntimeError(f"{SOURCE.name} and {Path(__file__).name} disagree on their structures: {sizes}")
        crypto = ctypes.CDLL(ctypes.util.find_library("crypto") or "libcrypto.so.3")
        lib.gc_init.argtypes = [ctypes.c_void_p] * 3
        lib.gc_init(*(ctypes.cast(getattr(crypto, f"SHA256_{step}"), ctypes.c_void_p) for step in ("Init", "Update", "Final")))
        lib.gc_sealer_init.argtypes = [ctypes.POINTER(_Sealer), ctypes.c_char_p]
        lib.gc_set_state_key.argtypes = [ctypes.POINTER(CoreTable), ctypes.c_int, ctypes.c_char_p]
        lib.gc_hmac.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_char_p]
        lib.gc_link_seal.restype = ctypes.c_long
        lib.gc_link_seal.argtypes = [ctypes.POINTER(_Sealer), ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p,
                                     ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p]
        lib.gc_link_open.restype = ctypes.c_long
        lib.gc_link_open.argtypes = [ctypes.POINTER(_Sealer), ctypes.c_char_p, ctypes.c_long, ctypes.c_void_p]
        lib.gc_encode.argtypes = [ctypes.c_void_p] + [ctypes.c_void_p] * 5 + [ctypes.c_long, ctypes.c_void_p]
        lib.gc_commands_size.restype = ctypes.c_size_t
        if lib.gc_commands_size() != ctypes.sizeof(_Commands):
            raise RuntimeError(f"{SOURCE.name} and {Path(__file__).name} disagree on the commands' table")
        lib.gc_set_command_key.argtypes = [ctypes.POINTER(_Commands), ctypes.c_int, ctypes.c_char_p]
        lib.gc_commands_init.argtypes = [ctypes.POINTER(_Commands)]
        lib.gc_joint_commands.restype = ctypes.c_long
        lib.gc_joint_commands.argtypes = [ctypes.POINTER(_Commands), ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p,
                                          ctypes.c_int, ctypes.c_void_p]
        lib.gc_link_send.restype = ctypes.c_long
        lib.gc_link_send.argtypes = [ctypes.POINTER(_Sealer), ctypes.c_void_p, ctypes.c_long, ctypes.c_int, ctypes.c_void_p]
        lib.gc_drives_size.restype = ctypes.c_size_t
        if lib.gc_drives_size() != ctypes.sizeof(_Drives):
            raise RuntimeError(f"{SOURCE.name} and {Path(__file__).name} disagree on the drives' table")
        lib.gc_set_session_key.argtypes = [ctypes.POINTER(_Drives), ctypes.c_int, ctypes.c_char_p]
        lib.gc_drives_take.restype = ctypes.c_long
        lib.gc_drives_take.argtypes = [ctypes.POINTER(_Drives), ctypes.c_void_p, ctypes.c_long, ctypes.c_double]
        lib.gc_take.restype = ctypes.c_long
        lib.gc_take.argtypes = [ctypes.POINTER(CoreTable), ctypes.c_void_p, ctypes.c_long, ctypes.c_double]
        lib.gc_drives_unhealthy.restype = ctypes.c_long
        lib.gc_drives_unhealthy.argtypes = [ctypes.POINTER(CoreTable), ctypes.c_double, ctypes.c_double, ctypes.c_int]
        _library = lib
    return _library


def hmac_sha256(key: bytes, data: bytes) -> bytes:
    """The core's HMAC-SHA256 (keys of up to 64 bytes), for checking it against Python's."""
    if len(key) > 64:
        raise ValueError("the core's keys are at most 64 bytes")
    out = ctypes.create_string_buffer(32)
    _load().gc_hmac(key, len(key), data, len(data), out)
    return out.raw


def frames_array(n: int) -> np.ndarray:
    return np.zeros(n, FRAME_DTYPE)


_FRAME = struct.Struct("<IBB8s2xd")  # FRAME_DTYPE's bytes


class Frame(NamedTuple):
    """A received frame as a reader of the rig's frames uses it: the fields of a python-can Message,
    without building one per frame."""

    arbitration_id: int
    is_extended_id: bool
    data: bytes
    timestamp: float


def as_frames(frames: np.ndarray) -> list[Frame]:
    """A frame array as Frames."""
    data = frames["data"].tobytes()
    return [Frame(ident, bool(ext), data[8 * i:8 * i + dlc], stamp) for i, (ident, ext, dlc, stamp) in
            enumerate(zip(frames["id"].tolist(), frames["extended"].tolist(), frames["dlc"].tolist(),
                          frames["stamp"].tolist(), strict=True))]


def as_messages(frames: np.ndarray) -> list:
    """A frame array as python-can Messages."""
    import can

    return [can.Message(arbitration_id=f.arbitration_id, is_extended_id=f.is_extended_id, data=f.data,
                        timestamp=f.timestamp) for f in as_frames(frames)]


def joined(batches: list[np.ndarray]) -> np.ndarray:
    """Frame arrays one after the other (numpy's concatenate of a structured type is 20 times slower)."""
    if len(batches) == 1:
        return batches[0]
    return np.frombuffer(b"".join(b.tobytes() for b in batches), FRAME_DTYPE)


def frames_of(messages) -> np.ndarray:
    """python-can Messages (or anything with their identifier, extended flag, data and timestamp) as a
    frame array."""
    packed = b"".join(_FRAME.pack(m.arbitration_id, bool(m.is_extended_id), min(len(m.data), 8), bytes(m.data[:8]),
                                  float(m.timestamp or 0.0)) for m in messages)
    return np.frombuffer(bytearray(packed), FRAME_DTYPE)


class LinkFilters:
    """A CAN link client's filters, (identifier, mask) pairs, as the core applies them when it seals."""

    def __init__(self, filters: list[dict]):
        self.ids = np.array([f["can_id"] for f in filters], np.uint32)
        self.masks = np.array([f["can_mask"] for f in filters], np.uint32)
        self.arrays = (self.ids.ctypes.data, self.masks.ctypes.data, len(filters))


class LinkSealer:
    """The MACs of one direction of a CAN link session: a sequence number per record, never sent,
    never reused."""

    def __init__(self, session_key: bytes, direction: bytes):
        if len(session_key) != 32 or len(direction) > LABEL_BYTES:
            raise ValueError("a link session key is 32 bytes, its direction label at most 16")
        self._lib, self._s = _load(), _Sealer()
        self._lib.gc_sealer_init(self._s, session_key)
        ctypes.memmove(self._s.label, direction, len(direction))
        self._s.label_len = len(direction)
        self._out = ctypes.create_string_buffer(64 * RECORD)

    @property
    def seq(self) -> int:
        return self._s.seq

    def copy(self) -> LinkSealer:
        """A sealer in the same state: what this one makes next, made alongside."""
        twin = LinkSealer.__new__(LinkSealer)
        twin._lib, twin._s = self._lib, _Sealer.from_buffer_copy(self._s)
        twin._out = ctypes.create_string_buffer(len(self._out))
        return twin

    def seal(self, frames: np.ndarray, filters: LinkFilters | None = None) -> bytes:
        """The records of these frames (a FRAME_DTYPE array), in order; with `filters`, of those that
        pass them only."""
        n = len(frames)
        if len(self._out) < n * RECORD:
            self._out = ctypes.create_string_buffer(2 * n * RECORD)
        ids, masks, count = (None, None, -1) if filters is None else filters.arrays
        written = self._lib.gc_link_seal(self._s, frames.ctypes.data, n, ids, masks, count, self._out)
        return ctypes.string_at(self._out, written * RECORD)

    def send(self, frames: np.ndarray, fd: int) -> tuple[int, bytes]:
        """Seals the frames (unfiltered) and writes their records to the non-blocking socket `fd` in one
        call: (bytes the socket took, the records); the caller writes what it did not take. OSError
        when the socket fails."""
        n = len(frames)
        if len(self._out) < n * RECORD:
            self._out = ctypes.create_string_buffer(2 * n * RECORD)
        taken = self._lib.gc_link_send(self._s, frames.ctypes.data, n, fd, self._out)
        if taken < 0:
            raise OSError(-taken, os.strerror(-taken))
        return taken, self.records(n) if taken < n * RECORD else b""

    def entry(self) -> tuple[int, int, int]:
        """For compiled code that seals and writes frames itself: the addresses of gc_link_send, of this
        sealer and of its records' buffer (room for 64 frames), which `records` then reads."""
        return ctypes.cast(self._lib.gc_link_send, ctypes.c_void_p).value, ctypes.addressof(self._s), ctypes.addressof(self._out)

    def records(self, n: int) -> bytes:
        """The records of the last n frames sealed by the compiled send."""
        return self._out.raw[:n * RECORD]

    def open(self, records: bytes, out: np.ndarray) -> int:
        """Opens whole records into `out` (at least as long); returns how many verified: fewer than
        there were means the next one did not (forged, replayed, reordered or corrupted)."""
        n = len(records) // RECORD
        return self._lib.gc_link_open(self._s, records, n, out.ctypes.data)


def _layout(target: _Layout, message) -> None:
    target.length = message.length
    _fill_fields(target.f, message, FIELDS)


def _fill_fields(fields, message, names) -> None:
    """The layout of the message's signals `names`, in that order (a name it lacks: length 0)."""
    signals = {s.name: s for s in message.signals}
    for i, name in enumerate(names):
        s = signals.get(name)
        if s is None:
            continue
        if s.byte_order != "little_endian":
            raise ValueError(f"{message.name}.{name}: the frame core reads little-endian signals only")
        f = fields[i]
        f.start, f.length, f.is_signed = s.start, s.length, int(s.is_signed)
        f.scale, f.offset = float(s.scale), float(s.offset)
        f.minimum = -np.inf if s.minimum is None else float(s.minimum)
        f.maximum = np.inf if s.maximum is None else float(s.maximum)


class FrameCore:
    """One bridge's table and the compiled taker of its usual state frames."""

    def __init__(self, profile: str, n_joints: int, gate_rate: np.ndarray, gate_slack_s: float, gate_step: float):
        self._lib, t = _load(), CoreTable()
        messages = {m.frame_id: m for m in database(profile).messages}
        t.secoc, t.n_joints = int(profile == "secoc"), n_joints
        t.joint_state_base, t.joint_rate_base, t.gripper_state_id = JOINT_STATE_BASE, JOINT_RATE_BASE, GRIPPER_STATE_ID
        _layout(t.joint_state, messages[JOINT_STATE_BASE + 1])
        if t.secoc:
            _layout(t.joint_rate, messages[JOINT_RATE_BASE + 1])
        _layout(t.gripper_state, messages[GRIPPER_STATE_ID])
        t.heartbeat_base, t.state_sync_base = HEARTBEAT_BASE, STATE_SYNC_BASE
        _layout(t.heartbeat, messages[HEARTBEAT_BASE + 1])
        if t.secoc:
            _layout(t.state_sync, messages[STATE_SYNC_BASE + 1])
        t.gate_slack, t.gate_step = gate_slack_s, gate_step
        self.table = t
        n = n_joints

        def view(name: str) -> np.ndarray:
            return np.ctypeslib.as_array(getattr(t, name))[:n]

        self.position, self.velocity, self.received_at, self.rate_at = (
            view(k) for k in ("position", "velocity", "received_at", "rate_at"))
        self.enabled, self.watchdog, self.estopped, self.counter_echo, self.sent_counter, self.last_command = (
            view(k) for k in ("enabled", "watchdog", "estopped", "counter_echo", "sent_counter", "last_command"))
        self.reported_errors = view("reported_errors")
        self.received_at[:], self.rate_at[:], self.reported_errors[:] = -np.inf, -np.inf, -1
        view("gate_rate")[:] = gate_rate
        self.received = SlotMap({frame_id: _slot(frame_id) for frame_id in _state_frame_ids()},
                                np.ctypeslib.as_array(t.received), np.ctypeslib.as_array(t.has_received))
        self.challenges = SlotMap({node: node for node in range(1, NODES)}, np.ctypeslib.as_array(t.challenge),
                                  np.ctypeslib.as_array(t.has_challenge))
        self.heartbeat_at = np.ctypeslib.as_array(t.heartbeat_at)  # each node's last heartbeat (-inf: none)
        self.heartbeat_at[:] = -np.inf
        self.state_keys = StateKeys(t, self._lib)

    def take(self, frames: np.ndarray, start: int, n: int, now: float) -> int:
        """How many of frames[start:n] the core took, in order, from the first."""
        return self._lib.gc_take(self.table, frames.ctypes.data + start * FRAME_DTYPE.itemsize, n - start, now)

    def unhealthy_drive(self, now: float, timeout_s: float, max_echo_lag: int) -> tuple[str, int] | None:
        """The first drive that must stop the bridge and why ("silent", "e-stopped" or "lagging"), or
        None: a drive silent for timeout_s (any joint before the rest), else one e-stopped or whose
        accepted commands lag ours by more than max_echo_lag."""
        found = self._lib.gc_drives_unhealthy(self.table, now, timeout_s, max_echo_lag)
        return None if found == 0 else (DRIVE_FAULTS[found >> 8], found & 0xFF)


DRIVE_FAULTS = {1: "silent", 2: "e-stopped", 3: "lagging"}  # frame_core.c's GC_SILENT, GC_ESTOPPED, GC_LAGGING


def take_in_runs(core, frames: np.ndarray, now: float, take_other) -> int:
    """A burst in order: each run of usual frames by the core (FrameCore or DriveCore), each other
    frame by `take_other(index)` (the profile's rules in Python). Returns how many the core took."""
    n, done, by_core = len(frames), 0, 0
    while done < n:
        taken = core.take(frames, done, n, now)
        by_core += taken
        done += taken
        if done < n:
            take_other(done)
            done += 1
    return by_core


class MessageEncoder:
    """Every message of a profile, encoded by the core: each value first held within its signal's DBC
    range; signed messages (secoc: a Freshness and a MAC) under the key and at the freshness value
    given, checked ones (plain commands: a Counter and a CRC) at the counter given.

    `encode(items)` makes one frame per item, in one call: (frame id, {signal: value}, key or None,
    freshness or counter). The buffers stay allocated for MAX_BATCH frames a call."""

    MAX_BATCH = 64

    def __init__(self, profile: str):
        self._lib = _load()
        messages = sorted(database(profile).messages, key=lambda m: m.frame_id)
        self.table = (_Message * len(messages))()
        self.index, self.fields = {}, {}
        for i, message in enumerate(messages):
            names = [sig.name for sig in message.signals]
            if len(names) > MAX_FIELDS:
                raise ValueError(f"{message.name}: more than {MAX_FIELDS} signals")
            m = self.table[i]
            m.length, m.n_fields = message.length, len(names)
            _fill_fields(m.f, message, names)
            signed = "MAC" in names
            m.fresh = names.index("Freshness") if signed else -1
            m.mac = names.index("MAC") if signed else -1
            m.counter = names.index("Counter") if "CRC" in names else -1
            m.crc = names.index("CRC") if "CRC" in names else -1
            self.index[message.frame_id], self.fields[message.frame_id] = i, names
        n = self.MAX_BATCH
        self.which, self.ids = np.zeros(n, np.int32), np.zeros(n, np.uint32)
        self.values, self.keys, self.counts = np.zeros((n, MAX_FIELDS)), np.zeros((n, 16), np.uint8), np.zeros(n, np.uint64)
        self.out = frames_array(n)
        self._keys_set: list[bytes | None] = [None] * n  # what each row of `keys` holds
        # the buffers' addresses, once (numpy's .ctypes costs some microseconds a call)
        self._pointers = [ctypes.addressof(self.table)] + [a.ctypes.data for a in (self.which, self.ids, self.values,
                                                                                  self.keys, self.counts)]
        self._out = self.out.ctypes.data

    def encode(self, items) -> np.ndarray:
        """The frames of (frame id, {signal: value}, key or None, freshness or counter) items, in order."""
        n = len(items)
        if n > self.MAX_BATCH:
            return joined([self.encode(items[i:i + self.MAX_BATCH]) for i in range(0, n, self.MAX_BATCH)])
        which, ids, values, counts, keys_set = self.which, self.ids, self.values, self.counts, self._keys_set
        for i, (frame_id, signals, key, count) in enumerate(items):
            which[i], ids[i], counts[i] = self.index[frame_id], frame_id, count
            row = values[i]
            for k, name in enumerate(self.fields[frame_id]):
                row[k] = signals.get(name, 0.0)
            if key is not None and key is not keys_set[i]:
                self.keys[i], keys_set[i] = np.frombuffer(key, np.uint8), key
        self._lib.gc_encode(*self._pointers, n, self._out)
        return self.out[:n].copy()

    def messages(self, items) -> list:
        """As encode, as python-can Messages."""
        return as_messages(self.encode(items))


def _state_frame_ids() -> list[int]:
    return ([JOINT_STATE_BASE + j for j in range(1, MAX_JOINTS + 1)] + [GRIPPER_STATE_ID]
            + [JOINT_RATE_BASE + j for j in range(1, MAX_JOINTS + 1)])


def _slot(frame_id: int) -> int:
    """Where a state frame's freshness is kept (frame_core.c's slots)."""
    if JOINT_STATE_BASE < frame_id <= JOINT_STATE_BASE + MAX_JOINTS:
        return frame_id - JOINT_STATE_BASE
    if frame_id == GRIPPER_STATE_ID:
        return GRIPPER_NODE
    if JOINT_RATE_BASE < frame_id <= JOINT_RATE_BASE + MAX_JOINTS:
        return 8 + frame_id - JOINT_RATE_BASE
    raise KeyError(frame_id)


class SlotMap(MutableMapping):
    """A mapping whose keys in `slots` (key -> index) live in the core's arrays (`values`, and
    `present` saying which hold one), any other key in a dict: Python's rules and the compiled
    path read and write the same store."""

    def __init__(self, slots: dict[int, int], values: np.ndarray, present: np.ndarray):
        self._slots, self._values, self._present, self._other = slots, values, present, {}

    def __getitem__(self, key: int) -> int:
        i = self._slots.get(key)
        if i is None:
            return self._other[key]
        if not self._present[i]:
            raise KeyError(key)
        return int(self._values[i])

    def __setitem__(self, key: int, value: int) -> None:
        i = self._slots.get(key)
        if i is None:
            self._other[key] = value
        else:
            self._values[i], self._present[i] = value, 1

    def __delitem__(self, key: int) -> None:
        i = self._slots.get(key)
        if i is None:
            del self._other[key]
        elif not self._present[i]:
            raise KeyError(key)
        else:
            self._values[i], self._present[i] = 0, 0

    def __iter__(self) -> Iterator[int]:
        return iter([k for k, i in self._slots.items() if self._present[i]] + list(self._other))

    def __len__(self) -> int:
        return sum(1 for _ in self)


class StateKeys(MutableMapping):
    """secoc: each node's state key (from its challenge), kept in the core's table."""

    def __init__(self, table: CoreTable, lib: ctypes.CDLL):
        self._t, self._lib = table, lib

    def __getitem__(self, node: int) -> bytes:
        if not 1 <= node < NODES or not self._t.has_state_key[node]:
            raise KeyError(node)
        return bytes(self._t.state_key[node])

    def __setitem__(self, node: int, key: bytes) -> None:
        if not 1 <= node < NODES or len(key) != 16:
            raise KeyError(node)
        self._lib.gc_set_state_key(self._t, node, key)

    def __delitem__(self, node: int) -> None:
        if node not in self:
            raise KeyError(node)
        self._t.has_state_key[node] = 0

    def __iter__(self) -> Iterator[int]:
        return iter([n for n in range(1, NODES) if self._t.has_state_key[n]])

    def __len__(self) -> int:
        return sum(1 for _ in self)


class _Commands(ctypes.Structure):
    """frame_core.c's gc_commands."""

    _fields_ = [("secoc", ctypes.c_int32), ("joint_command_base", ctypes.c_int32), ("velocity", ctypes.c_int32),
                ("acceleration", ctypes.c_int32), ("enable", ctypes.c_int32), ("pad", ctypes.c_int32),
                ("command", _Message), ("session_mac_key", _HmacKey * MAX_JOINTS), ("no_session_key", _HmacKey),
                ("has_session", _I), ("sent", ctypes.c_uint64 * MAX_JOINTS), ("has_sent", _I)]


class CommandCore:
    """The bridge's joint commands, made by the core a cycle at a time: per joint its last counter
    (plain) or freshness in its session (secoc) and its session key. `sent` is that store as a
    mapping by frame identifier (other identifiers in a dict), for the profile's own rules."""

    def __init__(self, profile: str):
        self._lib, c = _load(), _Commands()
        encoder = MessageEncoder(profile)
        frame_id = JOINT_COMMAND_BASE + 1  # every joint's JointCommand has the same layout
        ctypes.memmove(ctypes.byref(c.command), ctypes.byref(encoder.table[encoder.index[frame_id]]), ctypes.sizeof(_Message))
        names = encoder.fields[frame_id]
        c.secoc, c.joint_command_base = int(profile == "secoc"), JOINT_COMMAND_BASE
        c.velocity, c.acceleration, c.enable = (names.index(k) for k in ("VelocityCmd", "AccelCmd", "Enable"))
        self._lib.gc_commands_init(c)
        self.table = c
        self._store = (np.ctypeslib.as_array(c.sent), np.ctypeslib.as_array(c.has_sent))
        self.sent = SlotMap({JOINT_COMMAND_BASE + j + 1: j for j in range(MAX_JOINTS)}, *self._store)
        self.rate, self.accel = np.zeros(MAX_JOINTS), np.zeros(MAX_JOINTS)
        self.out = frames_array(MAX_JOINTS)
        self._pointers = (self.rate.ctypes.data, self.accel.ctypes.data)
        self._out = self.out.ctypes.data

    def set_session(self, joint: int, key: bytes | None) -> None:
        """Joint `joint`'s (1-based) session key, or None once it has none (secoc)."""
        if 1 <= joint <= MAX_JOINTS:
            self._lib.gc_set_command_key(self.table, joint - 1, key)

    def open_session(self, node: int, key: bytes) -> MutableMapping[int, int]:
        """A new session on a node (secoc): its last freshness sent by frame identifier, from none; a
        joint's commands' kept here."""
        if not 1 <= node <= MAX_JOINTS:
            return {}
        frame_id = JOINT_COMMAND_BASE + node
        self.sent.pop(frame_id, None)
        self.set_session(node, key)
        return SlotMap({frame_id: node - 1}, *self._store)

    def entry(self) -> tuple[int, int, int]:
        """For compiled code that makes the commands itself: the addresses of gc_joint_commands, of this
        core's table and of the buffer it fills (`out`)."""
        return ctypes.cast(self._lib.gc_joint_commands, ctypes.c_void_p).value, ctypes.addressof(self.table), self._out

    def make(self, rate: np.ndarray, accel: np.ndarray, enable: bool = True) -> np.ndarray:
        """The command frames of joints 1..len(rate), each joint's counter or freshness advanced: the
        core's buffer, valid until the next call (a structured array's copy costs more than the call)."""
        n = len(rate)
        if n > MAX_JOINTS:
            raise ValueError(f"at most {MAX_JOINTS} joints")
        self.rate[:n], self.accel[:n] = rate, accel
        self._lib.gc_joint_commands(self.table, n, *self._pointers, int(enable), self._out)
        return self.out[:n]


class _Drives(ctypes.Structure):
    """frame_core.c's gc_drives."""

    _fields_ = [("secoc", ctypes.c_int32), ("n_joints", ctypes.c_int32), ("joint_command_base", ctypes.c_int32),
                ("velocity", ctypes.c_int32), ("enable", ctypes.c_int32), ("max_counter_step", ctypes.c_int32),
                ("command", _Message), ("session_key", (ctypes.c_uint8 * 16) * MAX_JOINTS),
                ("session_mac_key", _HmacKey * MAX_JOINTS), ("has_session", _I),
                ("received", ctypes.c_uint64 * MAX_JOINTS), ("has_received", _I), ("echo", _I), ("has_echo", _I),
                ("target", _J), ("last_valid", _J), ("qd_max", _J),
                ("accepted", ctypes.c_int64), ("counter_gaps", ctypes.c_int64), ("taken", ctypes.c_int64)]


class DriveCore:
    """The drives' table and the compiled taker of their usual joint commands (DriveSet.poll): the
    targets, the times of the last valid commands, and per joint its session key (secoc), the last
    freshness or counter accepted and the echo; Python's rules read and write the same store."""

    def __init__(self, profile: str, n_joints: int, qd_max: np.ndarray, max_counter_step: int):
        self._lib, d = _load(), _Drives()
        encoder = MessageEncoder(profile)
        frame_id = JOINT_COMMAND_BASE + 1
        ctypes.memmove(ctypes.byref(d.command), ctypes.byref(encoder.table[encoder.index[frame_id]]),
                       ctypes.sizeof(_Message))
        names = encoder.fields[frame_id]
        d.secoc, d.n_joints, d.joint_command_base = int(profile == "secoc"), n_joints, JOINT_COMMAND_BASE
        d.velocity, d.enable, d.max_counter_step = names.index("VelocityCmd"), names.index("Enable"), max_counter_step
        self.table, n = d, n_joints
        self.target, self.last_valid = (np.ctypeslib.as_array(getattr(d, k))[:n] for k in ("target", "last_valid"))
        np.ctypeslib.as_array(d.qd_max)[:n] = qd_max
        self.last_valid[:] = -np.inf
        slots = {JOINT_COMMAND_BASE + j + 1: j for j in range(n)}
        received, has_received = np.ctypeslib.as_array(d.received), np.ctypeslib.as_array(d.has_received)
        # per joint node, its command freshness (secoc) or counter (plain); echoes by command identifier
        self.received = {j + 1: SlotMap({JOINT_COMMAND_BASE + j + 1: j}, received, has_received) for j in range(n)}
        self.counters = SlotMap(slots, received, has_received)
        self.echoes = SlotMap(slots, np.ctypeslib.as_array(d.echo), np.ctypeslib.as_array(d.has_echo))

    def set_session(self, joint: int, key: bytes | None) -> None:
        """Joint `joint`'s (1-based) session key, or None once it has none."""
        if 1 <= joint <= self.table.n_joints:
            self._lib.gc_set_session_key(self.table, joint - 1, key)

    def take(self, frames: np.ndarray, start: int, n: int, now: float) -> int:
        """How many of frames[start:n] the core took, in order, from the first."""
        return self._lib.gc_drives_take(self.table, frames.ctypes.data + start * FRAME_DTYPE.itemsize, n - start, now)
