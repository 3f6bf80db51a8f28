"""HIL loop timing: a rehearsal at 100 Hz and at 500 Hz per CAN profile (secoc, the default, and plain)
beside the bare loopback transports.

The rig emulator and the HIL bridge run as two processes (the default loopback transports); the EE
holds at the tracking point of the moving target for the whole rehearsal, once with authenticated
frames (secoc: a MAC made or checked per frame on both sides) and once with plain ones, so the cost
of the MACs shows side by side. In the same run, a bare ping-pong across two processes measures
each transport alone (Zenoh: a pose message; CAN over the authenticated CAN link: a command frame),
so the bridge's own share shows as a ratio. The ping-pong is warm (a round trip every 5 ms, no
authentication), so the same run also measures Zenoh as the rehearsal uses it: a camera sample put
once per control period on the rig's authenticated sessions, stamp to callback, with neither the
emulator's nor the bridge's work; the latency's ratio to that is a second row. A second table
splits the bridge's cycle into its stages (waiting for the joint states and the tick's samples,
taking them, the FMU's inputs and step, making and signing the frames, sending them, status and
records), and a third the rig emulator's tick (how late it began its sends, its CAN send, its Zenoh
puts): the rig's own share of the latency, before either transport. The bridge's share alone, pose
arrival to command, has its ratio to the Zenoh one-way too. Last, a loop with no work on each CPU at
once (as cyclictest measures a machine) shows the stalls any loop there gets, against the deadline
misses.

    python bench/hil_latency.py [--seconds 120] [--stress | --ros2 | --live | --tick-lead | --idle-states]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from bus_adapters import zenoh_topics as zt  # noqa: E402
from bus_adapters.can_link import KEY_ENV, CanLinkServer, load_or_create_key  # noqa: E402
from bus_adapters.can_protocol import CommandSigner  # noqa: E402
from bus_adapters.can_transport import BusConfig, open_bus  # noqa: E402

GOAL_P99_MS = 1.0
GOAL_JITTER_P99_MS = 0.3
PERIODS_S = (0.01, 0.002)  # 100 Hz, the rig's; 500 Hz, to show the headroom


def _ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


ECHO = """
import sys, time, can, zenoh
sys.path.insert(0, {root!r})
from bus_adapters import zenoh_topics as zt
session = zt.open_session(zt.loopback_config({echo_port}, ({main_port},)))
pong = session.declare_publisher("grapple_bench/pong", express=True)
session.declare_subscriber("grapple_bench/ping", lambda s: pong.put(s.payload.to_bytes()))
from bus_adapters.can_transport import BusConfig, open_bus
bus = open_bus(BusConfig("grapple", "tcp://127.0.0.1:{can_port}"))
deadline = time.monotonic() + {seconds}
while time.monotonic() < deadline:
    msg = bus.recv(0.5)
    if msg is not None:
        bus.send(can.Message(arbitration_id=msg.arbitration_id + 0x80, data=msg.data, is_extended_id=False))
bus.shutdown()
session.close()
"""


# the rig's camera topic, as the emulator publishes it: a sample per period on the rig's authenticated
# sessions (the rig's and the bridge's users, with their access control), each stamped with the instant
# it is put at, at SCHED_FIFO where granted, the publisher spinning to each instant as the emulator does
# (hil.tick_lead_s's default)
CADENCE = """
import os, struct, sys, time
sys.path.insert(0, {root!r})
from pathlib import Path
from bus_adapters import zenoh_topics as zt
from bus_adapters.can_link import load_or_create_key
from grapple.spec.realtime import RIG_PRIORITY, enter_realtime, wait_until
enter_realtime(RIG_PRIORITY)
auth = zt.rig_auth(load_or_create_key(), zt.RIG_USER, Path({folder!r}))
session = zt.open_session(zt.loopback_config({rig_port}, ({bridge_port},), auth=auth))
keys = zt.Keys(zt.DEFAULT_PREFIX)
pub = session.declare_publisher(keys.marker_pose, express=True)
payload = zt.encode_pose(time.time(), zt.CAMERA_FRAME, [0.1, 0.2, 0.3], [0, 0, 0, 1])
time.sleep(2.0)  # the bridge's session connects
instant = time.monotonic()
for _ in range({n}):
    instant += {period}
    wait_until(instant, {lead})
    pub.put(struct.pack("<d", time.time()) + payload)
    os.sched_yield()  # as the emulator: Zenoh's transmit thread at the loop's priority
