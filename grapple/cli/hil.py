"""`grapple rig-key`, `grapple rig-emulator` and `grapple hil`: the rig's key and the two rehearsal processes."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from grapple.cli.common import (
    UNWRITABLE,
    console,
    ensure_fmu,
    load_named_scenario,
    refuse_unwritable,
    runs_folder,
)
from grapple.records.report import warnings_of
from grapple.records.run_record import FAULTS, PHASES
from grapple.spec.realtime import BRIDGE_PRIORITY, NOT_ASKED, RIG_PRIORITY, enter_realtime
from grapple.spec.realtime import describe as describe_realtime
from grapple.spec.scenario import ScenarioError


def _pin_to_cpu(cpu: int | None) -> None:
    """Pin this process to one CPU (--cpu), as a rig's control computer would."""
    if cpu is None:
        return
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise ValueError(f"--cpu {cpu}: this process may run on CPUs {allowed} only")
    os.sched_setaffinity(0, {cpu})


def _hil_setup(args: argparse.Namespace, role: str, folder_suffix: str):
    """The scenario, the CPU pin, each transport's settings and the run folder of an HIL process:
    (scenario, settings, folder), or the exit code 2 after saying what is wrong with the input. Real
    time is asked for after it (`_realtime`), once the process has done what must not run at a
    real-time priority (building an FMU: its compiler would inherit the priority)."""
    from bus_adapters.transports import SetupError
    from grapple.hil.rig_interface import configure_transports

    try:
        scenario = load_named_scenario(args.scenario)
    except ScenarioError as exc:
        console.print(f"[red]scenario rejected:[/] {escape(str(exc))}")
        return 2
    try:
        _pin_to_cpu(args.cpu)
        settings = configure_transports(args, scenario, role, log=lambda text: console.print(f"[yellow]{escape(text)}[/]"))
    except (ValueError, SetupError) as exc:
        console.print(f"[red]{escape(str(exc))}[/]")
        return 2
    out = args.out or runs_folder() / f"{scenario.name}_{folder_suffix}"
    if refuse_unwritable(out):
        return 2
    return scenario, settings, out


def _realtime(args: argparse.Namespace, priority: int) -> dict:
    """--realtime (on unless --no-realtime): asked for before any transport opens, so their receive
    threads inherit it; said in one line either way, with how not to ask when it was refused unasked."""
    if args.realtime is False:
        return NOT_ASKED
    granted = enter_realtime(priority, hold_cpus_awake=not args.allow_idle_states)
    said = describe_realtime(granted)
    if granted["refused"] and args.realtime is None:
        said += " (asked by default; --no-realtime does not ask)"
    console.print(("" if not granted["refused"] else "[yellow]") + escape(said))
    return granted | {"asked": True}


def cmd_rig_emulator(args: argparse.Namespace) -> int:
    from bus_adapters.transports import RIG, SetupError
    from grapple.fmi.fmu_plant import PlantFmuError
    from grapple.hil.rig_emulator import run_emulator

    setup = _hil_setup(args, RIG, "emulator")
    if isinstance(setup, int):
        return setup
    scenario, settings, out = setup
    realtime = _realtime(args, RIG_PRIORITY)
    try:
        final = run_emulator(scenario, settings, out, log=console.print, realtime=realtime)
    except SetupError as exc:
        console.print(f"[red]rig emulator: {escape(str(exc))}[/]")
        return 2
    except OSError as exc:  # a CAN channel or port that cannot be opened or served
        if exc.errno in UNWRITABLE:
            raise  # the records' folder: main says which file and why
        console.print(f"[red]rig emulator: {escape(str(exc))}[/]")
        return 3
    except PlantFmuError as exc:  # scenario.plant = "fmu:PATH" that breaks the plant contract
        console.print(f"[red]scenario rejected:[/] scenario.plant: {escape(str(exc))}")
        return 2
    return 0 if final["started"] or final["stopped_by_signal"] else 3  # 3: no bridge ever enabled the drives


def cmd_rig_key(args: argparse.Namespace) -> int:
    """Provision the rig key on the rig: create it when missing (mode 600, in a folder of mode 700)."""
    from bus_adapters.can_link import KeyFileError, default_key_path, load_or_create_key

    path = args.key or default_key_path()
    existed = path.exists()
    try:
        load_or_create_key(path, create=True)
    except KeyFileError as exc:
        console.print(f"[red]rig key: {escape(str(exc))}[/]")
        return 2
    console.print(f"rig key: {path} ({'exists' if existed else 'created'}, mode 600); copy it to the bridge computer "
                  "over an authenticated channel (scp), mode 600 there too")
    if args.ros_gateway_config is not None:
        return _write_gateway_config(args.ros_gateway_config, path, args.scenario)
    return 0


