"""The `grapple` command's parser: each command's module is imported only when that command runs."""

from __future__ import annotations

import argparse
import faulthandler
import importlib
import signal
import sys
from pathlib import Path

from rich.markup import escape

from fmu_build.locations import CHECKOUT, PACKAGES
from grapple.cli.common import (
    EXIT_UNWRITABLE,
    PLANT_HELP,
    UNWRITABLE,
    build_fmus,
    console,
    fmu_file_arg,
    folder_arg,
    plant_arg,
    port_arg,
    positive_int,
    transport_options,
)
from grapple.records.folders import RunFolderBusy
from grapple.spec.signals import RunAbandoned

DESCRIPTION = "The `grapple` command: build the FMUs, validate and run scenarios, run the paper's experiments."


def _doc_campaign(sub, name: str, pattern: str, doc: str, what: str) -> None:
    """A command that runs the shipped sweeps matching `pattern` and writes docs/`doc` from their rows."""
    parser = sub.add_parser(name, help=f"run {what} (campaigns/{pattern}) and write docs/{doc}")
    parser.add_argument("--campaigns", type=Path, default=PACKAGES / "campaigns",
                        help=f"folder of {pattern} sweeps (default: the shipped campaigns/)")
    parser.add_argument("--doc", type=Path, default=PACKAGES / "docs" / doc if CHECKOUT else Path(doc),
                        help=f"where the tables go (default: docs/{doc} in a checkout, else ./{doc})")
    parser.add_argument("--out", type=folder_arg, help=f"folder for the campaign folders (default runs/{name})")
    parser.add_argument("--workers", type=positive_int, help="worker processes (default: one per CPU)")
    parser.add_argument("--resume", action="store_true", help="keep runs already done in --out")
    parser.set_defaults(func=f"campaign:cmd_{name}")


