"""The authenticated CAN link between the rig emulator and the bridge, attacked from a second
process's point of view (loopback only): file requests, huge headers, no key, a wrong key, a second
bridge, forged and replayed frames; and the drives' own clamp on what arrives."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from bus_adapters.can_link import HELLO, RECORD, CanLinkBus, CanLinkServer, KeyFileError, _pack, load_or_create_key
from bus_adapters.can_protocol import CommandSigner
from bus_adapters.can_transport import BusConfig, open_bus
from bus_adapters.drives import DriveSet
from bus_adapters.frame_core import frames_of

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def key(tmp_path) -> bytes:
    return load_or_create_key(tmp_path / "rig.key", create=True)


@pytest.fixture
def link(key, request):
    server = CanLinkServer(f"link_{request.node.name}", 0, key)
    rig = can.Bus(interface="virtual", channel=f"link_{request.node.name}", receive_own_messages=False)
    yield server, rig
    rig.shutdown()
    server.close()


def _wait(predicate, seconds: float = 5.0) -> bool:
    deadline = time.monotonic() + seconds
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.02)
    return predicate()


def _read_until_closed(s: socket.socket) -> bytes:
    """What the server sends before it closes (a reset counts as closed: it read less than we sent)."""
    s.settimeout(10)
    got = b""
    try:
        while chunk := s.recv(4096):
            got += chunk
    except ConnectionResetError:
        pass
    return got


def test_the_key_file_is_made_private_and_refused_when_it_is_not(tmp_path):
    path = tmp_path / "sub" / "rig.key"
    key = load_or_create_key(path, create=True)
    assert len(key) == 32 and path.stat().st_mode & 0o777 == 0o600
    assert load_or_create_key(path) == key
    path.chmod(0o644)
    with pytest.raises(KeyFileError, match="open to others"):
        load_or_create_key(path)
    with pytest.raises(KeyFileError, match="no rig key"):
        load_or_create_key(tmp_path / "absent.key", create=False)


def test_frames_cross_between_processes_for_the_key_holder(link, key, tmp_path):
    server, rig = link
    key_file = tmp_path / "rig.key"  # the fixture's key, as the bridge process reads it
    child = subprocess.Popen([sys.executable, "-c", (
        "import can\n"
        "from bus_adapters.can_transport import BusConfig, open_bus\n"
        f"bus = open_bus(BusConfig('grapple', 'tcp://127.0.0.1:{server.port}', {str(key_file)!r}))\n"
        "msg = bus.recv(10)\n"
        "bus.send(can.Message(arbitration_id=msg.arbitration_id + 0x80, data=msg.data, is_extended_id=False))\n"
        "bus.shutdown()\n")], cwd=ROOT)
    try:
        reply = None
        deadline = time.monotonic() + 15
        while reply is None and time.monotonic() < deadline:
            rig.send(CommandSigner().joint_command(1, 0.25))
            reply = rig.recv(0.5)
        assert reply is not None and reply.arbitration_id == 0x181
    finally:
        assert child.wait(timeout=20) == 0
    assert server.counters.clients_accepted == 1 and server.counters.frames_in == 1


def test_a_wrong_key_is_refused_and_counted(link, tmp_path):
    server, rig = link
    with pytest.raises(ConnectionError, match="refused this bridge"):
        CanLinkBus(f"tcp://127.0.0.1:{server.port}", key=b"not the rig's secret, 32 bytes..")
    assert _wait(lambda: server.counters.clients_refused == 1)
    assert rig.recv(0.2) is None  # nothing reached the drives


def test_the_server_serves_no_files_and_trusts_no_length(link):
    server, _ = link
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        s.sendall(b"GET /../../../../etc/hostname HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n\r\n")
        got = _read_until_closed(s)
    assert len(got) == HELLO and Path("/etc/hostname").read_bytes().strip() not in got
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
        s.recv(HELLO)
        s.sendall(b"\x82\x7f" + (1 << 28).to_bytes(8, "big"))  # a websocket frame header announcing 256 MiB
        assert _read_until_closed(s) == b""  # closed after a short wait: nothing is allocated for it
    assert _wait(lambda: server.counters.clients_refused == 2)


def test_only_one_bridge_at_a_time(link, key):
    server, _ = link
    first = CanLinkBus(f"tcp://127.0.0.1:{server.port}", key=key)
    try:
        with pytest.raises(ConnectionError):
            CanLinkBus(f"tcp://127.0.0.1:{server.port}", key=key)
    finally:
        first.shutdown()
    assert _wait(lambda: server._client is None)
    CanLinkBus(f"tcp://127.0.0.1:{server.port}", key=key).shutdown()  # the place is free again


@pytest.mark.parametrize("attack", ["forged", "replayed"])
def test_a_forged_or_replayed_frame_closes_the_link_and_reaches_no_drive(link, key, attack):
    server, rig = link
    bridge = CanLinkBus(f"tcp://127.0.0.1:{server.port}", key=key)
    msg = CommandSigner().joint_command(2, 0.1)
    msg.timestamp = 1.0
    twin = bridge._out.copy()  # the bytes the bridge is about to send, made alongside
    record = _pack([msg], twin)
    bridge.send(msg)
    assert rig.recv(2.0) is not None
    assert len(record) == RECORD
    evil = record[:-1] + bytes([record[-1] ^ 1]) if attack == "forged" else record  # a replay: the same bytes again
    bridge.sock.setblocking(True)
    bridge.sock.sendall(evil)
    assert _wait(lambda: server.counters.frames_rejected == 1)
    assert rig.recv(0.3) is None
    bridge.shutdown()


def test_the_drives_clamp_whatever_arrives():
    bus_a = can.Bus(interface="virtual", channel="clamp", receive_own_messages=False)
    bus_b = can.Bus(interface="virtual", channel="clamp", receive_own_messages=False)
    drives = DriveSet(bus_b, 2, qdd_max=np.array([100.0, 100.0]), watchdog_s=1.0, qd_max=np.array([0.5, 0.6]))
    signer = CommandSigner()
    try:
        bus_a.send(signer.enable(1))
        bus_a.send(signer.joint_command(1, 1.45))  # 2.9 x qd_max, inside the DBC's range
        bus_a.send(signer.joint_command(2, -9.9))
        time.sleep(0.05)
        drives.poll(time.monotonic())
        rates = [drives.step(time.monotonic(), 0.01) for _ in range(20)][-1]
        assert np.allclose(rates, [0.5, -0.6])
    finally:
        bus_a.shutdown()
        bus_b.shutdown()


def test_a_bus_that_cannot_open_says_which(key, tmp_path):
    with pytest.raises(ConnectionError, match="cannot open CAN bus grapple:tcp://127.0.0.1:1"):
        open_bus(BusConfig("grapple", "tcp://127.0.0.1:1", tmp_path / "rig.key"))


def test_the_bridges_filters_keep_other_frames_off_the_link(link, key):
    server, rig = link
    bridge = CanLinkBus(f"tcp://127.0.0.1:{server.port}", key=key)
    try:
        bridge.set_filters([{"can_id": 0x180, "can_mask": 0x7F8}])  # the joint states only
        time.sleep(0.2)  # the filter records reach the server
        for _ in range(500):
            rig.send(can.Message(arbitration_id=0x321, data=b"flood", is_extended_id=False))
        rig.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))
        got = bridge.recv(2.0)
        assert got is not None and got.arbitration_id == 0x181  # the wanted frame, past 500 foreign ones
        assert _wait(lambda: server.counters.frames_filtered == 500 and server.counters.frames_out == 1)
        bridge.set_filters(None)  # everything again
        time.sleep(0.2)
        rig.send(can.Message(arbitration_id=0x321, data=b"flood", is_extended_id=False))
        assert bridge.recv(2.0).arbitration_id == 0x321
    finally:
        bridge.shutdown()


SERVER_UNDER_LIMIT = """
import json, os, resource, sys, threading, time
resource.setrlimit(resource.RLIMIT_NOFILE, (1024, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
from bus_adapters.can_link import CanLinkServer, load_or_create_key
server = CanLinkServer("drip_flood", 0, load_or_create_key(sys.argv[1]))
print(server.port, flush=True)
while True:
    counters = dict(vars(server.counters), pending=server.pending, threads=threading.active_count(),
                    fds=len(os.listdir("/proc/self/fd")))
    print(json.dumps(counters), flush=True)
    time.sleep(0.25)
"""


def test_a_drip_flood_of_1100_connections_under_1024_descriptors_lets_the_key_holder_in(key, tmp_path):
    """1100 connections that each drip a byte a second, against a server limited to 1024 descriptors:
    the handshakes are held by one thread, at most MAX_PENDING at once, each for HANDSHAKE_TIMEOUT_S
    in all, so the server neither runs out of descriptors nor spawns threads, and the bridge gets in
    during the flood."""
    import json
    import selectors
    import threading

    from bus_adapters.can_link import MAX_PENDING

    server = subprocess.Popen([sys.executable, "-c", SERVER_UNDER_LIMIT, str(tmp_path / "rig.key")], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    latest: dict = {}
    peak = {"threads": 0, "fds": 0}

    def watch():
        for line in server.stdout:
            latest.update(json.loads(line))
            peak["threads"] = max(peak["threads"], latest["threads"])
            peak["fds"] = max(peak["fds"], latest["fds"])

    flooding = threading.Event()
    flooding.set()
    try:
        port = int(server.stdout.readline())
        threading.Thread(target=watch, daemon=True).start()
        assert _wait(lambda: latest, 10)
        idle_threads = latest["threads"]
        drips: list[socket.socket] = []

        def flood():
            selector = selectors.DefaultSelector()
            while flooding.is_set():
                while len(drips) < 1100:  # the attacker keeps 1100 open, reconnecting those the server closed
                    s = socket.socket()
                    s.setblocking(False)
                    s.connect_ex(("127.0.0.1", port))
                    drips.append(s)
                for s in list(drips):
                    try:
                        s.send(b"x")
                    except OSError:
                        drips.remove(s)
                        s.close()
                time.sleep(1.0)
            selector.close()
            for s in drips:
                s.close()

        attacker = threading.Thread(target=flood, daemon=True)
        attacker.start()
        time.sleep(3.0)  # the flood has filled everything it can
        started = time.monotonic()
        bridge = None
        while bridge is None and time.monotonic() - started < 20:
            try:
                bridge = CanLinkBus(f"tcp://127.0.0.1:{port}", key=key, connect_timeout=2.0)
            except ConnectionError:
                time.sleep(0.1)
        waited = time.monotonic() - started
        assert bridge is not None, latest
        bridge.shutdown()
        print(f"bridge in after {waited:.2f} s of a 1100-connection drip flood; server peak {peak}; {latest}")
        assert waited < 5.0
        assert _wait(lambda: latest["clients_accepted"] == 1)
        # the flood goes on after; on a busy machine the attacker's 1100th connection comes later
        assert _wait(lambda: latest["handshakes_evicted"] + latest["clients_refused"] > 1000, 30), latest
        assert peak["threads"] <= idle_threads + 2  # the bridge's reader and writer, nothing per connection
        assert peak["fds"] < 1024 - 100 and latest["accept_errors"] == 0
        assert latest["pending"] <= MAX_PENDING
    finally:
        flooding.clear()
        server.kill()
        server.wait()


ACCEPT_UNDER_EMFILE = """
import json, os, resource, socket, sys, time
from bus_adapters.can_link import CanLinkBus, CanLinkServer, load_or_create_key
key = load_or_create_key(sys.argv[1])
logs = []
server = CanLinkServer("emfile", 0, key, log=logs.append)
soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
blocked = [socket.socket() for _ in range(3)]  # made now: connecting takes no new descriptor
limit = max(int(fd) for fd in os.listdir("/proc/self/fd")) + 1
fillers = []
while (fd := os.open("/dev/null", os.O_RDONLY)) < limit:  # every free number below the limit taken
    fillers.append(fd)
os.close(fd)
resource.setrlimit(resource.RLIMIT_NOFILE, (limit, hard))
for s in blocked:
    s.connect(("127.0.0.1", server.port))
deadline = time.monotonic() + 5
while server.counters.accept_errors < 1 and time.monotonic() < deadline:
    time.sleep(0.02)
errors = server.counters.accept_errors
resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
for fd in fillers:
    os.close(fd)
for s in blocked:
    s.close()
CanLinkBus(f"tcp://127.0.0.1:{server.port}", key=key).shutdown()
print(json.dumps({"accept_errors": errors, "clients_accepted": server.counters.clients_accepted,
                  "logged": any("accept failed" in line for line in logs)}))
server.close()
"""


def test_accept_failures_are_survived_and_the_key_holder_gets_in_after_them(key, tmp_path):
    """Out of descriptors at accept (EMFILE, here by a limit lowered below what is open, in a process of
    its own: no other thread may need a descriptor meanwhile): counted, logged and retried after a
    back-off, instead of ending the server's accept loop for good."""
    import json

    result = subprocess.run([sys.executable, "-c", ACCEPT_UNDER_EMFILE, str(tmp_path / "rig.key")], cwd=ROOT,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr[-2000:]
    counts = json.loads(result.stdout.strip().splitlines()[-1])
    assert counts["accept_errors"] >= 1
    assert counts["clients_accepted"] == 1 and counts["logged"]


def test_a_bridge_of_another_can_profile_is_refused_naming_both(key):
    from bus_adapters.can_protocol import ProfileMismatch

    server = CanLinkServer("profiles", 0, key, profile="secoc")
    try:
        with pytest.raises(ProfileMismatch, match="speaks CAN profile 'secoc', this bridge 'plain'"):
            CanLinkBus(f"tcp://127.0.0.1:{server.port}", key=key, profile="plain")
        CanLinkBus(f"tcp://127.0.0.1:{server.port}", key=key, profile="secoc").shutdown()
    finally:
        server.close()


def test_key_files_someone_else_could_have_written_are_refused(tmp_path):
    """As ssh does for its keys: a key owned by another user, a key in a folder others can write, and a
    symbolic link in the key's place are refused, naming the file and the fix."""

    if os.geteuid() != 0:
        pytest.skip("needs root to make a file owned by another user (chown)")
    folder = tmp_path / "keys"
    folder.mkdir(mode=0o700)
    path = folder / "rig.key"
    load_or_create_key(path, create=True)
    os.chown(path, 65534, 65534)  # nobody wrote it
    with pytest.raises(KeyFileError, match="belongs to .*65534.*not to you"):
        load_or_create_key(path)
    os.chown(path, 0, 0)
    folder.chmod(0o777)  # a world-writable folder: anyone could have swapped the key in
    with pytest.raises(KeyFileError, match="can be written by others .*chmod go-w"):
        load_or_create_key(path)
    folder.chmod(0o700)
    (folder / "link.key").symlink_to(path)
    with pytest.raises(KeyFileError, match="symbolic link"):
        load_or_create_key(folder / "link.key")
    with pytest.raises(KeyFileError, match="no rig key; provision it on the rig"):
        load_or_create_key(folder / "absent.key")  # the bridge's side never creates one
    assert not (folder / "absent.key").exists()


def test_the_rig_writes_a_tick_at_once_and_the_bridge_takes_it_as_one_burst_through_its_filters(link, key):
    """The emulator's own frames (CanLinkServer.send, its thread writing them) and the channel's (through
    the link's thread) reach the bridge in order; recv_burst hands over every whole frame there is,
    filtered as python-can's recv would; send_frames writes a cycle's commands in one write, in order."""
    server, rig = link
    assert not server.send(frames_of([can.Message(arbitration_id=0x181, data=b"early", is_extended_id=False)]))  # nobody listens
    bridge = CanLinkBus(f"tcp://127.0.0.1:{server.port}", key=key)
    try:
        bridge.set_filters([{"can_id": 0x180, "can_mask": 0x7F0}])
        assert _wait(lambda: server._filters is not None)
        tick = [can.Message(arbitration_id=0x181 + i % 3, data=bytes([i]) * 4, is_extended_id=False) for i in range(7)]
        foreign = can.Message(arbitration_id=0x321, data=b"flood", is_extended_id=False)
        assert server.send(frames_of([*tick[:4], foreign, *tick[4:]]))
        frames = []
        assert _wait(lambda: frames.extend(bridge.recv_burst(0.05)) or len(frames) >= 7)
        assert [(f.arbitration_id, f.data) for f in frames] == [(m.arbitration_id, bytes(m.data)) for m in tick]
        assert server.counters.frames_filtered == 1 and bridge.recv_burst(0.05) == []
        rig.send(can.Message(arbitration_id=0x185, data=b"chan", is_extended_id=False))  # through the link's thread
        assert _wait(lambda: frames.extend(bridge.recv_burst(0.05)) or len(frames) == 8)
        assert frames[-1].data == b"chan"
        commands = [CommandSigner().joint_command(j, 0.01 * j) for j in (1, 2, 3)]
        bridge.send_frames(frames_of(commands))
        got = [rig.recv(2.0) for _ in commands]
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in commands]
    finally:
        bridge.shutdown()