time.sleep(0.5)
session.close()
"""


def zenoh_at_cadence(n: int = 1000, period_s: float = 0.01, cpus: tuple[int, ...] = ()) -> np.ndarray:
    """One-way latencies (s) of a camera sample put once per period, stamp to the subscriber's callback,
    on the rig's authenticated sessions across two processes (pinned and at --realtime like the
    rehearsal's): the transport as the rehearsal uses it, without the emulator or the bridge."""
    from bus_adapters.can_link import load_or_create_key
    from grapple.spec.realtime import BRIDGE_PRIORITY, normal_priority
    from grapple.spec.scenario import SCHEMA

    rig_port, bridge_port = _ports(2)
    pinned = len(cpus) >= 2
    with tempfile.TemporaryDirectory(prefix="grapple_bench_zenoh_") as folder:
        auth = zt.rig_auth(load_or_create_key(), zt.BRIDGE_USER, Path(folder))
        affinity = os.sched_getaffinity(0)
        if pinned:
            os.sched_setaffinity(0, {cpus[1]})
        with contextlib.suppress(PermissionError, OSError):  # as the bridge's loop, where granted (no mlockall here)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(BRIDGE_PRIORITY))
        session = zt.open_session(zt.loopback_config(bridge_port, (rig_port,), auth=auth))
        delays: list[float] = []
        sub = session.declare_subscriber(zt.Keys(zt.DEFAULT_PREFIX).marker_pose,
                                         lambda s: delays.append(time.time() - struct.unpack_from("<d", s.payload.to_bytes())[0]))
        child = subprocess.Popen([sys.executable, "-c", CADENCE.format(root=str(ROOT), folder=folder, rig_port=rig_port,
                                                                       bridge_port=bridge_port, n=n, period=period_s,
                                                                       lead=SCHEMA["hil"]["tick_lead_s"].default)],
                                 preexec_fn=(lambda: os.sched_setaffinity(0, {cpus[0]})) if pinned else None)
        try:
            child.wait(timeout=n * period_s + 30)
        finally:
            if child.poll() is None:
                os.kill(child.pid, signal.SIGKILL)
                child.wait()
            sub.undeclare()
            session.close()
            normal_priority()
            os.sched_setaffinity(0, affinity)
    return np.array(delays[10:])  # the first after the route's set-up left out


def bare_transports(n: int = 500, cpus: tuple[int, ...] = ()) -> dict[str, np.ndarray]:
    """One-way latencies (half the round trip) of each transport alone, across two processes (pinned
    like the rehearsal's when `cpus` has two entries: the echo on the first, this side on the second),
    with the CPUs held out of their idle states as the rehearsals hold them (where this process may)."""
    from grapple.spec.realtime import cpu_latency_held

    with contextlib.ExitStack() as stack:
        with contextlib.suppress(OSError):  # not allowed here: neither are the rehearsals'
            stack.enter_context(cpu_latency_held(0))
        return _ping_pong(n, cpus)


def _ping_pong(n: int, cpus: tuple[int, ...]) -> dict[str, np.ndarray]:
    main_port, echo_port, can_port = _ports(3)
    server = CanLinkServer("grapple_bench", can_port, load_or_create_key(create=True))
    local = open_bus(BusConfig("virtual", "grapple_bench"))
    session = zt.open_session(zt.loopback_config(main_port, (echo_port,)))
    pinned = len(cpus) >= 2
    child = subprocess.Popen([sys.executable, "-c", ECHO.format(root=str(ROOT), echo_port=echo_port, main_port=main_port,
                                                                can_port=can_port, seconds=60)],
                             preexec_fn=(lambda: os.sched_setaffinity(0, {cpus[0]})) if pinned else None)
    affinity = os.sched_getaffinity(0)
    if pinned:
        os.sched_setaffinity(0, {cpus[1]})
    arrived = threading.Event()
    session.declare_subscriber("grapple_bench/pong", lambda s: arrived.set())
    ping = session.declare_publisher("grapple_bench/ping", express=True)
    payload = zt.encode_pose(time.time(), zt.CAMERA_FRAME, [0.1, 0.2, 0.3], [0, 0, 0, 1])
    zenoh_rtt, can_rtt = [], []
    try:
        deadline = time.monotonic() + 20
        while not arrived.is_set() and time.monotonic() < deadline:  # wait for the echo to be there
            ping.put(payload)
            arrived.wait(0.2)
        signer = CommandSigner()
        while local.recv(0.0) is not None:
            pass
        reply = None
        while reply is None and time.monotonic() < deadline:
            local.send(signer.joint_command(1, 0.1))
            reply = local.recv(0.5)
        for _ in range(n):
            arrived.clear()
            t0 = time.perf_counter()
            ping.put(payload)
            if arrived.wait(1.0):
                zenoh_rtt.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            local.send(signer.joint_command(1, 0.1))
            if local.recv(1.0) is not None:
                can_rtt.append(time.perf_counter() - t0)
            time.sleep(0.005)
    finally:
        os.sched_setaffinity(0, affinity)
        os.kill(child.pid, signal.SIGTERM)
        child.wait()
        session.close()
        local.shutdown()
        server.close()
    return {"zenoh": np.array(zenoh_rtt) / 2, "can": np.array(can_rtt) / 2}


