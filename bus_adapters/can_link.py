"""An authenticated CAN link over TCP: the rig emulator serves its virtual CAN channel to the bridge
on loopback, and to nobody else. The bridge's side is a python-can bus (`CanLinkBus`).

It replaces python-can-remote for the cross-process case: that server also serves files over HTTP
(following `../`) and trusts websocket length headers. This protocol has nothing of variable length,
so there is no size to trust:
- Handshake. The server sends "GCL2", a 16-byte nonce and its CAN profile (8 bytes). The client
  refuses a profile other than its own (naming both); else it answers with its own 16-byte nonce, its
  profile and HMAC-SHA256(rig secret, "client" | both nonces | both profiles). The server checks it
  and answers with its own proof, so the bridge also knows it reached the rig. A wrong proof, another
  profile, or no whole answer within HANDSHAKE_TIMEOUT_S (for the whole handshake) closes the
  connection; the server counts it. At most MAX_PENDING connections are in their handshake at once,
  held by one thread; a newer one closes the oldest (CanLinkServer says why).
- Frames both ways, RECORD bytes each: identifier (4 bytes, bit 31 set for an extended one), DLC
  (1), data (8, zero-padded), timestamp (8, a double). Then a 64-bit truncated HMAC-SHA256 under a
  session key derived from the secret and both nonces, over a per-direction sequence number and the
  record. A frame that does not verify (forged, replayed, reordered or corrupted) closes the
  connection: on a reliable stream it can only be an attack.
- Filters. The bridge's `set_filters` travels to the server as records of the same form with a
  reserved identifier (FILTERS_CLEAR, then one FILTER_ADD per filter: identifier and mask in the
  data), and the server forwards only the frames that match, so a flood of other identifiers on the
  rig's bus never crosses the link (as SocketCAN's kernel filters keep it out of the bridge's socket).
One bridge at a time: a second authenticated client is refused while one is connected.

The rig secret is a key file that only its owner can read or write, in a folder only its owner can
write (`read_private_file`), created on the rig side only (`load_or_create_key(create=True)`: the rig
emulator, or `grapple rig-key`).
"""

from __future__ import annotations

import array
import errno
import fcntl
import hashlib
import hmac
import os
import pwd
import secrets
import select
import selectors
import socket
import stat
import struct
import tempfile
import termios
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from bus_adapters.can_protocol import ProfileMismatch
from bus_adapters.frame_core import RECORD, Frame, LinkFilters, LinkSealer, as_frames, frames_array, frames_of
from bus_adapters.transports import SetupError

NONCE = 16
PROOF = 32
PROFILE = 8  # the CAN profile's name, zero-padded: a mismatch is refused at the handshake
MAGIC = b"GCL2"
HELLO = len(MAGIC) + NONCE + PROFILE  # server: magic, nonce, profile
ANSWER = NONCE + PROFILE + PROOF  # client: nonce, profile, proof
HANDSHAKE_TIMEOUT_S = 2.0  # for the whole handshake, however the bytes drip in
MAX_PENDING = 16  # connections in their handshake at once; a newer one closes the oldest
ACCEPT_BACKOFF_S, ACCEPT_BACKOFF_MAX_S = 0.05, 1.0
_EXTENDED = 1 << 31
# reserved identifiers of control records (no CAN identifier has bits 29-30 set)
FILTERS_CLEAR = 0x7FFF_FFFF
FILTER_ADD = 0x7FFF_FFFE
MAX_FILTERS = 64
_FILTER = struct.Struct("<II")
KEY_ENV = "GRAPPLE_RIG_KEY"


class KeyFileError(SetupError, PermissionError):
    """The rig secret's key file (or a credential file) is missing, malformed, or not private to its
    owner: owned by another user, open to others, a symbolic link, or in a folder others can write."""


