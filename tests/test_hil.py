"""HIL rehearsals across processes: the rig emulator and the HIL bridge as two processes on loopback
(CAN over python-can-remote, Zenoh peer sessions), the moving-target capture and every fault."""

from __future__ import annotations

import collections
import contextlib
import csv
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from grapple.cli.common import ensure_fmu
from grapple.records.run_record import PHASES
from grapple.spec.scenario import ScenarioError, load_scenario
from tests.busy_machine import busy_cpus

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "hil_scenarios" / "paper_exp4_moving_target.toml"
PROCESS_LIMIT_S = 120  # each process must end by itself well within this


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _scenario(tmp_path: Path, faults: str = "", source: Path = SCENARIO, hil: str = "") -> Path:
    can_port, emu_port, bridge_port = _free_ports(3)
    # drive_timeout_s: a Python emulator on a loaded 2-core machine can stall past the 0.25 s default, and
    # the fault under test must be what stops a run, not such a stall ("drive silent" before its window)
    defaults = {"can_remote_port": can_port, "zenoh_emulator_port": emu_port, "zenoh_bridge_port": bridge_port,
                "settle_s": 1.0, "drive_timeout_s": 0.6}
    table = "".join(f"{key} = {value}\n" for key, value in defaults.items() if f"{key} =" not in hil) + hil
    text = source.read_text() + "\n[hil]\n" + table + faults
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    return path


@dataclass
class Rehearsal:
    summary: dict  # the bridge's summary.json
    bridge_dir: Path
    emulator_dir: Path
    exit_codes: dict[str, int]
    logs: dict[str, str]