BARE_LOOP = """
import os, sys, time
sys.path.insert(0, {root!r})
from grapple.spec.realtime import BRIDGE_PRIORITY, enter_realtime, loop_begins, wait_until
enter_realtime(BRIDGE_PRIORITY)
loop_begins()
period, n = {period!r}, {ticks!r}
late = [0.0] * n
instant = time.monotonic() + period
for i in range(n):
    wait_until(instant, {lead!r})
    late[i] = time.monotonic() - instant
    instant += period
print(sorted(late)[int(0.99 * n)], max(late), sum(x > period for x in late), n)
"""


def bare_loops(period_s: float, seconds: float, cpus: tuple[int, ...]) -> list[tuple[float, float, int, int]]:
    """A loop with no work and no transport on each CPU at once (cyclictest's measurement): SCHED_FIFO
    at the bridge's priority, the CPUs held out of idle states, each tick awaited as the emulator
    awaits its instant (asleep, then spinning the last hil.tick_lead_s). Per CPU: the lateness's p99
    and largest (s), the ticks late by more than a period and the ticks; what the machine gives any loop."""
    script = BARE_LOOP.format(root=str(ROOT), period=period_s, ticks=int(seconds / period_s), lead=5e-4)
    children = [subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                                 preexec_fn=None if cpu is None else lambda cpu=cpu: os.sched_setaffinity(0, {cpu}))
                for cpu in cpus or (None,)]  # --no-pin: one loop, placed by the OS
    results = []
    for child in children:
        out, _ = child.communicate(timeout=seconds + 60)
        p99, worst, late, ticks = out.split()
        results.append((float(p99), float(worst), int(late), int(ticks)))
    return results


def bare_loop_table(seconds: float, cpus: tuple[int, ...]) -> Table:
    table = Table(title=f"a bare loop on each CPU at once ({seconds:.0f} s, SCHED_FIFO, no work, no transport): what the "
                  "machine gives any loop; the rehearsals' deadline misses against it")
    for col in ("period", *(f"CPU {cpu}: ticks late by over a period; lateness p99 / worst (ms)" for cpu in cpus or ("any",))):
        table.add_column(col, justify="right")
    for period in PERIODS_S:
        table.add_row(f"{period * 1e3:g} ms", *(f"{late} of {ticks}; {p99 * 1e3:.3f} / {worst * 1e3:.2f}"
                                                 for p99, worst, late, ticks in bare_loops(period, seconds, cpus)))
    return table