def _write_gateway_config(target: Path, key_path: Path, scenario_path: Path | None) -> int:
    """The Zenoh config of a ROS 2 gateway (user grapple-ros: reads the rig's keys, publishes none),
    connecting to the rig's two loopback sessions on the scenario's ports (default ones without one)."""
    import json

    from bus_adapters import zenoh_topics as zt
    from bus_adapters.can_link import load_or_create_key
    from grapple.records.folders import open_no_follow
    from grapple.spec.scenario import SCHEMA, check_table, load_scenario

    hil = load_scenario(scenario_path).hil if scenario_path else check_table("hil", {}, SCHEMA["hil"])
    if hil["ros2"] == "off":
        console.print("[red]ROS 2 gateway config: the scenario has hil.ros2 = \"off\": no gateway may log in[/]")
        return 2
    config = zt.gateway_config(load_or_create_key(key_path), key_path.parent,
                               (hil["zenoh_emulator_port"], hil["zenoh_bridge_port"]), hil["zenoh_prefix"],
                               hil["ros2_gateway_inputs"], hil["ros2_domain"])
    with os.fdopen(open_no_follow(target, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), "w") as f:
        json.dump(config, f, indent=2)
    os.chmod(target, 0o600)  # it holds a password
    inputs = ", ".join(hil["ros2_gateway_inputs"]) or "none of it"
    console.print(f"ROS 2 gateway config: {target} (mode 600; Zenoh user {zt.ROS_USER}: reads {hil['zenoh_prefix']}/**, "
                  f"publishes {inputs}; DDS domain {hil['ros2_domain']}); give it to zenoh-bridge-ros2dds with -c, or to "
                  "rmw_zenoh nodes as ZENOH_SESSION_CONFIG_URI (hil.ros2 = \"rmw_zenoh\", docs/ros2.md)")
    return 0


def _live_view_token(args: argparse.Namespace) -> str:
    from bus_adapters.can_link import default_key_path, load_or_create_key
    from grapple.records.live_view import token_of

    return token_of(load_or_create_key(args.can_key or default_key_path()))


def cmd_hil(args: argparse.Namespace) -> int:
    from bus_adapters.transports import BRIDGE, SetupError
    from grapple.hil.bridge import run_bridge

    setup = _hil_setup(args, BRIDGE, "hil")
    if isinstance(setup, int):
        return setup
    scenario, settings, out = setup
    fmu = ensure_fmu(scenario.robot, scenario.fmi_version)
    realtime = _realtime(args, BRIDGE_PRIORITY)
    # a slow refresh: the bar's thread shares the GIL with a 100 Hz loop
    with Progress(TextColumn(f"[bold]HIL {scenario.name}[/]"), BarColumn(), TextColumn("{task.fields[status]}"),
                  TimeElapsedColumn(), console=console, refresh_per_second=2, transient=True,
                  disable=not console.is_terminal) as bar:
        task = bar.add_task("hil", total=scenario.duration_s, status="waiting for the rig")

        def progress(t: float, phase: int, stop_reason: str | None) -> None:
            bar.update(task, completed=t, status=f"t = {t:5.1f} s  {PHASES[phase]}"
                       + (f"  (stop: {stop_reason})" if stop_reason else ""))

        try:
            live_view = None if args.live_view is None else (args.live_view_host, args.live_view, _live_view_token(args))
            summary = run_bridge(scenario, fmu, settings, out, log=console.print, progress=progress, realtime=realtime,
                                 live_view=live_view)
        except ConnectionError as exc:  # no rig on the bus: nothing ran, nothing is written
            console.print(f"[red]HIL bridge: {escape(str(exc))}[/]")
            return 3
        except SetupError as exc:  # the bridge's own set-up: mended by the user, not by waiting
            console.print(f"[red]HIL bridge: {escape(str(exc))}[/]")
            return 2
        except ScenarioError as exc:
            console.print(f"[red]scenario rejected:[/] {escape(str(exc))}")
            return 2
    t = summary["timing"]
    console.print(f"HIL: captured {summary['captured']}, contact {summary['contact_before_capture']}, "
                  f"safe stop {summary['safe_stop']} (fault {FAULTS[summary['fault']]}; {summary['stop_reason'] or 'no stop request'}); "
                  f"latency p50/p99 {t['pose_to_command_latency_p50_ms']}/{t['pose_to_command_latency_p99_ms']} ms, "
                  f"jitter p99 {t['period_jitter_p99_ms']} ms, deadline misses {t['deadline_misses']}; run folder {out}")
    for warning in warnings_of(summary):
        console.print(f"[yellow]worth a second look:[/] {escape(warning)}")
    if (summary["stop_reason"] or "").startswith("operator stop"):  # as `grapple run`: the records are kept
        console.print(f"[yellow]interrupted[/] ({summary['stop_reason']}): the record up to the stop is in {out}")
        return 130
    return 0 if all(e["ok"] is not False for e in summary["expectations"].values()) else 1
