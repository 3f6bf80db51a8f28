"""`grapple validate`, `reach`, `replay`, `export-can`, `ssp` and `docs`: checking, re-running, exporting, finding the docs."""

from __future__ import annotations

import argparse

from rich.markup import escape

from fmu_build.locations import fmu_cache, shared_folder
from grapple.cli.common import (
    DIST,
    console,
    ensure_fmu,
    load_named_scenario,
    refuse_unwritable,
)
from grapple.fmi.fmu import parameter_problems
from grapple.spec.plant_names import KINEMATIC_FMU
from grapple.spec.scenario import FMU_PLANT, ScenarioError
from plants.models.catalog import split_ref


def cmd_replay(args: argparse.Namespace) -> int:
    """Feed a run.mcap's recorded FMU inputs to a fresh instance of its FMU and compare the outputs."""
    from grapple.records.replay import ReplayError, locate_fmu, read_record, replay

    search = [DIST, *sorted(fmu_cache().glob("*"))]
    try:
        recorded = read_record(args.record)
        fmu, same = locate_fmu(recorded, args.fmu, search)
        if not same:
            console.print(f"[yellow]note:[/] {fmu.name} is not the FMU the run was recorded with (another sha256): "
                          "differences show how the two FMUs differ")
        steps, divergence = replay(recorded, fmu)
    except ReplayError as exc:
        console.print(f"[red]cannot replay:[/] {escape(str(exc))}")
        return 2
    if divergence is None:
        console.print(f"replayed {steps} steps on {fmu}: every output identical to the record")
        return 0
    d = divergence
    console.print(f"[red]diverged[/] at step {d.step} (t = {d.time:.3f} s): {d.variable} recorded {d.recorded!r}, "
                  f"replayed {d.replayed!r}")
    return 1


def cmd_export_can(args: argparse.Namespace) -> int:
    from grapple.export.can_export import export_can
    from grapple.records.replay import ReplayError

    out = args.out or args.record.with_name(f"can.{args.format}")
    if refuse_unwritable(out):
        return 2
    try:
        count = export_can(args.record, out, args.format)
    except ReplayError as exc:
        console.print(f"[red]cannot export:[/] {escape(str(exc))}")
        return 2
    console.print(f"{count} CAN frames written to {out} ({args.format.upper()})")
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    code = 0
    for name in args.scenarios:
        try:
            # every problem at once: the schema's, across keys, and the FMU's parameter check that `run` makes
            s = load_named_scenario(name, lambda s: parameter_problems(ensure_fmu(s.robot, s.fmi_version), s.fmu_parameters(),
                                                                       s.duration_s))
            table = split_ref(s.robot)[0]
            robot = s.robot_name if table is None else f"{s.robot_name} ({table})"
            console.print(f"[green]ok[/] {name}: {s.name} ({s.plant} plant, {robot} robot, {s.duration_s:g} s)")
        except ScenarioError as exc:
            console.print(f"[red]rejected[/] {escape(str(exc))}")
            code = 2
    return code


def cmd_reach(args: argparse.Namespace) -> int:
    """Whether a scenario's target is in the arm's reach from its initial configuration (the base
    recoiling), and if not a placement that is (plants/reach.py placement_advice)."""
    from plants.reach import placement_advice

    try:
        s = load_named_scenario(args.scenario)
    except ScenarioError as exc:
        console.print(f"[red]rejected[/] {escape(str(exc))}")
        return 2
    config = s.plant_config
    base = "fixed" if config.base_fixed else "floating, recoiling"
    moving = " (a moving target: judged where it starts)" if any(config.target_linear_velocity) else ""
    print(f"{s.name}: {s.robot_name} robot, base {base}, target.position = {list(config.target_position)}{moving}")
    advice = placement_advice(config)
    if advice.reachable:
        print(f"in reach: the capture pose can be reached from initial_q; {100 * advice.room_m:.0f} cm of room further out "
              "along the line from the base")
        return 0
    if advice.moved_m != advice.moved_m:  # NaN: nothing found
        print("NOT in reach, nor anywhere up to 50 cm closer to the base: check robot.initial_q, target.rpy_deg and "
              "the robot table's joint limits")
        return 1
    print(f"NOT in reach from initial_q (a run would abort OUT_OF_REACH). In reach {100 * advice.moved_m:.0f} cm closer "
          f"to the base: target.position = {list(advice.position)}")
    return 1


def cmd_ssp(args: argparse.Namespace) -> int:
    from grapple.export.ssp import SspError, plant_fmu_of, write_ssp

    try:
        if args.bus:  # the network FMUs: Grapple's plant FMU, FMI 3
            scenario = load_named_scenario(args.scenario).with_overrides(args.plant or KINEMATIC_FMU, None, 3, "fmi-ls-bus")
        else:
            scenario = load_named_scenario(args.scenario).with_overrides(args.plant, None, args.fmi)
    except ScenarioError as exc:
        console.print(f"[red]scenario rejected:[/] {escape(str(exc))}")
        return 2
    if refuse_unwritable(args.out):
        return 2
    version = scenario.fmi_version
    if not scenario.plant.startswith(FMU_PLANT):
        if scenario.plant not in ("kinematic", KINEMATIC_FMU):
            console.print(f"[yellow]note:[/] the {scenario.plant} plant (pybullet) has no FMU: the package carries the "
                          f"kinematic plant FMU of the {scenario.robot_name} robot")
        ensure_fmu(scenario.robot, version, kind="plant", bus=scenario.bus_terminal)
    try:
        out = write_ssp(scenario, ensure_fmu(scenario.robot, version, bus=scenario.bus_terminal),
                        plant_fmu_of(scenario, DIST, version), args.out)
    except SspError as exc:
        console.print(f"[red]cannot export:[/] {escape(str(exc))}")
        return 2
    console.print(f"SSP package: {out} (SystemStructure.ssd; resources/: the planner and plant FMUs, planner.ssv, plant.ssv)")
    return 0


def cmd_docs(args: argparse.Namespace) -> int:
    """The folders of the documentation and of the example robots, with what is in them."""
    for name, what in (("docs", "documentation"), ("examples", "example robots")):
        folder = shared_folder(name)
        if not folder.is_dir():
            console.print(f"[red]{what}: {folder} is missing (a broken installation?)[/]")
            return 1
        print(f"{what}: {folder}")
        for path in sorted(folder.iterdir()):
            if path.suffix in (".md", ".json", ".toml"):
                print(f"  {path.name}")
    return 0