def rehearsal(seconds: float, cpus: tuple[int, ...] = (), profile: str = "secoc", realtime: bool = True,
              period_s: float = 0.01, ros2: str = "bridge", live_view: bool = False, tick_lead_s: float | None = None,
              allow_idle_states: bool = False) -> dict:
    """The exp4 rehearsal, holding at the tracking point, at a control period of `period_s`; `cpus`: pin
    the emulator to the first, the bridge to the second; `realtime`: both at --realtime (their default),
    else at --no-realtime; `ros2`: hil.ros2 (docs/ros2.md); `live_view`: the bridge with --live-view, and a
    viewer in this process subscribed to every channel (its message count in the summary's live_view);
    `tick_lead_s`: hil.tick_lead_s (None: the scenario's default); `allow_idle_states`: both processes
    with --allow-idle-states."""
    tmp = Path(tempfile.mkdtemp(prefix="grapple_hil_bench_"))
    can_port, emu_port, bridge_port = _ports(3)
    text = (ROOT / "hil_scenarios" / "paper_exp4_moving_target.toml").read_text()
    text = text.replace("duration_s = 90.0", f"duration_s = {seconds}")
    # holds at the tracking point the whole rehearsal (a settle time longer than the run is refused)
    text = text.replace('limiter = "table1"', f'limiter = "table1"\nparameters = {{ track_settle_time = {float(seconds)} }}')
    text += (f"\n[hil]\ncan_remote_port = {can_port}\nzenoh_emulator_port = {emu_port}\nzenoh_bridge_port = {bridge_port}\n"
             f'can_profile = "{profile}"\ncontrol_period_s = {period_s}\nros2 = "{ros2}"\n')
    if tick_lead_s is not None:
        text += f"tick_lead_s = {tick_lead_s}\n"
    scenario = tmp / "scenario.toml"
    scenario.write_text(text)
    cli = [sys.executable, "-m", "grapple.cli"]
    emulator_cpu, bridge_cpu = (["--cpu", str(cpus[0])], ["--cpu", str(cpus[1])]) if len(cpus) >= 2 else ([], [])
    scheduling = ["--realtime" if realtime else "--no-realtime"]
    scheduling += ["--allow-idle-states"] if allow_idle_states else []
    emulator_cpu, bridge_cpu = emulator_cpu + scheduling, bridge_cpu + scheduling
    emulator = subprocess.Popen(cli + ["rig-emulator", str(scenario), "--out", str(tmp / "emulator")] + emulator_cpu,
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    viewed: dict = {"messages": 0}
    if live_view:
        port = _ports(1)[0]
        bridge_cpu += ["--live-view", str(port)]
        viewer = threading.Thread(target=_view, args=(port, seconds + 60, viewed), daemon=True)
        viewer.start()
    try:
        bridge = subprocess.run(cli + ["hil", str(scenario), "--out", str(tmp / "bridge")] + bridge_cpu, cwd=ROOT,
                                timeout=seconds + 120, capture_output=True, text=True)
        emulator.wait(timeout=30)
    finally:
        if emulator.poll() is None:
            os.kill(emulator.pid, signal.SIGKILL)
    summary = tmp / "bridge" / "summary.json"
    if not summary.exists():  # the bridge gave up before its run (no rig within its start-up time, ...)
        said = [line for line in (bridge.stdout + bridge.stderr).splitlines() if line.strip()]
        raise RehearsalFailed(f"no run (bridge exit {bridge.returncode}: {said[-1].strip() if said else 'nothing said'})")
    result = json.loads(summary.read_text())
    if live_view:
        viewer.join(10)
        result["live_view"]["viewer_messages"] = viewed["messages"]
    return result


def _view(port: int, patience_s: float, viewed: dict) -> None:
    """A Foxglove viewer of the bridge's live view: connects once it listens, subscribes to every
    channel, counts the messages until the bridge closes it."""
    import asyncio

    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    from bus_adapters.can_link import default_key_path, load_or_create_key
    from grapple.records.live_view import token_of

    async def view() -> None:
        deadline = time.monotonic() + patience_s
        while time.monotonic() < deadline:
            try:
                url = f"ws://127.0.0.1:{port}/?token={token_of(load_or_create_key(default_key_path()))}"
                async with connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
                    json.loads(await ws.recv())
                    channels = json.loads(await ws.recv())["channels"]
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": c["id"], "channelId": c["id"]} for c in channels]}))
                    with contextlib.suppress(ConnectionClosed):
                        async for message in ws:
                            viewed["messages"] += isinstance(message, bytes)
                    return
            except OSError:  # not listening yet (or no rig key yet: the emulator makes it)
                await asyncio.sleep(0.05)

    asyncio.run(view())


class RehearsalFailed(RuntimeError):
    """The rehearsal never ran: the bridge left no summary."""


def stress_table(seconds: float, cpus: tuple[int, ...]) -> Table:
    """The secoc rehearsal with every core kept busy by processes at normal priority, without and with
    --realtime, side by side."""
    table = Table(title=f"secoc rehearsal of {seconds:.0f} s with two busy processes per core")
    for col in ("figure", "normal priority", "--realtime", "goal (--realtime)"):
        table.add_column(col, justify="right")
    runs: dict[bool, dict | str] = {}
    for realtime in (False, True):
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2 * len(os.sched_getaffinity(0)))]
        try:
            runs[realtime] = rehearsal(seconds, cpus, "secoc", realtime)
        except RehearsalFailed as exc:
            runs[realtime] = str(exc)  # said in every row of its column
        finally:
            for hog in hogs:
                os.kill(hog.pid, signal.SIGKILL)
                hog.wait()

    def cells(figure) -> list[str]:
        return [run if isinstance(run, str) else figure(run) for run in (runs[False], runs[True])]

    table.add_row("granted", *cells(lambda r: r["timing"]["realtime"]["policy"]), "SCHED_FIFO")
    table.add_row("deadline misses", *cells(lambda r: str(r["timing"]["deadline_misses"])), "0")
    table.add_row("safe stop", *cells(lambda r: str(r["stop_reason"] or "no")), "no")
    for name, key in (("pose-to-command latency p99 (ms)", "pose_to_command_latency_p99_ms"),
                      ("control-period jitter p99 (ms)", "period_jitter_p99_ms")):
        table.add_row(name, *cells(lambda r, key=key: f"{r['timing'][key]:.3f}"), "")
    return table