def default_key_path() -> Path:
    """$GRAPPLE_RIG_KEY, else grapple/rig.key under $XDG_CONFIG_HOME (default ~/.config)."""
    if os.environ.get(KEY_ENV):
        return Path(os.environ[KEY_ENV])
    config = Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")
    return config / "grapple" / "rig.key"


def _owner(uid: int) -> str:
    try:
        return f"{pwd.getpwuid(uid).pw_name} (uid {uid})"
    except KeyError:
        return f"uid {uid}"


def check_private_folder(folder: Path, what: str = "the rig key") -> None:
    """Refuse a folder that another user owns or that group or others can write (as ssh does for
    ~/.ssh): whoever can write it can swap the file in it."""
    info = folder.stat()
    if info.st_uid not in (os.geteuid(), 0):
        raise KeyFileError(f"{folder}: the folder of {what} belongs to {_owner(info.st_uid)}, not to you; "
                           f"keep {what} in a folder of your own (mkdir -m 700)")
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise KeyFileError(f"{folder}: the folder of {what} can be written by others (mode {info.st_mode & 0o777:o}); "
                           f"chmod go-w {folder}, or keep {what} in a folder of your own")


def read_private_file(path: Path, what: str = "the rig key") -> str:
    """The text of a key or credential file that only its owner, the running user, can read or write,
    in a folder others cannot write; KeyFileError naming the file and the fix otherwise."""
    check_private_folder(path.parent if str(path.parent) else Path("."), what)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise KeyFileError(f"{path}: {what} is a symbolic link; give the file itself") from None
        raise KeyFileError(f"{path}: cannot read {what} ({exc.strerror})") from None
    with os.fdopen(fd) as f:
        info = os.fstat(f.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise KeyFileError(f"{path}: {what} is not a regular file")
        if info.st_uid != os.geteuid():
            raise KeyFileError(f"{path}: {what} belongs to {_owner(info.st_uid)}, not to you ({_owner(os.geteuid())}): "
                               f"anyone who wrote it knows it; provision your own (grapple rig-key)")
        if info.st_mode & 0o077:
            raise KeyFileError(f"{path}: {what} is open to others (mode {info.st_mode & 0o777:o}); chmod 600 {path}")
        return f.read()


def load_or_create_key(path: Path | None = None, create: bool = False) -> bytes:
    """The rig secret (32 random bytes, hex in the file), refused unless private (read_private_file).
    Only the rig side creates it (`create`: the emulator, or `grapple rig-key`), mode 0600 in a folder
    of mode 0700; a bridge that finds none is told how to provision it."""
    path = Path(path) if path is not None else default_key_path()
    if not path.exists() and not path.is_symlink():
        if not create:
            raise KeyFileError(f"{path}: no rig key; provision it on the rig (grapple rig-key --key {path}) and copy "
                               "it here with mode 600, or pass --can-key")
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        check_private_folder(path.parent)
        # written whole under a private temporary name, then linked into place: a process starting at
        # the same moment sees no key or the whole key, never half
        fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=".rig-key-")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(secrets.token_hex(32) + "\n")
            try:
                os.link(temporary, path)
            except FileExistsError:
                pass  # the other process was first: use its key
        finally:
            os.unlink(temporary)
    try:
        key = bytes.fromhex(read_private_file(path).strip())
    except ValueError:
        raise KeyFileError(f"{path}: not a rig key (hex digits expected)") from None
    if len(key) < 16:
        raise KeyFileError(f"{path}: the rig key is too short ({len(key)} bytes, at least 16)")
    return key


def _proof(key: bytes, role: bytes, *parts: bytes) -> bytes:
    return hmac.new(key, b"grapple-can-link/2 " + role + b"".join(parts), hashlib.sha256).digest()


def _profile_field(profile: str) -> bytes:
    return profile.encode().ljust(PROFILE, b"\0")[:PROFILE]


def _profile_name(field: bytes) -> str:
    return field.rstrip(b"\0").decode("ascii", "replace") or "?"