def rehearse(tmp_path: Path, faults: str = "", signal_after: tuple[str, signal.Signals, float] | None = None,
             source: Path = SCENARIO, pin: bool = False, hil: str = "", during=None, env: dict | None = None,
             options: list[str] = (), bridge_options: list[str] = ()) -> Rehearsal:
    """Run emulator and bridge as two processes; both must end by themselves.

    `signal_after` = (process, signal, seconds): send that process the signal once it has run that long
    (the emulator from its truth file, the bridge from the time series of its unpublished run folder). `pin`: each
    process on its own CPU (--cpu), when there are two. `env`, `options`: more environment and options for both;
    `bridge_options`: the bridge's own."""
    scenario = _scenario(tmp_path, faults, source, hil)
    # the planner FMU built first: a bridge building it on first use (the space robot's takes about 20 s)
    # would let the emulator's start-up time-out run out before the rehearsal starts. A scenario naming
    # a transport that only the processes' environment registers is left to the bridge to build for
    with contextlib.suppress(ScenarioError):
        rehearsed = load_scenario(scenario)
        ensure_fmu(rehearsed.robot, rehearsed.fmi_version)
    emu_dir, bridge_dir = tmp_path / "emulator", tmp_path / "bridge"
    env = dict(os.environ, PYTHONUNBUFFERED="1") | (env or {})
    cli = [sys.executable, "-m", "grapple.cli"]
    cpus = sorted(os.sched_getaffinity(0))
    emulator_cpu, bridge_cpu = (["--cpu", str(cpus[0])], ["--cpu", str(cpus[1])]) if pin and len(cpus) > 1 else ([], [])
    emulator = subprocess.Popen(cli + ["rig-emulator", str(scenario), "--out", str(emu_dir), *options] + emulator_cpu, cwd=ROOT,
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    bridge = subprocess.Popen(cli + ["hil", str(scenario), "--out", str(bridge_dir), *options, *bridge_options] + bridge_cpu,
                              cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        if signal_after is not None:
            which, sig, seconds = signal_after
            # the emulator's truth file, or the time series in the bridge's run folder being written
            proc, started = (emulator, f"{emu_dir.name}/emulator_truth.jsonl") if which == "emulator" else \
                (bridge, f".{bridge_dir.name}.partial-*/timeseries.csv")
            deadline = time.monotonic() + 60
            while not list(tmp_path.glob(started)) and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(seconds)
            os.kill(proc.pid, sig)
        if during is not None:  # once the bridge's loop runs: `during(scenario file, processes)`, in this process
            deadline = time.monotonic() + 60
            while not list(tmp_path.glob(f".{bridge_dir.name}.partial-*/timeseries.csv")) and time.monotonic() < deadline:
                time.sleep(0.1)
            during(scenario, {"emulator": emulator, "bridge": bridge})
        bridge_out, _ = bridge.communicate(timeout=PROCESS_LIMIT_S)
        emulator_out, _ = emulator.communicate(timeout=30)
    finally:
        for proc in (bridge, emulator):
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
    assert (bridge_dir / "summary.json").exists(), bridge_out + emulator_out
    return Rehearsal(json.loads((bridge_dir / "summary.json").read_text()), bridge_dir, emu_dir,
                     {"bridge": bridge.returncode, "emulator": emulator.returncode},
                     {"bridge": bridge_out, "emulator": emulator_out})


def _series(bridge_dir: Path) -> dict[str, np.ndarray]:
    with open(bridge_dir / "timeseries.csv") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


QDD_MAX = np.array([1.0, 1.0, 1.2])  # robots.toml, rig
PERIOD = 0.01


def _assert_safe_stop(summary: dict, bridge_dir: Path) -> None:
    assert summary["safe_stop"] and summary["final_phase"] == "SAFE_STOP", summary["phases"]
    assert not summary["contact_before_capture"] and not summary["captured"]
    s = _series(bridge_dir)
    cmd = np.stack([s[f"qd_cmd{i}"] for i in (1, 2, 3)], axis=1)
    assert np.all(np.abs(np.diff(cmd, axis=0)) <= QDD_MAX * PERIOD + 1e-9)  # decays within the limits
    assert np.all(cmd[-1] == 0)


def test_the_plain_profile_still_drives_a_rig_and_says_it_is_unauthenticated(tmp_path):
    # with both processes sleeping to each tick (hil.tick_lead_s = 0): no shadow FMU, no polling
    run = rehearse(tmp_path, hil='can_profile = "plain"\ntick_lead_s = 0.0\n')
    assert run.summary["captured"] and not run.summary["contact_before_capture"], run.summary
    assert run.summary["timing"]["stages_us"]["warm the FMU (shadow step)"]["p99"] == 0
    assert run.summary["drives"]["rejected_bad_crc"] == 0 and run.summary["drives"]["accepted"] > 4000
    assert "WARNING: CAN profile 'plain'" in run.logs["bridge"] and "WARNING: CAN profile 'plain'" in run.logs["emulator"]


def test_a_flood_of_foreign_ids_on_the_rig_bus_never_reaches_the_bridge(tmp_path):
    """20k frames/s of a foreign identifier on the emulator's bus for the whole capture: the bridge's
    filters travel to the link's server, which forwards none of it; the loop keeps its deadline."""
    flood = '\n[[faults]]\nkind = "can_flood"\nrate_hz = 20000\nstart_s = 0.0\nend_s = 1000.0\n'
    run = rehearse(tmp_path, flood, pin=True)
    summary = run.summary
    assert summary["captured"] and not summary["safe_stop"], summary["stop_reason"]
    truth = json.loads((run.emulator_dir / "emulator_truth.jsonl").read_text().splitlines()[-1])
    t = summary["timing"]
    flooded_s = truth["t"]
    assert truth["flood_frames"] > 15000 * flooded_s, truth  # near the rate asked for, all along
    assert truth["link_frames_filtered"] >= 0.99 * truth["flood_frames"]  # kept off the link
    assert summary["can"]["frames_rejected"] == 0 and summary["can"]["frames_received"] < 12 * t["cycles"]
    assert t["deadline_misses"] <= t["cycles"] // 100, t


PROBE_TRANSPORT = '''"""A pose source from outside Grapple, registered by an entry point: Zenoh's, with the snapshots
the bridge takes and the sensor samples the rig publishes counted into --probe-log."""
import json

from bus_adapters import zenoh_poses


def add_options(parser):
    parser.add_argument("--probe-log", help="where the probe writes its counts")


def configure(options, hil, role, log=print):
    return options.probe_log, zenoh_poses.configure(options, hil, role, log)


def _counted(obj, names, counts, path, stack):
    for name in names:
        def wrapped(*args, _inner=getattr(obj, name), _name=name):
            counts[_name] = counts.get(_name, 0) + 1
            return _inner(*args)
        setattr(obj, name, wrapped)
    def write():
        with open(path, "a") as f:
            f.write(json.dumps(counts) + "\\n")

    stack.callback(write)
    return obj


def open_bridge(settings, rig):
    path, config = settings
    return _counted(zenoh_poses.open_bridge(config, rig), ("snapshot",), {"side": "bridge"}, path, rig.stack)


def open_rig(settings, rig):
    path, config = settings
    return _counted(zenoh_poses.open_rig(config, rig), ("marker_pose", "imu"), {"side": "rig"}, path, rig.stack)
'''


def test_a_transport_from_outside_plugs_in_by_an_entry_point_and_a_scenario_key(tmp_path):
    """A third party's pose source: one module and an entry point in grapple.pose_sources, chosen by
    hil.pose_source; its own option appears on both commands, and a rehearsal captures through it
    with neither loop edited."""
    site = tmp_path / "site"
    (site / "probe_transport-1.0.dist-info").mkdir(parents=True)
    (site / "probe_transport-1.0.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: probe-transport\nVersion: 1.0\n")
    (site / "probe_transport-1.0.dist-info" / "entry_points.txt").write_text("[grapple.pose_sources]\nprobe = probe_poses\n")
    (site / "probe_poses.py").write_text(PROBE_TRANSPORT)
    env = {"PYTHONPATH": str(site)}
    code, said = _cli(["hil", "--help"], dict(os.environ, **env))
    assert code == 0 and "--probe-log" in said, said
    log = tmp_path / "probe.jsonl"
    run = rehearse(tmp_path, hil='pose_source = "probe"\n', env=env, options=["--probe-log", str(log)])
    assert run.summary["captured"] and not run.summary["contact_before_capture"], run.summary
    counts = {c["side"]: c for c in map(json.loads, log.read_text().splitlines())}
    assert counts["bridge"]["snapshot"] >= run.summary["timing"]["cycles"] > 1000
    assert counts["rig"]["imu"] > 1000 and counts["rig"]["marker_pose"] > 100


def test_a_realtime_rehearsal_keeps_its_deadlines_with_both_cores_busy(tmp_path):
    """Two busy processes per core, at normal priority: at --realtime (SCHED_FIFO, memory locked, each
    process on its own CPU) the rehearsal captures with no deadline missed and no safe stop, both
    processes saying what they were granted."""
    with busy_cpus(2):
        run = rehearse(tmp_path, pin=True, options=["--realtime"])
    summary = run.summary
    granted = summary["timing"]["realtime"]
    if granted["policy"] != "SCHED_FIFO":  # a machine that refuses it says so, and that is all this test can see
        assert "real-time partly refused" in run.logs["bridge"], run.logs["bridge"]
        pytest.skip(f"SCHED_FIFO refused here: {granted['refused']}")
    from grapple.spec.realtime import CPU_LATENCY_DEVICE

    if os.access(CPU_LATENCY_DEVICE, os.W_OK):  # both processes hold the CPUs out of their idle states
        assert granted == {"policy": "SCHED_FIFO", "priority": 80, "memory_locked": True, "cpus_held_awake": True,
                           "refused": [], "asked": True}
        assert "real-time: SCHED_FIFO priority 79, memory locked, CPUs held out of idle states" in run.logs["emulator"]
    else:  # refused, said, and the run goes on at SCHED_FIFO
        assert not granted["cpus_held_awake"] and granted["refused"][0].startswith(CPU_LATENCY_DEVICE), granted
        assert "real-time partly refused, running at SCHED_FIFO priority 79" in run.logs["emulator"]
    assert summary["captured"] and not summary["safe_stop"], summary["stop_reason"]
    assert summary["timing"]["deadline_misses"] == 0, summary["timing"]


def test_the_cpu_latency_hold_writes_zero_once_and_a_missing_device_is_an_oserror(tmp_path, monkeypatch):
    """--realtime's hold on the CPUs' idle states: 0 us written to the PM QoS device, the file kept
    open (the kernel drops the limit when it closes), a second ask a no-op; no device, an OSError
    (enter_realtime says it among what was refused)."""
    from grapple.spec import realtime

    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    monkeypatch.setattr(realtime, "CPU_LATENCY_DEVICE", str(device))
    monkeypatch.setattr(realtime, "_cpu_latency_hold", [])
    realtime.hold_cpu_latency(0)
    realtime.hold_cpu_latency(0)
    assert device.read_bytes() == (0).to_bytes(4, "little") and len(realtime._cpu_latency_hold) == 1
    os.close(realtime._cpu_latency_hold.pop())
    monkeypatch.setattr(realtime, "CPU_LATENCY_DEVICE", str(tmp_path / "absent"))
    with pytest.raises(FileNotFoundError):
        realtime.hold_cpu_latency(0)
    assert realtime._cpu_latency_hold == []
    refused = {"policy": "SCHED_FIFO", "priority": 80, "memory_locked": True, "cpus_held_awake": False,
               "refused": [f"{tmp_path / 'absent'} (No such file or directory: ...)"]}
    assert realtime.describe(refused).startswith("real-time partly refused, running at SCHED_FIFO priority 80: ")


def test_rehearsal_captures_the_moving_target_without_contact(tmp_path):
    run = rehearse(tmp_path, pin=True)  # pinned as bench/hil_latency.py runs it
    summary, emu_dir = run.summary, run.emulator_dir
    assert summary["captured"] and not summary["contact_before_capture"], summary
    assert summary["phases"][-3:] == ["ENTER", "CAPTURE", "HOLD"] and not summary["safe_stop"]
    assert summary["emulator_truth_final"]
    t = summary["timing"]
    assert t["cycles"] > 1000 and t["pose_samples"] > 100
    assert t["deadline_misses"] == t["cycles_over_period"] + t["gaps_over_two_periods"]
    assert t["ticks_without_samples"] <= t["cycles"] // 100, t  # the tick's gyro sample nearly always within 3 ms
    from grapple.hil.bridge import STAGES

    stages = t["stages_us"]  # the cycle's budget: every stage measured, each within the cycle
    assert tuple(stages) == STAGES and all(0 <= v["p50"] <= v["p99"] < 2e4 for v in stages.values()), stages  # 1.5 periods at most
    assert stages["FMU step and outputs"]["p50"] > 0 and stages["make and sign the frames"]["p50"] > 0
    # hil.tick_lead_s's shadow step, before the rig's ticks: in most cycles, late arrivals of the states or not
    assert stages["warm the FMU (shadow step)"]["p50"] > 0, stages
    from grapple.hil.rig_emulator import TICK_STAGES

    ticks = summary["emulator"]["tick_stages_us"]  # the rig's share: each send measured, within the tick
    assert tuple(ticks) == TICK_STAGES and all(0 <= v["p50"] <= v["p99"] < 1e4 for v in ticks.values()), ticks
    assert all(ticks[stage]["p50"] > 0 for stage in TICK_STAGES[1:]), ticks
    drives = summary["drives"]
    assert drives["rejected_bad_mac"] == drives["rejected_no_session"] == drives["counter_gaps"] == 0
    assert drives["accepted"] > 4000 and "plain" not in run.logs["bridge"]  # the authenticated profile, by default
    assert summary["can"]["frames_sent"] > 4000 and summary["can"]["frames_received"] > 4000
    truth = [json.loads(line) for line in (emu_dir / "emulator_truth.jsonl").read_text().splitlines()]
    assert truth[-1]["final"] and truth[-1]["captured"] and len(truth[-1]["interface_quat"]) == 4
    # written by the truth thread in the order made, a record per 0.1 s of the plant's clock, none dropped
    running = np.array([r["t"] for r in truth[:-1]])
    assert not truth[-1]["truth_records_dropped"] and np.allclose(np.diff(running), 0.1, atol=0.011), running
    assert summary["max_joint_accel_ratio_after_capture"] is not None  # the grasp's impulse, apart from the limiter's
    assert summary["max_joint_accel_ratio"] == max(summary["max_joint_accel_ratio_before_capture"],
                                                   summary["max_joint_accel_ratio_after_capture"])
    assert (run.bridge_dir / "path_xy.png").stat().st_size > 20_000  # with the entry line and capture zone
    # one clock (wall time since the drives were enabled): the emulator's capture, the HOLD in the
    # bridge's series and the rehearsal's length agree; the FMU's own time is its column
    series = _series(run.bridge_dir)
    hold_at = series["t"][np.argmax(series["phase"] == PHASES.index("HOLD"))]
    assert summary["time_to_capture_s"] <= summary["sim_time_s"] <= series["t"][-1] + 0.1, summary
    assert abs(hold_at - summary["time_to_capture_s"]) < 0.5, (hold_at, summary["time_to_capture_s"])
    assert np.all(np.diff(series["fmu_t"]) == pytest.approx(PERIOD))
    from grapple.records.summary import RunSummary

    assert tuple(summary) == RunSummary.keys() and summary["camera"] is None  # the co-simulation's keys, in order
    _assert_the_bus_traffic_is_recorded_and_exports(run.bridge_dir, summary)
    _assert_the_step_topics_decode_to_the_time_series(run.bridge_dir)


def _assert_the_step_topics_decode_to_the_time_series(bridge_dir: Path) -> None:
    """The bridge's run.mcap and timeseries.csv come from one writer: every joint state, command and
    status message decodes to its cycle's row."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    series, n = _series(bridge_dir), len(QDD_MAX)
    topics = collections.defaultdict(list)
    with open(bridge_dir / "run.mcap", "rb") as f:
        for _, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/joint_states", "/joint_commands", "/planner/status"]):
            topics[channel.topic].append((message.log_time, decoded))
    assert len(topics["/joint_states"]) == len(topics["/joint_commands"]) == len(topics["/planner/status"]) == len(series["t"])
    for k, ((stamp, joints), (_, command), (_, status)) in enumerate(zip(*topics.values(), strict=True)):
        assert stamp == round(series["fmu_t"][k] * 1e9)  # the FMU's steps, on its own time
        # bit for bit: the CSV holds each float's shortest exact repr
        assert list(joints.position) == [series[f"q{i + 1}"][k] for i in range(n)]
        assert list(joints.velocity) == [series[f"qd{i + 1}"][k] for i in range(n)]
        assert list(command.velocity) == [series[f"qd_cmd{i + 1}"][k] for i in range(n)]
        assert (status.phase, status.fault, status.close_gripper, status.offset) == (
            series["phase"][k], series["fault"][k], bool(series["close_gripper"][k]), series["offset_fmu_m"][k])
    assert max(s.attempt for _, s in topics["/planner/status"]) >= 1  # the FMU's own count, no longer left at zero
    with open(bridge_dir / "run.mcap", "rb") as f:  # lz4 chunks: zstd's compression held the loop (grapple/records/mcap_record.py)
        assert {c.compression for c in make_reader(f).get_summary().chunk_indexes} == {"lz4"}


def _assert_the_bus_traffic_is_recorded_and_exports(bridge_dir: Path, summary: dict) -> None:
    """run.mcap holds every CAN frame the bridge sent and received (its counters) and the Zenoh samples
    it received; export-can writes them as ASC and BLF logs that python-can reads back."""
    import can
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from grapple.cli.main import main as cli_main

    record = bridge_dir / "run.mcap"
    sent = received = 0
    keys = collections.Counter()
    with open(record, "rb") as f:
        for _, channel, _, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/can/frames", "/zenoh/samples"]):
            if channel.topic == "/can/frames":
                sent += decoded.transmitted
                received += not decoded.transmitted
            else:
                keys[decoded.key.rsplit("/", 1)[-1]] += 1
    assert sent == summary["can"]["frames_sent"] and received == summary["can"]["frames_received"]
    assert keys["marker_pose"] >= summary["zenoh"]["poses"] > 100 and keys["imu"] >= summary["zenoh"]["imu"]
    for fmt, reader in (("asc", can.ASCReader), ("blf", can.BLFReader)):
        log = bridge_dir / f"can.{fmt}"
        assert cli_main(["export-can", str(record), "--format", fmt, "--out", str(log)]) == 0
        frames = list(reader(str(log)))
        assert len(frames) == sent + received and sum(not m.is_rx for m in frames) == sent
    assert cli_main(["export-can", str(bridge_dir / "summary.json")]) == 2  # not a record


@pytest.mark.parametrize("command", ["rig-emulator", "hil"])
@pytest.mark.parametrize("option,problem", [(["--cpu", "100000"], "--cpu 100000"),
                                            (["--zenoh-config", "absent.json5"], "no Zenoh config file")])
def test_bad_process_options_are_refused_before_anything_opens(command, option, problem):
    result = subprocess.run([sys.executable, "-m", "grapple.cli", command, str(SCENARIO)] + option, cwd=ROOT,
                            capture_output=True, text=True, timeout=60)
    said = result.stdout + result.stderr
    assert result.returncode == 2 and problem in said and "Traceback" not in said, said


def test_bridge_without_a_rig_says_so_and_writes_nothing(tmp_path):
    scenario = _scenario(tmp_path, hil="startup_timeout_s = 2.0\n")
    out = tmp_path / "bridge"
    start = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "grapple.cli", "hil", str(scenario), "--out", str(out)], cwd=ROOT,
                            capture_output=True, text=True, timeout=60)
    said = result.stdout + result.stderr
    assert result.returncode == 3 and "cannot open CAN bus" in said and "Traceback" not in said, said
    assert time.monotonic() - start < 30  # gives up after the startup timeout and exits (nothing left running)
    assert not out.exists()


def test_emulator_without_a_bridge_gives_up_with_exit_3_and_writes_nothing(tmp_path):
    """Nothing written, and the last rehearsal's truth file in the same folder kept as it was."""
    scenario = _scenario(tmp_path, hil="startup_timeout_s = 2.0\n")
    for out, last in ((tmp_path / "emulator", None), (tmp_path / "earlier", '{"t": 1.0, "final": true}\n')):
        if last is not None:
            out.mkdir()
            (out / "emulator_truth.jsonl").write_text(last)
        result = subprocess.run([sys.executable, "-m", "grapple.cli", "rig-emulator", str(scenario), "--out", str(out)],
                                cwd=ROOT, capture_output=True, text=True, timeout=60)
        said = result.stdout + result.stderr
        assert result.returncode == 3 and "no bridge enabled the drives within 2 s" in said and "Traceback" not in said, said
        assert (out / "emulator_truth.jsonl").read_text() == last if last else not out.exists()


def test_a_rig_whose_poses_never_arrive_is_never_driven(tmp_path):
    """The joint states come but the pose publishers are on a network the bridge cannot reach: the
    bridge never enables the drives (the FMU's clock, and its stale-camera stops, would start with
    them), says so, and exits 3; the emulator gives up waiting for a bridge."""
    scenario = _scenario(tmp_path, hil="startup_timeout_s = 2.0\n")
    elsewhere = tmp_path / "elsewhere.json5"
    elsewhere.write_text(f'{{mode: "peer", listen: {{endpoints: ["tcp/127.0.0.1:{_free_ports(1)[0]}"]}}, '
                         '"scouting": {multicast: {enabled: false}, gossip: {enabled: false}}}')
    emulator = subprocess.Popen([sys.executable, "-m", "grapple.cli", "rig-emulator", str(scenario), "--out",
                                 str(tmp_path / "emulator"), "--zenoh-config", str(elsewhere)], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        code, said = _cli(["hil", str(scenario), "--out", str(tmp_path / "bridge")])
        emulator_said, _ = emulator.communicate(timeout=30)
    finally:
        if emulator.poll() is None:
            os.kill(emulator.pid, signal.SIGKILL)
            emulator.wait()
    assert code == 3 and "no gyro sample from the rig within 2 s" in said and "Traceback" not in said, said
    assert "no bridge enabled the drives" in emulator_said and "drives enabled" not in emulator_said, emulator_said
    assert not (tmp_path / "bridge").exists()


def test_emulator_on_a_taken_port_says_which_and_writes_nothing(tmp_path):
    scenario = _scenario(tmp_path)
    port = int(next(line for line in scenario.read_text().splitlines() if line.startswith("can_remote_port")).split("=")[1])
    out = tmp_path / "emulator"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", port))
        taken.listen()
        result = subprocess.run([sys.executable, "-m", "grapple.cli", "rig-emulator", str(scenario), "--out", str(out)],
                                cwd=ROOT, capture_output=True, text=True, timeout=60)
    said = result.stdout + result.stderr
    assert result.returncode == 3 and f"127.0.0.1:{port}" in said and "Traceback" not in said, said
    assert not out.exists()


def test_rehearsal_of_the_space_robot_captures_the_tumbling_target(tmp_path):
    """The emulator serves any plant: the 6-DOF free-floating robot over the same six joint nodes."""
    summary = rehearse(tmp_path, source=ROOT / "hil_scenarios" / "space_tumbling_target.toml").summary
    assert summary["captured"] and not summary["contact_before_capture"] and not summary["safe_stop"], summary
    assert summary["drives"]["accepted"] > 6 * 1000


FAULTS = {
    # a finite window, so every lost frame is followed by good ones that reveal it as a counter gap
    "can_loss": 'kind = "can_loss"\nstart_s = 3.0\nend_s = 3.5\nprobability = 0.2\n',
    "can_corrupt": 'kind = "can_corrupt"\nstart_s = 3.0\nend_s = 1000.0\nprobability = 0.3\n',
    "can_delay": 'kind = "can_delay"\nstart_s = 3.0\nend_s = 1000.0\ndelay_s = 0.06\n',
    "drive_silent": 'kind = "drive_silent"\nstart_s = 3.0\nend_s = 1000.0\njoint = 2\n',
    "pose_dropout": 'kind = "pose_dropout"\nstart_s = 3.0\nend_s = 1000.0\n',
    "pose_stale": 'kind = "pose_stale"\nstart_s = 3.0\nend_s = 1000.0\n',
    "emulator_crash": 'kind = "emulator_crash"\nstart_s = 3.0\nend_s = 1000.0\n',
}


@pytest.mark.parametrize("kind", sorted(FAULTS))
def test_each_fault_ends_in_a_safe_stop_and_is_counted(tmp_path, kind):
    source = SCENARIO
    if kind.startswith("pose_"):  # the FMU's vision timeout (2 s by default) shortened: its stop must come
        source = tmp_path / "short_vision_timeout.toml"  # first, before any slip of a loaded machine's loop
        source.write_text(SCENARIO.read_text().replace('limiter = "table1"',
                                                       'limiter = "table1"\nparameters = { vision_timeout = 0.5 }'))
    run = rehearse(tmp_path, "\n[[faults]]\n" + FAULTS[kind], source=source)
    summary, bridge_dir, emu_dir = run.summary, run.bridge_dir, run.emulator_dir
    _assert_safe_stop(summary, bridge_dir)
    can, drives, zen, emu = summary["can"], summary["drives"], summary["zenoh"], summary["emulator"]
    if kind == "can_loss":
        # every lost frame is seen as a gap (unless 7 in a row, 0.2**7 per frame: a stale counter instead)
        assert can["injected_lost"] > 0 and drives["counter_gaps"] == can["injected_lost"]
        assert "missed" in summary["stop_reason"]
    elif kind == "can_corrupt":
        assert can["injected_corrupted"] > 0 and drives["rejected_bad_mac"] == can["injected_corrupted"]
    elif kind == "can_delay":
        assert can["injected_delayed"] > 0 and "behind" in summary["stop_reason"]
        # late but in order (the heartbeats and CommandSyncs queue behind the delayed frames): none refused
        assert can["queued_behind_delayed"] > 0 and drives["counter_gaps"] == 0
        assert not any(n for name, n in drives.items() if name.startswith("rejected_")), drives
    elif kind == "drive_silent":
        assert "joint 2 drive silent" in summary["stop_reason"]
    elif kind == "pose_dropout":
        assert summary["fault"] == 2 and emu["poses_dropped"] > 0  # the FMU's own stale-vision stop
        _assert_replay_reproduces_the_stop(bridge_dir / "run.mcap", fault=2)
    elif kind == "pose_stale":
        assert summary["fault"] == 2 and zen["stale_rejected"] > 0
        assert emu["poses_stale"] - zen["stale_rejected"] <= 1
    elif kind == "emulator_crash":
        assert summary["emulator_lost"] and summary["fault"] == 5
        lines = (emu_dir / "emulator_truth.jsonl").read_text().splitlines()
        assert len(lines) >= 25 and all(json.loads(line) for line in lines)  # what was written survived


def _assert_replay_reproduces_the_stop(record: Path, fault: int) -> None:
    """The bridge's run.mcap replayed offline on a fresh FMU: every output identical, ending in the
    same safe stop; its joint and status topics decode."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from grapple.cli.main import main as cli_main
    from grapple.records.replay import locate_fmu, read_record, replay

    recorded = read_record(record)
    fmu, same = locate_fmu(recorded, None, [])
    steps, divergence = replay(recorded, fmu)
    assert same and divergence is None and steps == len(recorded.input_rows) > 100
    names = [n for n, _ in recorded.outputs]
    start = sum(size for n, size in recorded.outputs[: names.index("fault")])
    assert recorded.output_rows[-1, start] == fault
    assert cli_main(["replay", str(record)]) == 0
    with open(record, "rb") as f:
        topics = {channel.topic for _, channel, _, _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()}
    assert topics == {"/joint_states", "/joint_commands", "/planner/status", "/fmu/steps", "/can/frames", "/zenoh/samples"}


def test_bridge_survives_the_emulator_being_killed(tmp_path):
    run = rehearse(tmp_path, signal_after=("emulator", signal.SIGKILL, 4.0))
    summary, bridge_dir = run.summary, run.bridge_dir
    _assert_safe_stop(summary, bridge_dir)
    assert summary["emulator_lost"] and ("transport failed" in summary["stop_reason"] or "silent" in summary["stop_reason"]), \
        summary["stop_reason"]
    assert len(_series(bridge_dir)["t"]) > 100  # the time series written before the kill is all there


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_operator_stop_on_the_bridge_brakes_to_a_safe_stop_and_keeps_the_records(tmp_path, sig):
    run = rehearse(tmp_path, signal_after=("bridge", sig, 3.0))
    _assert_safe_stop(run.summary, run.bridge_dir)
    assert run.summary["stop_reason"] == f"operator stop ({sig.name})" and not run.summary["emulator_lost"]
    assert run.exit_codes == {"bridge": 130, "emulator": 0}  # as `grapple run` interrupted: the records are kept
    assert len(_series(run.bridge_dir)["t"]) > 200


def test_the_emulator_stops_cleanly_on_sigterm_and_the_bridge_stops_safely(tmp_path):
    run = rehearse(tmp_path, signal_after=("emulator", signal.SIGTERM, 3.0))
    assert run.exit_codes["emulator"] == 0
    truth = [json.loads(line) for line in (run.emulator_dir / "emulator_truth.jsonl").read_text().splitlines()]
    assert truth[-1]["final"] and truth[-1]["stopped_by_signal"] and not truth[-1]["captured"]
    _assert_safe_stop(run.summary, run.bridge_dir)
    assert run.summary["emulator_lost"]


def test_the_bridge_brakes_on_its_own_within_the_limits_after_an_fmu_failure():
    from grapple.hil.bridge import SAFE_STOP as STOPPED
    from grapple.hil.bridge import braking_outputs

    qdd_max = np.array([1.0, 1.0, 1.2])
    y = {"qd_cmd": np.array([0.5, -0.3, 0.05]), "fault": np.array([0.0]), "close_gripper": np.array([1.0])}
    previous, steps = y["qd_cmd"], 0
    while np.any(y["qd_cmd"]):
        y = braking_outputs(y, PERIOD, qdd_max)
        assert np.all(np.abs(y["qd_cmd"] - previous) <= qdd_max * PERIOD + 1e-12)
        assert np.all(np.abs(y["qd_cmd"]) <= np.abs(previous))  # only ever toward rest
        assert y["phase"][0] == STOPPED and y["close_gripper"][0] == 1.0
        previous, steps = y["qd_cmd"], steps + 1
    assert steps == int(np.ceil(0.5 / (1.0 * PERIOD)))


def test_a_full_disk_on_the_bridge_brakes_first_and_leaves_nothing(tmp_path, tiny_disk):
    """The bridge's records go to a disk that fills within seconds: the joints are braked to
    rest through the FMU's safe stop, the bridge says why and exits 4, and no half run folder stays."""
    scenario = _scenario(tmp_path)
    (tiny_disk / "filler").write_bytes(b"\0" * 220 * 1024)  # about 2 s of the time series left
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cli = [sys.executable, "-m", "grapple.cli"]
    emulator = subprocess.Popen(cli + ["rig-emulator", str(scenario), "--out", str(tmp_path / "emulator")], cwd=ROOT,
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    bridge = subprocess.Popen(cli + ["hil", str(scenario), "--out", str(tiny_disk / "bridge")], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        said, _ = bridge.communicate(timeout=PROCESS_LIMIT_S)
        emulator.communicate(timeout=30)
    finally:
        for proc in (bridge, emulator):
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
    assert bridge.returncode == 4, said
    assert "records cannot be written (No space left on device): braking to a safe stop" in said
    assert sorted(p.name for p in tiny_disk.iterdir() if not p.name.endswith(".lock")) == ["filler"]
    truth = [json.loads(line) for line in (tmp_path / "emulator" / "emulator_truth.jsonl").read_text().splitlines()]
    assert not truth[-1]["captured"] and truth[-1]["contact_steps"] == 0


def test_a_bridge_killed_mid_run_leaves_a_record_that_readers_recover(tmp_path):
    """run.mcap is written while the rehearsal runs (blocks of 10 cycles): a bridge killed at 5 s has
    left the chunks completed by then, which a streaming reader recovers."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    scenario = _scenario(tmp_path)
    cli = [sys.executable, "-m", "grapple.cli"]
    emulator = subprocess.Popen(cli + ["rig-emulator", str(scenario), "--out", str(tmp_path / "emulator")], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    bridge = subprocess.Popen(cli + ["hil", str(scenario), "--out", str(tmp_path / "bridge")], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not list(tmp_path.glob(".bridge.partial-*/timeseries.csv")) and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(5.0)
        os.kill(bridge.pid, signal.SIGKILL)
        bridge.wait()
    finally:
        for proc in (bridge, emulator):
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGTERM)
                proc.wait(timeout=30)
    (record,) = tmp_path.glob(".bridge.partial-*/run.mcap")
    topics, counts = {}, collections.Counter()
    with open(record, "rb") as f:
        with contextlib.suppress(Exception):  # the file ends inside a chunk: read up to there
            for item in StreamReader(f).records:
                if isinstance(item, Channel):
                    topics[item.id] = item.topic
                elif isinstance(item, Message):
                    counts[topics[item.channel_id]] += 1
    # 2 s or more of the run, in blocks of 10 steps a /fmu/steps message (the last chunk may end inside a block)
    assert counts["/fmu/steps"] >= 20
    assert abs(counts["/joint_states"] - 10 * counts["/fmu/steps"]) <= 10
    assert counts["/can/frames"] > counts["/joint_states"]  # the bus traffic went in block by block too


def _cli(args: list[str], env: dict | None = None, timeout: float = 60) -> tuple[int, str]:
    result = subprocess.run([sys.executable, "-m", "grapple.cli", *args], cwd=ROOT, capture_output=True, text=True,
                            timeout=timeout, env=env)
    return result.returncode, result.stdout + result.stderr


def _one_line(said: str) -> bool:
    """A start failure said in one line (the CLI's warnings and the bridge's first notes aside)."""
    return "Traceback" not in said and sum("HIL bridge:" in line or "rig emulator:" in line or "rig key:" in line
                                           for line in said.splitlines() if "waiting up to" not in line) <= 1


def _serve_one_handshake(key: bytes, profile: bytes = b"secoc") -> tuple[socket.socket, threading.Thread]:
    """A 'rig' that completes the CAN link's handshake and closes at once."""
    import hmac as _hmac

    from bus_adapters.can_link import ANSWER, MAGIC, NONCE, PROFILE, _proof

    listener = socket.create_server(("127.0.0.1", 0))

    def serve():
        conn, _ = listener.accept()
        nonce = os.urandom(NONCE)
        conn.sendall(MAGIC + nonce + profile.ljust(PROFILE, b"\0"))
        answer = b""
        while len(answer) < ANSWER:
            answer += conn.recv(ANSWER - len(answer))
        client_nonce = answer[:NONCE]
        assert _hmac.compare_digest(answer[NONCE + PROFILE:], _proof(key, b"client", nonce, client_nonce,
                                                                     answer[NONCE:NONCE + PROFILE], profile.ljust(PROFILE, b"\0")))
        conn.sendall(_proof(key, b"server", client_nonce, nonce, profile.ljust(PROFILE, b"\0")))
        conn.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return listener, thread


def test_every_start_failure_is_one_line_and_a_documented_exit_code(tmp_path, rig_key):
    """No key, a key open to others, the same through --zenoh-config, another CAN profile, and a rig
    that closes the link right after the handshake: one line each, exit 2 (mend the set-up) or 3 (the
    rig), never a traceback; the bridge never creates the rig's key."""
    from bus_adapters.can_link import load_or_create_key

    scenario = _scenario(tmp_path, hil="startup_timeout_s = 3.0\n")
    absent = tmp_path / "keys" / "rig.key"
    code, said = _cli(["hil", str(scenario), "--can-key", str(absent), "--out", str(tmp_path / "b1")])
    assert code == 2 and "no rig key; provision it on the rig" in said and _one_line(said), said
    assert not absent.exists()
    loose = tmp_path / "loose" / "rig.key"
    load_or_create_key(loose, create=True)
    loose.chmod(0o644)
    code, said = _cli(["hil", str(scenario), "--can-key", str(loose), "--out", str(tmp_path / "b2")])
    assert code == 2 and "open to others (mode 644)" in said and _one_line(said), said
    zenoh_config = tmp_path / "zenoh.json5"
    zenoh_config.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:0"]}, scouting: {multicast: {enabled: false}}}')
    env = dict(os.environ, GRAPPLE_RIG_KEY=str(absent))
    code, said = _cli(["hil", str(scenario), "--zenoh-config", str(zenoh_config), "--out", str(tmp_path / "b3")], env)
    assert code == 2 and "no rig key" in said and _one_line(said), said
    key = load_or_create_key(rig_key)
    for profile, expected_code, problem in ((b"plain", 2, "speaks CAN profile 'plain', this bridge 'secoc'"),
                                            (b"secoc", 3, "CAN bus failed at the start")):
        listener, server = _serve_one_handshake(key, profile)
        port = listener.getsockname()[1]
        code, said = _cli(["hil", str(scenario), "--can-channel", f"tcp://127.0.0.1:{port}", "--can-interface", "grapple",
                           "--out", str(tmp_path / "b4")])
        server.join(5)
        listener.close()
        assert code == expected_code and problem in said and _one_line(said), said
    assert not any((tmp_path / f"b{k}").exists() for k in range(1, 5))


def test_symlinks_planted_for_the_lock_and_the_truth_file_are_refused(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    scenario = _scenario(tmp_path, hil="startup_timeout_s = 2.0\n")
    (tmp_path / ".bridge.lock").symlink_to(victim)
    code, said = _cli(["hil", str(scenario), "--out", str(tmp_path / "bridge")])
    assert code == 4 and "symbolic link" in said and ".bridge.lock" in said and "Traceback" not in said, said
    emulator = tmp_path / "emulator"
    emulator.mkdir()
    (emulator / "emulator_truth.jsonl").symlink_to(victim)
    code, said = _cli(["rig-emulator", str(scenario), "--out", str(emulator)])
    assert code == 4 and "symbolic link" in said and "emulator_truth.jsonl" in said and "Traceback" not in said, said
    assert victim.read_text() == "precious\n"


def test_a_rig_stalled_for_90_ms_at_a_time_echoes_the_commands_sent_meanwhile_and_captures(tmp_path):
    """The emulator's process stopped for 90 ms, 12 times at any phase of its tick, as a host that takes
    its CPU away does (once in CI): the bridge keeps its period without the rig's states, and when the
    rig runs again its drives take the commands sent meanwhile before their states go out, states made
    before the stall made again. Before, such a state echoed a command 6 frames old, and the bridge's lag
    check stopped the run ("joint 1 drive is 6 command frames behind")."""
    def stall(scenario: Path, processes: dict) -> None:
        rng = random.Random(7)
        time.sleep(1.0)
        for _ in range(12):
            time.sleep(0.3 + 0.2 * rng.random())
            os.kill(processes["emulator"].pid, signal.SIGSTOP)
            try:
                time.sleep(0.09)
            finally:
                os.kill(processes["emulator"].pid, signal.SIGCONT)

    run = rehearse(tmp_path, during=stall, pin=True, options=["--realtime"])
    summary = run.summary
    assert summary["captured"] and not summary["safe_stop"], summary["stop_reason"]
    assert summary["emulator"]["overruns"] >= 12 and summary["timing"]["missed_syncs"] >= 12 * 4, summary["timing"]
    drives = summary["drives"]
    assert drives["counter_gaps"] == drives["rejected_bad_mac"] == drives["rejected_stale_counter"] == 0, drives
    assert summary["can"]["frames_rejected"] == 0, summary["can"]


def test_huge_zenoh_samples_on_any_rig_key_neither_stall_the_loop_nor_reach_the_record(tmp_path):
    """A process with the rig's credentials publishes one 10 MB sample on a key the bridge never reads,
    then 1 MB samples on it and on the marker pose for 3 s: each is counted and dropped before its
    payload is copied (hil.max_sample_bytes), none is recorded, and the control loop's compute stays
    under 10 ms while the capture goes on."""
    import zenoh

    from bus_adapters import zenoh_topics as zt
    from bus_adapters.can_link import default_key_path, load_or_create_key

    def flood(scenario: Path, _processes: dict) -> None:
        ports = {line.split("=")[0].strip(): int(line.split("=")[1]) for line in scenario.read_text().splitlines()
                 if line.startswith("zenoh_")}
        auth = zt.rig_auth(load_or_create_key(default_key_path()), zt.RIG_USER, tmp_path / "outsider")
        config = zt.loopback_config(_free_ports(1)[0], (ports["zenoh_emulator_port"], ports["zenoh_bridge_port"]), auth=auth)
        session = zt.open_session(config)
        try:
            time.sleep(0.5)
            keys = zt.Keys()
            # blocking, not Zenoh's default of dropping when the link is congested: on a busy machine the
            # default lost one of this (normal-priority) process's samples, and each is to be counted
            block = {"congestion_control": zenoh.CongestionControl.BLOCK}
            session.put(f"{keys.prefix}/rig/junk", bytes(10_000_000), **block)
            for _ in range(30):
                session.put(f"{keys.prefix}/rig/junk", bytes(1_000_000), **block)
                session.put(keys.marker_pose, bytes(1_000_000), **block)
                time.sleep(0.1)
        finally:
            session.close()

    # at --realtime, as on a rig: the flooding process (this one, unpinned) competes with the loop for a
    # CPU otherwise, and a scheduling delay is not what this test is about (it once cost a 13.8 ms cycle)
    run = rehearse(tmp_path, during=flood, pin=True, options=["--realtime"])
    summary, zen = run.summary, run.summary["zenoh"]
    assert summary["captured"] and not summary["contact_before_capture"], summary["stop_reason"]
    assert zen["unread_keys"] >= 31 and zen["oversize_dropped"] >= 30, zen
    assert summary["timing"]["compute_max_ms"] < 10.0, summary["timing"]
    assert (run.bridge_dir / "run.mcap").stat().st_size < 5_000_000  # nothing of the flood was recorded


def test_a_rehearsal_on_rmw_zenoh_keys_is_a_ros_2_graph_that_carries_the_records_joint_topics(tmp_path):
    """hil.ros2 = "rmw_zenoh": the rehearsal captures as on Grapple's own keys. A ROS 2 participant
    written here from rmw_zenoh's design, logged in as the ROS 2 gateway (`grapple rig-key
    --ros-gateway-config`), finds both nodes and their publishers in the liveliness tokens, and gets
    the bridge's joint states, joint commands and planner status: every message since it joined,
    numbered without a gap, each byte for byte run.mcap's message of that number."""
    import zenoh
    import zenoh.ext
    from mcap.reader import make_reader

    from bus_adapters import zenoh_topics as zt
    from bus_adapters.can_link import default_key_path, load_or_create_key

    domain = 5
    keys = zt.Keys("grapple", domain)
    topics = {"joint_states": "/joint_states", "joint_commands": "/joint_commands", "planner_status": "/planner/status"}
    got: dict[str, list] = {name: [] for name in topics}
    latched: list[bytes] = []
    held: dict = {}

    def join(scenario: Path, _processes: dict) -> None:
        ports = {line.split("=")[0].strip(): int(line.split("=")[1]) for line in scenario.read_text().splitlines()
                 if line.startswith("zenoh_")}
        config = zt.gateway_config(load_or_create_key(default_key_path()), tmp_path / "gateway",
                                   (ports["zenoh_emulator_port"], ports["zenoh_bridge_port"]))
        session = held["session"] = zt.open_session(zenoh.Config.from_json5(json.dumps(config)))
        held["subs"] = [session.declare_subscriber(keys.key(name), lambda s, name=name: got[name].append(
            (s.attachment.to_bytes(), s.payload.to_bytes()))) for name in topics]
        # published once at the start, before this participant existed: from the publication cache
        held["subs"].append(zenoh.ext.declare_advanced_subscriber(
            session, keys.key("robot_description"), lambda s: latched.append(s.payload.to_bytes()),
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True)))
        time.sleep(1.0)
        held["tokens"] = [str(r.ok.key_expr) for r in session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=2.0)
                          if r.ok is not None]

    try:
        run = rehearse(tmp_path, hil=f'ros2 = "rmw_zenoh"\nros2_domain = {domain}\n', during=join)
    finally:
        for sub in held.get("subs", []):
            sub.undeclare()
        if "session" in held:
            held["session"].close()
    summary = run.summary
    assert summary["captured"] and not summary["contact_before_capture"], summary["stop_reason"]
    assert summary["zenoh"]["bad_attachment"] == 0 and summary["zenoh"]["imu"] > 1000
    fields = [token.split("/") for token in held["tokens"]]
    assert sorted(f[8] for f in fields if f[5] == "NN") == ["hil_bridge", "rig_emulator"]
    published = {f[9].replace("%", "/") for f in fields if f[5] == "MP"}
    assert {keys.ros_topic(name) for name in (*zt.RIG_TOPICS, "status", *topics, *zt.LATCHED_TOPICS)} == published
    robot = zt.typestore().deserialize_cdr(latched[0], "std_msgs/msg/String").data
    assert len(latched) == 1 and robot == (ROOT / "plants" / "models" / "rig_robot.urdf").read_text()
    with open(run.bridge_dir / "run.mcap", "rb") as f:
        recorded = collections.defaultdict(list)
        for _, channel, message in make_reader(f).iter_messages(topics=list(topics.values())):
            recorded[channel.topic].append(message.data)
    for name, topic in topics.items():
        numbers = [int.from_bytes(attachment[:8], "little") for attachment, _ in got[name]]
        assert numbers == list(range(numbers[0], numbers[0] + len(numbers))), name  # none lost since joining
        assert len(numbers) > 0.8 * len(recorded[topic]), (name, len(numbers), len(recorded[topic]))
        assert all(payload == recorded[topic][n - 1] for n, (_, payload) in zip(numbers, got[name], strict=True)), name


def test_a_live_view_serves_the_record_as_it_is_written_to_a_viewer_with_the_token(tmp_path):
    """`grapple hil --live-view`: a Foxglove WebSocket client with the URL's token, joining once the loop
    runs, is advertised every channel of run.mcap with its schema, and gets each subscribed topic's
    messages from then on: none lost, each byte for byte run.mcap's message of the same time. A client
    without the token is refused."""
    import asyncio
    import struct

    from mcap.reader import make_reader
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed, InvalidStatus

    from bus_adapters.can_link import default_key_path, load_or_create_key
    from grapple.records.live_view import token_of

    port = _free_ports(1)[0]
    url = f"ws://127.0.0.1:{port}/?token={token_of(load_or_create_key(default_key_path()))}"
    seen: dict = {"channels": [], "messages": collections.defaultdict(list), "refused": None}

    async def view() -> None:
        deadline = time.monotonic() + 20
        while seen["refused"] is None and time.monotonic() < deadline:  # the server starts just after the records
            try:
                async with connect(url.split("?")[0] + "?token=guess", subprotocols=["foxglove.sdk.v1"]):
                    pass
            except InvalidStatus as exc:
                seen["refused"] = exc.response.status_code
            except OSError:
                await asyncio.sleep(0.05)
        async with connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
            assert json.loads(await ws.recv())["op"] == "serverInfo"
            seen["channels"] = json.loads(await ws.recv())["channels"]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 100 + c["id"], "channelId": c["id"]} for c in seen["channels"]]}))
            by_subscription = {100 + c["id"]: c["topic"] for c in seen["channels"]}
            with contextlib.suppress(ConnectionClosed):
                async for message in ws:
                    if isinstance(message, bytes):
                        _, sub_id, t = struct.unpack_from("<BIQ", message)
                        seen["messages"][by_subscription[sub_id]].append((t, message[13:]))

    viewer = threading.Thread(target=lambda: asyncio.run(view()))
    run = rehearse(tmp_path, bridge_options=["--live-view", str(port)], during=lambda scenario, _processes: viewer.start())
    viewer.join(30)
    summary = run.summary
    assert summary["captured"] and not summary["contact_before_capture"], summary["stop_reason"]
    assert url in "".join(run.logs["bridge"].split())  # the operator is told where to look
    assert seen["refused"] == 401 and summary["live_view"]["clients_refused"] == 1
    with open(run.bridge_dir / "run.mcap", "rb") as f:
        reader = make_reader(f)
        index = reader.get_summary()
        schemas = {c.topic: (index.schemas[c.schema_id].name, index.schemas[c.schema_id].data.decode())
                   for c in index.channels.values()}
        recorded = collections.defaultdict(list)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            recorded[channel.topic].append((message.log_time, message.data))
    assert {c["topic"]: (c["schemaName"], c["schema"]) for c in seen["channels"]} == schemas
    for topic in ("/joint_states", "/joint_commands", "/planner/status", "/can/frames"):
        got, kept = seen["messages"][topic], recorded[topic]
        first = kept.index(got[0])
        assert got == kept[first:first + len(got)], topic  # in order, none lost since joining, byte for byte
        assert len(got) > 0.7 * len(kept), (topic, len(got), len(kept))
    assert summary["live_view"]["messages_dropped"] == 0 and summary["live_view"]["latency_samples"] > 1000
