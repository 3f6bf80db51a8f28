"""What every command shares: the console, where runs and FMUs go, scenario look-up, argument types."""

from __future__ import annotations

import argparse
import errno
import os
import sys
from pathlib import Path

from rich.console import Console

from fmu_build.locations import PACKAGES, built_fmu, fmu_folder, fmu_path
from grapple.records.folders import unwritable
from grapple.spec.plant_names import plant_choices
from grapple.spec.scenario import FMU_PLANT, Scenario, ScenarioError, load_scenario

DIST = fmu_folder()  # dist/ in a checkout, else the user's cache (fmu_build/locations.py)
SCENARIOS = PACKAGES / "hil_scenarios"
SWEEPS = PACKAGES / "campaigns"
EXIT_UNWRITABLE = 4  # the records could not be written (a full disk, a read-only folder)
UNWRITABLE = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.ELOOP)
PLANT_HELP = ", ".join(plant_choices()) + " or fmu:PATH (a plant FMU)"
console = Console(stderr=True, soft_wrap=True)  # messages stay one line, greppable

def build_fmus(args: list[str]) -> int:
    """`grapple build ...` is `python build.py ...` of a checkout."""
    from fmu_build.builder import main
    from grapple.export.cross_check import package_command

    os.environ["GRAPPLE_BUILD_COMMAND"] = "grapple build"  # the builder's messages name the command that ran
    return main(args, package_command)


def runs_folder() -> Path:
    """Where run folders go unless --out says otherwise: ./runs of the current folder."""
    return Path.cwd() / "runs"


def refuse_unwritable(out: Path) -> bool:
    """Say so, in one line, when the outputs at `out` cannot be written: before anything runs."""
    problem = unwritable(out)
    if problem:
        console.print(f"[red]cannot write the outputs:[/] {problem}")
    return problem is not None


def plant_label(plant: str) -> str:
    """A plant's name for folder names: fmu:/any/path/Name.fmu is fmu-Name."""
    return f"fmu-{Path(plant[len(FMU_PLANT):]).stem}" if plant.startswith(FMU_PLANT) else plant


def ensure_fmu(robot: str, version: int, kind: str = "planner", bus: str | None = None) -> Path:
    """The FMU a scenario needs (the planner's, or kind="plant" the kinematic plant's; with `bus` its
    network FMU): checked in this process against the hash of its sources (no CasADi, no subprocess),
    and built here, saying so, only when it is missing or its sources changed."""
    path = built_fmu(robot, version, kind, DIST, bus)
    if path is not None:
        return path
    from controller.robot_model import RobotModelError
    from fmu_build.builder import BuildError, build_fmu, robot_spec

    target = fmu_path(DIST, robot, version, kind, bus)
    console.print(f"building {target.name} into {DIST} (first use, or its sources changed: up to a minute or two)")
    try:
        return build_fmu(robot_spec(robot), version, DIST, kind=kind, log=lambda *_: None, bus=bus)
    except (BuildError, RobotModelError, OSError) as exc:
        raise SystemExit(f"building {target.name} failed: {exc}") from None


def resolve_scenario(name: str) -> Path:
    """A scenario or sweep file by path; else by name among the shipped ones (hil_scenarios/, then
    campaigns/); else a path relative to the package (what the README writes, `campaigns/NAME.toml`,
    reached from any folder when Grapple is installed)."""
    path = Path(name)
    if path.is_file():
        return path
    file = name if name.endswith(".toml") else f"{name}.toml"
    for candidate in (SCENARIOS / file, SWEEPS / file, PACKAGES / name):
        if candidate.is_file():
            return candidate
    return path


def shipped_scenarios() -> str:
    return ", ".join(sorted(p.stem for p in SCENARIOS.glob("*.toml")))


def shipped_sweeps() -> str:
    return ", ".join(sorted(p.stem for p in SWEEPS.glob("*.toml")))


def load_named_scenario(name: str, more_checks=None) -> Scenario:
    """A scenario by path or shipped name; an unknown one lists the shipped scenarios (`more_checks`
    as for grapple.spec.scenario.parse_scenario)."""
    path = resolve_scenario(name)
    if not path.is_file():
        raise ScenarioError(f"{name}: no such scenario file (shipped scenarios: {shipped_scenarios()})")
    return load_scenario(path, more_checks)


def report_console() -> Console:
    """Tables on stdout: the terminal's width, or wide enough when piped to a file."""
    return Console() if sys.stdout.isatty() else Console(width=160)


def folder_arg(text: str) -> Path:
    """An --out folder: new, or an existing folder (not a file)."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} exists and is not a folder")
    return path


def port_arg(text: str) -> int:
    """A TCP port, 0 for any free one."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0..65535, got {value}")
    return value


def plant_arg(text: str) -> str:
    """A plant name, or fmu:PATH with PATH made absolute here (a scenario resolves it from its own folder)."""
    if text.startswith(FMU_PLANT):
        return FMU_PLANT + str(Path(text[len(FMU_PLANT):]).expanduser().resolve())
    if text not in plant_choices():
        raise argparse.ArgumentTypeError(f"{text!r}: choose one of {', '.join(plant_choices())} or fmu:PATH")
    return text


def fmu_file_arg(text: str) -> Path:
    path = Path(text).expanduser().resolve()
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: no such FMU file")
    return path


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def transport_options(parser: argparse.ArgumentParser) -> None:
    """An HIL process's options: the scenario, the rig key, every registered transport's own
    (bus_adapters/transports.py), the run folder and the CPU."""
    from bus_adapters.transports import all_transports

    parser.add_argument("scenario", help="scenario file, or a name in hil_scenarios/")
    parser.add_argument("--can-key", type=Path, help="the rig key file, which signs the CAN frames and derives the Zenoh "
                        "credentials (default: $GRAPPLE_RIG_KEY, else ~/.config/grapple/rig.key; the emulator or "
                        "`grapple rig-key` creates it, mode 600; the bridge never does)")
    for module in all_transports():
        module.add_options(parser)
    parser.add_argument("--realtime", action=argparse.BooleanOptionalAction,
                        help="the loop at SCHED_FIFO (bridge 80, emulator 79) with its memory locked, as on a rig's control "
                        "computer; refused parts are said once and the run goes on (default: on; --no-realtime for a shared "
                        "machine where the rehearsal must not outrank anything); it also holds every CPU out of its idle "
                        "states while the process runs (/dev/cpu_dma_latency at 0 us)")
    parser.add_argument("--allow-idle-states", action="store_true",
                        help="with --realtime: let the CPUs idle as usual (saves power on a laptop; a CPU woken from idle "
                        "starts the loop's tick later)")
    parser.add_argument("--out", type=folder_arg, help="run folder (default runs/<scenario>_hil for the bridge, "
                        "runs/<scenario>_emulator for the emulator)")
    parser.add_argument("--cpu", type=int, help="pin the process to this CPU (Linux; default: not pinned); keeps the emulator and the "
                        "bridge from preempting each other on a small machine")