def _pack(msgs: list[can.Message], sealer: LinkSealer) -> bytes:
    """The sealed records of these frames, in order."""
    return sealer.seal(frames_of(msgs))


def _unpack(blob: bytes, opener: LinkSealer) -> can.Message | None:
    """The frame in a record as a python-can Message, or None when its MAC does not verify."""
    out = frames_array(1)
    if opener.open(blob, out) != 1:
        return None
    (frame,) = as_frames(out)
    return can.Message(arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended_id, data=frame.data,
                       timestamp=frame.timestamp)


def _read_exactly(sock: socket.socket, n: int, deadline: float | None) -> bytes:
    """n bytes, all of them before the monotonic `deadline` (None: no deadline)."""
    chunks, got = [], 0
    while got < n:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("timed out")
            sock.settimeout(left)
        else:
            sock.settimeout(None)
        chunk = sock.recv(n - got)
        if not chunk:
            raise ConnectionError("the link closed")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _session_key(key: bytes, server_nonce: bytes, client_nonce: bytes) -> bytes:
    return _proof(key, b"session", server_nonce, client_nonce)


@dataclass
class LinkCounters:
    clients_accepted: int = 0
    clients_refused: int = 0  # no proof, a wrong one, too late, another CAN profile, or a second bridge
    handshakes_evicted: int = 0  # unauthenticated connections closed for a newer one (MAX_PENDING)
    accept_errors: int = 0  # accept() failures survived (out of descriptors, ...)
    frames_rejected: int = 0  # MAC did not verify: the connection was closed
    frames_in: int = 0
    frames_out: int = 0
    frames_filtered: int = 0  # frames on the rig's bus that the bridge's filters keep off the link


@dataclass
class _Pending:
    """A connection that has not proved it holds the key yet."""

    conn: socket.socket
    deadline: float
    nonce: bytes
    answer: bytes = b""


