"""The plants a scenario may name, and the names of the plant contract (docs/plant_fmu.md) a plant
FMU follows: what a scenario's parser checks against, without loading any plant."""

from __future__ import annotations

from plants import plant_names
from plants.readings import PLANNER_READINGS, CameraCounters

FMU_PLANT = "fmu:"  # a scenario's plant = "fmu:PATH"
KINEMATIC_FMU = "kinematic-fmu"  # the kinematic plant as Grapple's own plant FMU, found beside the planner FMU
FRAMES = ("base", "ee", "camera", "interface", "target")
FLAGS = ("vision_valid", "twist_valid", "global_valid", "grasp_confirmed")
COUNTERS = tuple(n for n in CameraCounters().__dict__ if n != "frames_in_flight")  # a plant FMU's; in flight follows
INPUTS = ("qd_cmd", "close_gripper")
MOMENTUM_OUTPUTS = ("q_true", "finger_position", *[f"{f}_{part}" for f in ("base", "target")
                                                   for part in ("position", "orientation", "velocity", "angular_velocity")])
TRUTH = ("q_true", "finger_position", "gripper_closed", "captured", "marker_in_view", *COUNTERS,
         *[f"{f}_{part}" for f in FRAMES for part in ("position", "orientation", "velocity", "angular_velocity")])
CONTRACT = (*INPUTS, *PLANNER_READINGS, *TRUTH)  # the names scenario.plant_names may map


def plant_choices() -> tuple[str, ...]:
    """The plants a scenario may name, besides fmu:PATH."""
    return (*plant_names(), KINEMATIC_FMU)
