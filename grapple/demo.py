"""Headline demo: build the FMUs (planner and kinematic plant, both robots, FMI 2.0 and 3.0), then run the paper's four experiments on the pybullet
rig replica and the tumbling-target capture on the free-floating space robot, and say where the
figures are. `python -m grapple.demo` is `python build.py && grapple paper`."""

from __future__ import annotations

import sys

from grapple.cli.common import build_fmus, console
from grapple.cli.main import main as cli_main


def main() -> int:
    console.print("[bold]Grapple demo[/]: building the FMUs (planner and plant, rig and space robot, FMI 2.0 and 3.0) ...")
    if build_fmus([]) != 0:
        return 1
    return cli_main(["paper"])


if __name__ == "__main__":
    sys.exit(main())