class CanLinkServer:
    """Serves an in-process virtual CAN channel to one authenticated client at a time, on 127.0.0.1
    unless told otherwise.

    Connections that have not proved they hold the key are held by one thread (a selector), at most
    MAX_PENDING at once: a new one beyond that closes the oldest, so a flood of idle or dripping
    connections costs neither descriptors nor threads beyond the cap, and each has HANDSHAKE_TIMEOUT_S
    for its whole handshake. A failed accept (out of descriptors) is counted, logged and retried after
    a back-off. The authenticated bridge gets the one serving thread (and its writer)."""

    def __init__(self, channel: str, port: int, key: bytes, host: str = "127.0.0.1", profile: str = "secoc",
                 log=None):
        self.key, self.profile, self.log = key, profile, log or (lambda _text: None)
        self.counters = LinkCounters()
        try:
            self.sock = socket.create_server((host, port), backlog=MAX_PENDING)
        except OSError as exc:
            raise ConnectionError(f"cannot serve CAN on {host}:{port}: {exc.strerror or exc} (another rig emulator? "
                                  "the port is the scenario's hil.can_remote_port)") from exc
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._client: socket.socket | None = None
        self._filters: list[dict] | None = None  # the connected bridge's filters (None: everything)
        self._link_filters: LinkFilters | None = None
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._write_lock = threading.Lock()
        self._outbound: LinkSealer | None = None  # the connected client's sealer, to it
        self.pending = 0  # connections in their handshake now
        self._wake_r, self._wake_w = socket.socketpair()  # close() wakes the selector
        # made here, not in the thread: a server that cannot have its selector fails at once (out of descriptors)
        selector = selectors.DefaultSelector()
        selector.register(self.sock, selectors.EVENT_READ)
        selector.register(self._wake_r, selectors.EVENT_READ)
        self._thread = threading.Thread(target=self._handshakes, args=(selector,), name="can-link-accept", daemon=True)
        self._thread.start()

    def _handshakes(self, selector: selectors.BaseSelector) -> None:
        pending: dict[socket.socket, _Pending] = {}  # oldest first
        resume_accept = 0.0
        backoff = ACCEPT_BACKOFF_S
        try:
            while not self._closing.is_set():
                now = time.monotonic()
                for conn in [c for c, p in pending.items() if p.deadline <= now]:
                    self._drop(selector, pending, conn)
                if resume_accept and now >= resume_accept:
                    selector.register(self.sock, selectors.EVENT_READ)
                    resume_accept = 0.0
                wake = min([p.deadline for p in pending.values()] + ([resume_accept] if resume_accept else []), default=None)
                events = selector.select(None if wake is None else max(wake - now, 0.0))
                for handle, _ in events:
                    if handle.fileobj is self._wake_r:
                        return
                    if handle.fileobj is self.sock:
                        try:
                            self._accept_some(selector, pending)
                            backoff = ACCEPT_BACKOFF_S
                        except OSError as exc:
                            if self._closing.is_set():
                                return
                            # out of descriptors (EMFILE, ENFILE) or buffers: free the oldest handshake,
                            # stop listening for a moment, then accept again
                            self.counters.accept_errors += 1
                            if pending:
                                self._drop(selector, pending, next(iter(pending)), evicted=True)
                            self.log(f"CAN link: accept failed ({exc.strerror or exc}); accepting again in {backoff:g} s")
                            selector.unregister(self.sock)
                            resume_accept = time.monotonic() + backoff
                            backoff = min(2 * backoff, ACCEPT_BACKOFF_MAX_S)
                    else:
                        self._read_answer(selector, pending, handle.fileobj)
                self.pending = len(pending)
        finally:
            for conn in list(pending):
                conn.close()
            selector.close()

    def _accept_some(self, selector, pending: dict) -> None:
        for _ in range(MAX_PENDING):
            try:
                conn, _ = self.sock.accept()
            except BlockingIOError:
                return
            if len(pending) >= MAX_PENDING:
                self._drop(selector, pending, next(iter(pending)), evicted=True)
            conn.setblocking(False)
            nonce = secrets.token_bytes(NONCE)
            try:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                conn.send(MAGIC + nonce + _profile_field(self.profile))  # a fresh socket's buffer takes it whole
            except OSError:
                conn.close()
                self.counters.clients_refused += 1
                continue
            pending[conn] = _Pending(conn, time.monotonic() + HANDSHAKE_TIMEOUT_S, nonce)
            selector.register(conn, selectors.EVENT_READ)

    def _drop(self, selector, pending: dict, conn: socket.socket, evicted: bool = False) -> None:
        selector.unregister(conn)
        del pending[conn]
        conn.close()
        if evicted:
            self.counters.handshakes_evicted += 1
        else:
            self.counters.clients_refused += 1

    def _read_answer(self, selector, pending: dict, conn: socket.socket) -> None:
        p = pending[conn]
        try:
            chunk = conn.recv(ANSWER - len(p.answer))
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(selector, pending, conn)
            return
        p.answer += chunk
        if len(p.answer) < ANSWER:
            return
        selector.unregister(conn)
        del pending[conn]
        client_nonce, profile, proof = p.answer[:NONCE], p.answer[NONCE:NONCE + PROFILE], p.answer[NONCE + PROFILE:]
        own = _profile_field(self.profile)
        expected = _proof(self.key, b"client", p.nonce, client_nonce, profile, own)
        with self._lock:  # a second bridge gets no proof: its handshake fails
            accepted = hmac.compare_digest(proof, expected) and profile == own and self._client is None
            if accepted:
                self._client = conn
                self.counters.clients_accepted += 1
            else:
                self.counters.clients_refused += 1
        if not accepted:
            if hmac.compare_digest(proof, expected) and profile != own:
                self.log(f"CAN link: refused a bridge with CAN profile {_profile_name(profile)!r}; this rig's is "
                         f"{self.profile!r} (hil.can_profile)")
            conn.close()
            return
        threading.Thread(target=self._serve, args=(conn, p.nonce, client_nonce), name="can-link-client",
                         daemon=True).start()

    def _serve(self, conn: socket.socket, server_nonce: bytes, client_nonce: bytes) -> None:
        with conn:
            try:
                conn.setblocking(True)
                conn.sendall(_proof(self.key, b"server", client_nonce, server_nonce, _profile_field(self.profile)))
            except OSError:
                with self._lock:
                    self._client = None
                return
            session = _session_key(self.key, server_nonce, client_nonce)
            inbound, outbound = LinkSealer(session, b"to-rig"), LinkSealer(session, b"to-bridge")
            with self._lock:
                self._outbound = outbound
            writer = threading.Thread(target=self._forward_bus, args=(conn, outbound), name="can-link-out", daemon=True)
            writer.start()
            filters: list[dict] = []
            try:
                while not self._closing.is_set():
                    msg = _unpack(_read_exactly(conn, RECORD, None), inbound)
                    if msg is None:
                        self.counters.frames_rejected += 1
                        return
                    if msg.is_extended_id and msg.arbitration_id in (FILTERS_CLEAR, FILTER_ADD):
                        filters = self._filter_record(msg, filters)
                        continue
                    self.counters.frames_in += 1
                    self.bus.send(msg)
            except (OSError, ConnectionError):
                return
            finally:
                with self._lock:
                    self._client = self._outbound = None
                    self._filters = self._link_filters = None

    def _filter_record(self, msg: can.Message, filters: list[dict]) -> list[dict]:
        """The client's filter list after one control record (at most MAX_FILTERS: more are ignored)."""
        if msg.arbitration_id == FILTERS_CLEAR:
            filters = []
        elif len(filters) < MAX_FILTERS and len(msg.data) == _FILTER.size:
            can_id, mask = _FILTER.unpack(bytes(msg.data))
            filters = [*filters, {"can_id": can_id & 0x1FFF_FFFF, "can_mask": mask & 0x1FFF_FFFF}]
        self._link_filters = LinkFilters(filters) if filters else None  # as the frame core applies them (send)
        self._filters = filters or None
        return filters

    def _matches(self, msg: can.Message) -> bool:
        filters = self._filters
        return filters is None or any((msg.arbitration_id ^ f["can_id"]) & f["can_mask"] == 0 for f in filters)

    def _forward_bus(self, conn: socket.socket, outbound: LinkSealer) -> None:
        """The channel's frames to the client, each burst (everything queued once one arrives) in one write."""
        try:
            while not self._closing.is_set() and self._client is conn:
                msg = self.bus.recv(0.05)
                burst = []
                while msg is not None:
                    if self._matches(msg):
                        burst.append(msg)
                    else:
                        self.counters.frames_filtered += 1
                    msg = self.bus.recv(0.0)
                if burst:
                    self._write(conn, outbound, frames_of(burst))
        except OSError:
            pass

    def _write(self, conn: socket.socket, outbound: LinkSealer, frames: np.ndarray,
               filters: LinkFilters | None = None) -> int:
        """Seal and write frames (those that pass `filters`); returns how many were written."""
        with self._write_lock:  # the sealer's sequence is the order on the wire
            records = outbound.seal(frames, filters)
            conn.sendall(records)
            written = len(records) // RECORD
            self.counters.frames_out += written
            return written

    def let_inbound_in(self, patience_s: float) -> None:
        """Yield this thread's CPU until the client's records waiting in the kernel have been read and
        filed on the channel, for at most `patience_s`: a caller at the serving thread's SCHED_FIFO
        priority is not preempted by it, and one yield may pass to another thread first."""
        with self._lock:
            client = self._client
        if client is None:
            return
        deadline = time.monotonic() + patience_s
        waiting = array.array("i", [0])
        while True:
            os.sched_yield()
            try:
                fcntl.ioctl(client, termios.FIONREAD, waiting)
            except OSError:
                return  # the client has gone
            if not waiting[0] or time.monotonic() > deadline:
                return

    def send(self, frames: np.ndarray) -> bool:
        """Frames of this process's own nodes (the emulated drives; a frame array) to the client, written
        now by the caller's thread rather than through the channel and the link's thread: the rig's tick
        puts its states on the wire at its instant. The client's filters apply; False (nothing sent) when
        no client is connected, as on a bus nobody listens to."""
        with self._lock:
            client, outbound = self._client, self._outbound
        if client is None or outbound is None:
            return False
        try:
            written = self._write(client, outbound, frames, self._link_filters)
        except OSError:
            return False  # the client has gone: its serving thread ends the session
        self.counters.frames_filtered += len(frames) - written
        return True

    def close(self) -> None:
        self._closing.set()
        self._wake_w.send(b"x")
        self._thread.join(timeout=2)
        self.sock.close()
        self._wake_r.close()
        self._wake_w.close()
        with self._lock:
            client = self._client
        if client is not None:
            try:
                client.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self.bus.shutdown()