def main(argv: list[str] | None = None) -> int:
    faulthandler.register(signal.SIGUSR1)  # `kill -USR1 PID` prints every thread's stack: for a stuck rig day
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["build"]:
        return build_fmus(argv[1:])
    parser = argparse.ArgumentParser(prog="grapple", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("build", help="build the planner and plant FMUs (same options as python build.py)")
    run = sub.add_parser("run", help="run one scenario and write its run folder")
    run.add_argument("scenario", help="scenario file, or a name in hil_scenarios/")
    run.add_argument("--plant", type=plant_arg, help="override the scenario's plant: " + PLANT_HELP)
    run.add_argument("--seed", type=int, help="override the scenario's seed")
    run.add_argument("--fmi", type=int, choices=(2, 3), help="override the scenario's FMI version")
    run.add_argument("--bus", choices=("can",), help="run the planner and the plant as network FMUs on FMI-LS-BUS "
                     "(scenario.bus = fmi-ls-bus; with --plant kinematic-fmu, FMI 3; docs/fmi_ls_bus.md)")
    run.add_argument("--out", type=folder_arg, help="run folder (default runs/<scenario>_<plant>_seed<N>)")
    run.add_argument("--fmu", type=fmu_file_arg, help="the planner FMU to run (default: the scenario robot's, built on first "
                     "use; with kinematic-fmu the plant FMU is taken from beside it)")
    run.add_argument("--realtime", action="store_true", help="pace the run to wall-clock time")
    run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run.set_defaults(func="run:cmd_run")
    paper = sub.add_parser("paper", help="run the paper's experiments 1-4 and the tumbling space target")
    paper.add_argument("--out", type=folder_arg, help="folder for the run folders (default runs/paper)")
    paper.add_argument("--plant", type=plant_arg, help="run every scenario on this plant: " + PLANT_HELP)
    paper.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    paper.set_defaults(func="run:cmd_paper")
    campaign = sub.add_parser("campaign", help="a sweep file (or one scenario over seeds) on every core or a Dask cluster")
    campaign.add_argument("scenario", help="sweep file (docs/sweeps.md), or a scenario file or name run over --seeds")
    campaign.add_argument("--seeds", type=positive_int, default=20, help="for a scenario: how many seeds (default 20)")
    campaign.add_argument("--first-seed", type=int, default=0, help="for a scenario: the campaign seed (default 0)")
    campaign.add_argument("--plant", type=plant_arg, help="run every run on this plant: " + PLANT_HELP)
    campaign.add_argument("--out", type=folder_arg, help="campaign folder (default runs/campaign_<name>)")
    campaign.add_argument("--workers", type=positive_int, help="worker processes (default: one per CPU)")
    campaign.add_argument("--dask", action="store_true", help="run on a Dask LocalCluster on 127.0.0.1")
    campaign.add_argument("--scheduler", help="run on a running Dask cluster, e.g. tcp://127.0.0.1:8786")
    campaign.add_argument("--dashboard", action="store_true", help="with --dask: serve the Dask dashboard on 127.0.0.1")
    campaign.add_argument("--resume", action="store_true", help="continue the campaign in --out, skipping runs done")
    campaign.add_argument("--max-runs", type=positive_int, default=100000, help="refuse bigger sweeps (default 100000)")
    campaign.add_argument("--yes", action="store_true", help="run a sweep bigger than --max-runs")
    campaign.add_argument("--run", type=int, help="rerun one run of the campaign alone, with its figures")
    campaign.add_argument("--no-figures", action="store_true", help="skip rates.png and outcomes.png")
    campaign.set_defaults(func="campaign:cmd_campaign")
    _doc_campaign(sub, "envelope", "envelope_*.toml and reach_*.toml", "envelope.md", "the envelope and reach sweeps")
    _doc_campaign(sub, "claims", "paper_claim_*.toml", "paper_claims.md", "the paper's claim sweeps")
    ssp = sub.add_parser("ssp", help="export a scenario as an SSP package: planner and plant FMUs, connected")
    ssp.add_argument("scenario", help="scenario file, or a name in hil_scenarios/")
    ssp.add_argument("--out", type=Path, required=True, help="the .ssp file to write")
    ssp.add_argument("--plant", type=plant_arg, help="the plant FMU to package (fmu:PATH; default the kinematic plant's)")
    ssp.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version of the FMUs (default 2: libcosim)")
    ssp.add_argument("--bus", choices=("can",), help="the network FMUs on FMI-LS-BUS, their CAN bus terminals connected "
                     "(FMI 3, an SSP 2.0 package; docs/fmi_ls_bus.md)")
    ssp.set_defaults(func="tools:cmd_ssp")
    replay_cmd = sub.add_parser("replay", help="replay a run.mcap's planner FMU inputs on a fresh FMU and compare its outputs")
    replay_cmd.add_argument("record", type=Path, help="a run folder's run.mcap")
    replay_cmd.add_argument("--fmu", type=Path, help="replay on this FMU (default: the recorded one, found by its sha256 "
                            "at its recorded path or in the FMU folder)")
    replay_cmd.set_defaults(func="tools:cmd_replay")
    export = sub.add_parser("export-can", help="a HIL run.mcap's CAN frames as an ASC or BLF log for CAN tools")
    export.add_argument("record", type=Path, help="a HIL bridge's run.mcap, or a run's on FMI-LS-BUS (scenario.bus)")
    export.add_argument("--format", choices=("asc", "blf"), default="asc")
    export.add_argument("--out", type=Path, help="the log file (default: can.<format> beside the record)")
    export.set_defaults(func="tools:cmd_export_can")
    validate = sub.add_parser("validate", help="check scenario files and say what is wrong")
    validate.add_argument("scenarios", nargs="+")
    validate.set_defaults(func="tools:cmd_validate")
    reach = sub.add_parser("reach", help="say whether a scenario's target is in the arm's reach, and propose a placement")
    reach.add_argument("scenario", help="scenario file, or a name in hil_scenarios/")
    reach.set_defaults(func="tools:cmd_reach")
    docs = sub.add_parser("docs", help="say where the documentation and the example robots are (installed too)")
    docs.set_defaults(func="tools:cmd_docs")
    rig_key = sub.add_parser("rig-key", help="provision the rig key (on the rig): create it when missing, mode 600")
    rig_key.add_argument("--key", type=Path, help="the key file (default: $GRAPPLE_RIG_KEY, else ~/.config/grapple/rig.key)")
    rig_key.add_argument("--ros-gateway-config", type=Path, metavar="FILE",
                         help="also write the Zenoh config of a ROS 2 gateway (zenoh-bridge-ros2dds -c FILE, or rmw_zenoh "
                         "nodes' ZENOH_SESSION_CONFIG_URI): user grapple-ros, which reads the rig's keys and may publish "
                         "none of them (docs/ros2.md)")
    rig_key.add_argument("--scenario", type=Path, help="with --ros-gateway-config: take the ports and prefix from this scenario")
    rig_key.set_defaults(func="hil:cmd_rig_key")
    emulator = sub.add_parser("rig-emulator", help="serve the rig interface (CAN drives, Zenoh cameras) from a plant")
    transport_options(emulator)
    emulator.set_defaults(func="hil:cmd_rig_emulator")
    hil = sub.add_parser("hil", help="run the planner FMU against the rig interface at wall-clock rate")
    transport_options(hil)
    hil.add_argument("--live-view", type=port_arg, metavar="PORT",
                     help="serve the record live to Foxglove (WebSocket, on --live-view-host; 0: a free port), its URL "
                     "with the token it needs said on the console (docs/ros2.md)")
    hil.add_argument("--live-view-host", default="127.0.0.1", help="the live view's address (default: loopback only)")
    hil.set_defaults(func="hil:cmd_hil")
    args = parser.parse_args(argv)
    module, name = args.func.split(":")
    command = getattr(importlib.import_module(f"grapple.cli.{module}"), name)  # only the command that runs is loaded
    try:
        return command(args)
    except RunFolderBusy as exc:
        console.print(f"[red]{escape(str(exc))}[/]: choose another --out, or wait for it to finish")
        return 2
    except OSError as exc:
        if exc.errno not in UNWRITABLE:
            raise
        console.print(f"[red]cannot write {exc.filename or 'the records'}: {exc.strerror}[/]; nothing half-written was left")
        return EXIT_UNWRITABLE
    except (KeyboardInterrupt, RunAbandoned):  # a Ctrl-C outside a run, or a second one (the first keeps the record)
        console.print("[yellow]interrupted[/]")
        return 130
