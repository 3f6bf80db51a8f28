"""Headline demo (until the co-simulation lands): build the FMUs, then run the rig planner FMU
through fmpy on a canned camera sequence and print what it commanded."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
PHASES = ["SEARCH", "APPROACH", "TRACK", "ENTER", "CAPTURE", "HOLD", "SAFE_STOP"]


def canned_inputs(k: int, h: float) -> dict:
    """The marker 0.6 m ahead, slowly coming closer and drifting sideways; the camera at 10 Hz goes
    silent after 4 s, so the last rows show the planner's safe stop."""
    t = k * h
    return {"q": [0.9, -1.5, 0.4], "qd": [0.0, 0.0, 0.0],
            "marker_pos_cam": [0.05 * np.sin(0.5 * t), 0.0, 0.6 - 0.02 * t], "marker_quat_cam": [0, 0, 0, 1],
            "vision_valid": True, "vision_seq": 1 + min(k, 400) // 10}


def main() -> int:
    sys.path.insert(0, str(ROOT))
    import build
    from grapple.fmu import PlannerFmu

    if build.main([]) != 0:
        return 1
    console = Console(width=140)
    h = 0.01
    table = Table(title="GrapplePlanner_rig_fmi3.fmu through fmpy, canned hand-eye samples")
    for col in ("t (s)", "phase", "qd_cmd (rad/s)", "qdd_cmd (rad/s²)", "EE v cmd (m/s)", "offset (m)", "fault"):
        table.add_column(col)
    with PlannerFmu(build.DEFAULT_DIST / "GrapplePlanner_rig_fmi3.fmu") as fmu:
        fmu.initialize()
        for k in range(601):
            fmu.set(canned_inputs(k, h))
            fmu.step(h)
            if k % 50 == 0:
                y = fmu.get()
                table.add_row(f"{fmu.time:.2f}", PHASES[int(y["phase"][0])], np.array2string(y["qd_cmd"], precision=3),
                              np.array2string(y["qdd_cmd"], precision=2), np.array2string(y["ee_twist_cmd"][3:], precision=3),
                              f"{y['offset'][0]:.3f}", str(int(y["fault"][0])))
    console.print(table)
    console.print(f"FMUs in {build.DEFAULT_DIST}: " + ", ".join(p.name for p in sorted(build.DEFAULT_DIST.glob("*.fmu"))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