class CanLinkBus(can.BusABC):
    """The bridge's end of a CAN link: a python-can bus on `tcp://HOST:PORT`, authenticated with the
    rig secret (`key`, or the key file at `key_file`, default `default_key_path()`)."""

    def __init__(self, channel: str, key: bytes | None = None, key_file: str | None = None,
                 connect_timeout: float = 5.0, profile: str = "secoc", **kwargs):
        host, _, port = channel.removeprefix("tcp://").rstrip("/").rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"CAN link channel must be tcp://HOST:PORT, got {channel!r}")
        key = key if key is not None else load_or_create_key(Path(key_file) if key_file else None)
        self.sock = socket.create_connection((host, int(port)), timeout=connect_timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        own = _profile_field(profile)
        deadline = time.monotonic() + connect_timeout
        try:
            hello = _read_exactly(self.sock, HELLO, deadline)
            if not hello.startswith(MAGIC):
                raise ConnectionError("not a Grapple CAN link (or another version of it)")
            server_nonce, theirs = hello[len(MAGIC):len(MAGIC) + NONCE], hello[len(MAGIC) + NONCE:]
            if theirs != own:
                self.sock.close()
                raise ProfileMismatch(f"the rig at {channel} speaks CAN profile {_profile_name(theirs)!r}, this bridge "
                                      f"{profile!r} (hil.can_profile): make them the same")
            client_nonce = secrets.token_bytes(NONCE)
            self.sock.sendall(client_nonce + own + _proof(key, b"client", server_nonce, client_nonce, own, theirs))
            answer = _read_exactly(self.sock, PROOF, deadline)
        except (OSError, ConnectionError) as exc:
            self.sock.close()
            raise ConnectionError(f"the CAN link at {channel} refused this bridge (wrong rig key, or another bridge "
                                  f"is connected): {exc}") from exc
        if not hmac.compare_digest(answer, _proof(key, b"server", client_nonce, server_nonce, theirs)):
            self.sock.close()
            raise ConnectionError(f"the CAN link at {channel} could not prove it holds the rig key")
        session = _session_key(key, server_nonce, client_nonce)
        self._out, self._in = LinkSealer(session, b"to-rig"), LinkSealer(session, b"to-bridge")
        self._buffer = b""
        self._no_frames = frames_array(0)
        self.sock.setblocking(False)
        self.channel_info = f"CAN link {channel}"
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._write(_pack([msg], self._out), timeout)

    def send_frames(self, frames: np.ndarray, timeout: float | None = None) -> None:
        """A frame array (bus_adapters.frame_core) in one write, in order: a cycle's commands leave
        together, sealed and written by the frame core in one call (the rest, if the socket took only
        part, as `send` writes)."""
        try:
            taken, records = self._out.send(frames, self.sock.fileno())
        except OSError as exc:
            raise can.CanOperationError(f"CAN link: {exc}") from exc
        if records:
            self._write(records[taken:], timeout)

    def direct_send(self) -> tuple[int, int, int, int]:
        """For compiled code that writes a cycle's frames itself (grapple/hil/cycle.c): gc_link_send,
        this end's sealer and records' buffer (LinkSealer.entry) and the socket; `finish_direct` then."""
        return (*self._out.entry(), self.sock.fileno())

    def finish_direct(self, n: int, taken: int, timeout: float | None = None) -> None:
        """After the compiled write of n frames that returned `taken`: the rest of their records, as
        `send` writes; CanOperationError if the socket failed (taken < 0: -errno)."""
        if taken < 0:
            raise can.CanOperationError(f"CAN link: {os.strerror(-taken)}")
        if taken < n * RECORD:
            self._write(self._out.records(n)[taken:], timeout)

    def _write(self, records: bytes, timeout: float | None) -> None:
        view = memoryview(records)
        while view:
            try:
                sent = self.sock.send(view)
            except BlockingIOError:
                select.select([], [self.sock], [], timeout)
                continue
            except OSError as exc:
                raise can.CanOperationError(f"CAN link: {exc}") from exc
            view = view[sent:]

    def _apply_filters(self, filters) -> None:
        """Send the filters to the server, which then forwards only matching frames (python-can still
        checks them here too)."""
        if not hasattr(self, "_out"):
            return
        records = [can.Message(arbitration_id=FILTERS_CLEAR, is_extended_id=True, data=b"")]
        records += [can.Message(arbitration_id=FILTER_ADD, is_extended_id=True,
                                data=_FILTER.pack(f["can_id"], f.get("can_mask", 0x1FFF_FFFF)))
                    for f in (filters or [])[:MAX_FILTERS]]
        for record in records:
            self.send(record)

    def _fill(self, timeout: float | None) -> bool:
        """At least one whole record buffered (reading what the socket has); False after `timeout`."""
        while len(self._buffer) < RECORD:
            ready, _, _ = select.select([self.sock], [], [], timeout)
            if not ready:
                return False
            try:
                chunk = self.sock.recv(64 * RECORD)
            except BlockingIOError:
                continue
            except OSError as exc:
                raise can.CanOperationError(f"CAN link: {exc}") from exc
            if not chunk:
                raise can.CanOperationError("CAN link: the rig closed the connection")
            self._buffer += chunk
        return True

    def _recv_internal(self, timeout: float | None):
        if not self._fill(timeout):
            return None, False
        blob, self._buffer = self._buffer[:RECORD], self._buffer[RECORD:]
        msg = _unpack(blob, self._in)
        if msg is None:
            raise can.CanOperationError("CAN link: a frame from the rig did not verify")
        return msg, False

    def recv_frames(self, timeout: float | None) -> np.ndarray:
        """Every whole frame the link holds now, waiting up to `timeout` for the first, as a frame array
        (bus_adapters.frame_core): for the bridge's compiled state taker. The server applies the
        bus's filters; a record that does not verify fails the link."""
        if not self._fill(timeout):
            return self._no_frames
        try:  # and whatever else has arrived meanwhile, without waiting
            while chunk := self.sock.recv(64 * RECORD):
                self._buffer += chunk
        except BlockingIOError:
            pass
        except OSError as exc:
            raise can.CanOperationError(f"CAN link: {exc}") from exc
        n = len(self._buffer) // RECORD
        blobs, self._buffer = self._buffer[:n * RECORD], self._buffer[n * RECORD:]
        frames = frames_array(n)
        if self._in.open(blobs, frames) != n:
            raise can.CanOperationError("CAN link: a frame from the rig did not verify")
        return frames

    def recv_burst(self, timeout: float | None) -> list[Frame]:
        """As recv_frames, as Frames, with python-can's own check of the bus's filters."""
        return [f for f in as_frames(self.recv_frames(timeout)) if self._matches_filters(f)]

    def shutdown(self) -> None:
        try:
            self.sock.close()
        finally:
            super().shutdown()