def ros2_table(seconds: float, cpus: tuple[int, ...], rounds: int = 2) -> Table:
    """The secoc rehearsal at 100 Hz with each hil.ros2 profile, the profiles alternated for `rounds`
    rounds: what the ROS 2 topics (the bridge's joint and planner topics from its record thread, and
    rmw_zenoh's attachments) cost the loop."""
    profiles = ("off", "bridge", "rmw_zenoh")
    runs: dict[str, list[dict]] = {p: [] for p in profiles}
    for _ in range(rounds):
        for ros2 in profiles:
            runs[ros2].append(rehearsal(seconds, cpus, "secoc", ros2=ros2))
    table = Table(title=f"secoc rehearsal at 100 Hz by hil.ros2, {seconds:.0f} s a run, {rounds} alternating rounds")
    table.add_column("figure", justify="right")
    for ros2 in profiles:
        table.add_column(ros2, justify="right")
    for name, key in (("pose-to-command latency p50 (ms)", "pose_to_command_latency_p50_ms"),
                      ("pose-to-command latency p99 (ms)", "pose_to_command_latency_p99_ms"),
                      ("control-period jitter p99 (ms)", "period_jitter_p99_ms"),
                      ("deadline misses", "deadline_misses"), ("record writes dropped", "record_writes_dropped")):
        table.add_row(name, *(", ".join(f"{r['timing'][key]:.3f}" if isinstance(r["timing"][key], float) else
                                        str(r["timing"][key]) for r in runs[p]) for p in profiles))
    table.add_row("safe stops", *(str(sum(bool(r["stop_reason"]) for r in runs[p])) for p in profiles))
    return table


def live_view_table(seconds: float, cpus: tuple[int, ...], rounds: int = 2) -> Table:
    """The secoc rehearsal at 100 Hz without and with the live view (a viewer subscribed to every
    channel), alternated for `rounds` rounds: the view's latency, and what it costs the loop."""
    runs: dict[bool, list[dict]] = {False: [], True: []}
    for _ in range(rounds):
        for live in (False, True):
            runs[live].append(rehearsal(seconds, cpus, "secoc", live_view=live))
    table = Table(title=f"secoc rehearsal at 100 Hz without and with --live-view, {seconds:.0f} s a run, {rounds} "
                  "alternating rounds")
    for col in ("figure", "without", "with the live view", "goal"):
        table.add_column(col, justify="right")

    def values(runs_of: list[dict], get) -> str:
        return ", ".join(str(get(r)) for r in runs_of)

    for name, key in (("pose-to-command latency p99 (ms)", "pose_to_command_latency_p99_ms"),
                      ("control-period jitter p99 (ms)", "period_jitter_p99_ms"),
                      ("deadline misses", "deadline_misses"), ("record writes dropped", "record_writes_dropped")):
        table.add_row(name, values(runs[False], lambda r, key=key: r["timing"][key]),
                      values(runs[True], lambda r, key=key: r["timing"][key]), "no higher")
    for name, key, goal in (("live view: cycle start to message sent, p50 (ms)", "latency_p50_ms", ""),
                            ("live view: cycle start to message sent, p99 (ms)", "latency_p99_ms", "< 5"),
                            ("live view: messages sent / received by the viewer / dropped", None, "0 dropped")):
        get = (lambda r, key=key: r["live_view"][key]) if key else (
            lambda r: f"{r['live_view']['messages_sent']} / {r['live_view']['viewer_messages']} / "
                      f"{r['live_view']['messages_dropped']}")
        table.add_row(name, "", values(runs[True], get), goal)
    return table


def tick_lead_table(seconds: float, cpus: tuple[int, ...], rounds: int = 3) -> Table:
    """The secoc rehearsal with hil.tick_lead_s = 0 (both processes sleep to the tick) and at its
    default (the emulator spins to its instant, the bridge warms the FMU with a shadow step and polls
    the bus), side by side."""
    from grapple.spec.scenario import SCHEMA

    lead = SCHEMA["hil"]["tick_lead_s"].default
    return side_by_side_table(seconds, cpus, f"hil.tick_lead_s = 0 and {lead * 1e3:g} ms",
                              {"tick_lead_s = 0": {"tick_lead_s": 0.0}, f"tick_lead_s = {lead:g}": {"tick_lead_s": lead}},
                              rounds)


def idle_states_table(seconds: float, cpus: tuple[int, ...], rounds: int = 3) -> Table:
    """The secoc rehearsal at --realtime with --allow-idle-states (the CPUs idle as usual) and without
    it (the default: both processes hold the CPUs out of their idle states), side by side."""
    return side_by_side_table(seconds, cpus, "the CPUs' idle states allowed and held off (--realtime's default)",
                              {"--allow-idle-states": {"allow_idle_states": True}, "held off": {}}, rounds)


def side_by_side_table(seconds: float, cpus: tuple[int, ...], what: str, variants: dict[str, dict], rounds: int) -> Table:
    """The secoc rehearsal at 100 Hz and 500 Hz in each of two `variants` (a label and the rehearsal's
    keyword arguments), alternated for `rounds` rounds; per round the ratio second / first."""
    (first, first_kw), (second, second_kw) = variants.items()
    runs: dict[tuple[float, str], list[dict]] = {}
    for period in PERIODS_S:
        for _ in range(rounds):
            for label, kwargs in ((first, first_kw), (second, second_kw)):
                runs.setdefault((period, label), []).append(rehearsal(seconds, cpus, "secoc", period_s=period, **kwargs))
    table = Table(title=f"secoc rehearsal with {what}, {seconds:.0f} s a run, {rounds} alternating rounds (each round's "
                  "value; the ratio per round)")
    for col in ("figure", "period", first, second, "ratio", "goal"):
        table.add_column(col, justify="right")
    figures = (("pose-to-command latency p50 (ms)", lambda r: r["timing"]["pose_to_command_latency_p50_ms"], ""),
               ("pose-to-command latency p99 (ms)", lambda r: r["timing"]["pose_to_command_latency_p99_ms"], "<= 1.0"),
               ("pose arrival to command p99 (ms)", lambda r: r["timing"]["pose_arrival_to_command_p99_ms"], ""),
               ("control-period jitter p99 (ms)", lambda r: r["timing"]["period_jitter_p99_ms"], "<= 0.3"),
               ("FMU step p50 (us)", lambda r: r["timing"]["stages_us"]["FMU step and outputs"]["p50"], ""),
               ("deadline misses", lambda r: r["timing"]["deadline_misses"], "0"))
    for period in PERIODS_S:
        for name, get, goal in figures:
            before, after = ([get(r) for r in runs[(period, label)]] for label in (first, second))
            ratios = [f"{b / a:.2f}" if a else "-" for a, b in zip(before, after, strict=True)]
            table.add_row(name, f"{1 / period:.0f} Hz", ", ".join(f"{v:g}" for v in before),
                          ", ".join(f"{v:g}" for v in after), ", ".join(ratios), goal)
        table.add_row("safe stops", f"{1 / period:.0f} Hz",
                      *(str(sum(bool(r["stop_reason"]) for r in runs[(period, label)])) for label in (first, second)), "", "0")
    return table


def stage_table(timing: dict) -> Table:
    """The bridge's cycle, stage by stage (summary.json timing.stages_us): where its time goes."""
    table = Table(title="the bridge's cycle at 100 Hz by stage, p50 / p99 (us); the waits are the rig's clock, not the "
                  "bridge's work")
    for col in ("stage", "secoc (default)", "plain"):
        table.add_column(col, justify="right")
    for stage in timing["secoc"]["stages_us"]:
        table.add_row(stage, *(f"{timing[p]['stages_us'][stage]['p50']:.1f} / {timing[p]['stages_us'][stage]['p99']:.1f}"
                               for p in ("secoc", "plain")))
    work = {p: sum(v["p50"] for k, v in timing[p]["stages_us"].items() if not k.startswith("wait")) for p in timing}
    table.add_row("the bridge's own work (sum of the p50s)", f"{work['secoc']:.1f}", f"{work['plain']:.1f}")
    return table


def emulator_table(runs: dict) -> Table:
    """The rig emulator's tick, stage by stage (summary.json emulator.tick_stages_us): the rig's own
    share of the latency, from the tick's instant to its samples on their way, then its work to its sleep."""
    table = Table(title="the rig emulator's tick by stage, p50 / p99 (us), from its instant: the rig's share of the "
                  "latency, then its work to the tick's sleep")
    columns = [key for key in runs if runs[key]["emulator"].get("tick_stages_us")]
    for col in ("stage", *(f"{profile} {1 / period:.0f} Hz" for profile, period in columns)):
        table.add_column(col, justify="right")
    if not columns:
        return table
    for stage in runs[columns[0]]["emulator"]["tick_stages_us"]:
        table.add_row(stage, *(f"{runs[key]['emulator']['tick_stages_us'][stage]['p50']:.1f} / "
                               f"{runs[key]['emulator']['tick_stages_us'][stage]['p99']:.1f}" for key in columns))
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=120.0)
    parser.add_argument("--stress", action="store_true", help="instead: the secoc rehearsal with two busy processes per "
                        "core, at normal priority and at --realtime")
    parser.add_argument("--ros2", action="store_true", help="instead: the secoc rehearsal at 100 Hz with each hil.ros2 "
                        "profile (off, bridge, rmw_zenoh), side by side")
    parser.add_argument("--live", action="store_true", help="instead: the secoc rehearsal at 100 Hz without and with "
                        "the bridge's live view and a viewer subscribed to every channel, side by side")
    parser.add_argument("--tick-lead", action="store_true", help="instead: the secoc rehearsal at 100 and 500 Hz with "
                        "hil.tick_lead_s = 0 and at its default, side by side")
    parser.add_argument("--idle-states", action="store_true", help="instead: the secoc rehearsal at 100 and 500 Hz "
                        "with --allow-idle-states and without it (the CPUs held out of their idle states), side by side")
    parser.add_argument("--no-pin", action="store_true", help="let the OS place the processes (default: the emulator "
                        "and the bridge each on its own CPU, as on a rig's control computer)")
    args = parser.parse_args(argv)
    console = Console(width=140)
    if not os.environ.get(KEY_ENV):  # a key of the bench's own, so a machine with none provisioned runs too
        folder = Path(tempfile.mkdtemp(prefix="grapple_bench_key_"))
        load_or_create_key(folder / "rig.key", create=True)
        os.environ[KEY_ENV] = str(folder / "rig.key")
    cpus = () if args.no_pin else tuple(sorted(os.sched_getaffinity(0)))[:2]
    placement = f"emulator on CPU {cpus[0]}, bridge on CPU {cpus[1]}" if len(cpus) == 2 else "not pinned"
    if args.stress:
        console.print(stress_table(args.seconds, cpus))
        return 0
    if args.ros2:
        console.print(ros2_table(args.seconds, cpus))
        return 0
    if args.live:
        console.print(live_view_table(args.seconds, cpus))
        return 0
    if args.tick_lead:
        console.print(tick_lead_table(args.seconds, cpus))
        return 0
    if args.idle_states:
        console.print(idle_states_table(args.seconds, cpus))
        return 0
    runs = {}  # (profile, period) -> summary.json
    for period in PERIODS_S:
        for profile in ("secoc", "plain"):
            console.print(f"rehearsal, CAN profile {profile}: {args.seconds:.0f} s at {1 / period:.0f} Hz (two processes, "
                          f"{placement}) ...")
            try:
                runs[(profile, period)] = rehearsal(args.seconds, cpus, profile, period_s=period)
            except RehearsalFailed as exc:  # e.g. no rig key here: said in a line, not a traceback
                console.print(f"[red]the {profile} rehearsal at {1 / period:.0f} Hz did not run:[/] {exc}")
                return 2
    console.print("bare transports: ping-pong across two processes, and a camera sample per period on the rig's sessions ...")
    bare = bare_transports(cpus=cpus)
    cadence = zenoh_at_cadence(cpus=cpus)
    cad_p50, cad_p99 = (float(np.percentile(cadence, q)) * 1e3 for q in (50, 99))
    zen_p50, zen_p99 = (float(np.percentile(bare["zenoh"], q)) * 1e3 for q in (50, 99))
    can_p50, can_p99 = (float(np.percentile(bare["can"], q)) * 1e3 for q in (50, 99))
    timing = {key: s["timing"] for key, s in runs.items()}
    lost = {key: sum(s["drives"].get(k, 0) for k in ("counter_gaps", "rejected_bad_crc", "rejected_bad_mac",
                                                     "rejected_no_session"))
            for key, s in runs.items()}
    columns = [(p, h) for h in PERIODS_S for p in ("secoc", "plain")]
    table = Table(title=f"HIL loop at --realtime (the default), {args.seconds:.0f} s per profile and period ({placement})")
    table.add_column("figure", justify="right")
    for profile, period in columns:
        table.add_column(f"{profile} {1 / period:.0f} Hz", justify="right")
    for col in ("bare transport", "secoc 100 Hz / bare", "goal"):
        table.add_column(col, justify="right")

    def row(name: str, key: str, bare_value: float | None = None, bare_name: str = "", goal: str = "") -> None:
        values = [timing[c][key] for c in columns]
        table.add_row(name, *(f"{v:.3f}" for v in values), "" if bare_value is None else f"{bare_value:.3f} ({bare_name})",
                      "" if bare_value is None else f"{values[0] / bare_value:.1f}", goal)

    row("pose-to-command latency, median (ms)", "pose_to_command_latency_p50_ms", zen_p50, "Zenoh one-way")
    row("pose-to-command latency, p99 (ms)", "pose_to_command_latency_p99_ms", zen_p99, "Zenoh one-way", f"<= {GOAL_P99_MS}")
    # the same transport as the rehearsal uses it (its cadence, its authenticated sessions), without either process's work
    secoc = timing[columns[0]]
    table.add_row("  the same against Zenoh at the rig's cadence (p50 / p99)", *("" for _ in columns),
                  f"{cad_p50:.3f} / {cad_p99:.3f} (camera sample every 10 ms, rig sessions)",
                  f"{secoc['pose_to_command_latency_p50_ms'] / cad_p50:.1f} / {secoc['pose_to_command_latency_p99_ms'] / cad_p99:.1f}",
                  "")
    # the two legs of the latency: the rig's sends and Zenoh in the rehearsal (no work of the bridge's), then the bridge's
    row("  of it, pose stamp to arrival: the rig's sends and Zenoh (p99, ms)", "pose_transport_p99_ms", zen_p99,
        "Zenoh one-way")
    row("  of it, pose arrival to command: the bridge (p99, ms)", "pose_arrival_to_command_p99_ms", zen_p99, "Zenoh one-way")
    row("control-period jitter, p99 (ms)", "period_jitter_p99_ms", goal=f"<= {GOAL_JITTER_P99_MS}")
    table.add_row("command frame, one-way (p50 / p99, ms)", *("" for _ in columns), f"{can_p50:.3f} / {can_p99:.3f} (CAN link)",
                  "", "")
    table.add_row("cycles", *(str(timing[c]["cycles"]) for c in columns), "", "", "")
    table.add_row("deadline misses (cycles over a period / gaps of two)",
                  *(f"{timing[c]['deadline_misses']} ({timing[c]['cycles_over_period']} / {timing[c]['gaps_over_two_periods']})"
                    for c in columns), "", "", "0")
    table.add_row("  cycles without their tick's samples (none within 3 ms: the last tick's taken)",
                  *(str(timing[c]["ticks_without_samples"]) for c in columns), "", "", "")
    table.add_row("  the rig emulator's late ticks (a tick or more)", *(str(runs[c]["emulator"]["overruns"]) for c in columns),
                  "", "", "")
    table.add_row("command frames lost or rejected", *(str(lost[c]) for c in columns), "", "", "0")
    table.add_row("frames sent / received by the bridge",
                  *(f"{runs[c]['can']['frames_sent']} / {runs[c]['can']['frames_received']}" for c in columns), "", "", "")
    table.add_row("safe stop", *(str(runs[c]["stop_reason"] or "no") for c in columns), "", "", "no")
    console.print(table)
    timing = {p: timing[(p, PERIODS_S[0])] for p in ("secoc", "plain")}
    console.print(stage_table(timing))
    console.print(emulator_table(runs))
    console.print(bare_loop_table(min(args.seconds, 60.0), cpus))
    ok = all(runs[c]["timing"]["pose_to_command_latency_p99_ms"] <= GOAL_P99_MS and runs[c]["timing"]["deadline_misses"] == 0
             and lost[c] == 0 for c in columns)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
