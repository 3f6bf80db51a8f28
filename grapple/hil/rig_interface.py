"""The rig interface as both HIL processes open it: the scenario's two transports (hil.joint_bus and
hil.pose_source, from the registry in bus_adapters/transports.py), configured from the command line
before anything opens, and what they are told about the rig."""

from __future__ import annotations

import argparse
import contextlib

import numpy as np

from bus_adapters.transports import KINDS, RigFacts, transport
from grapple.spec.scenario import Scenario


def configure_transports(options: argparse.Namespace, scenario: Scenario, role: str, log=print) -> dict:
    """Each transport's settings for `role` (transports.BRIDGE or RIG), by kind; SetupError when an
    option, a key file or a config cannot serve."""
    return {kind: transport(kind, scenario.hil[kind]).configure(options, scenario.hil, role, log) for kind in KINDS}


def rig_facts(scenario: Scenario, robot, qdd_max: np.ndarray, stack: contextlib.ExitStack, log=print,
              traffic=None, clock=None) -> RigFacts:
    """What the transports are told: the [hil] table, the robot's joints and limits (`robot`: a
    plants.description.RobotDescription), the faults, the sensors' rates."""
    sensors = scenario.plant_config
    return RigFacts(hil=scenario.hil, n_joints=len(robot.arm_joints), qd_max=np.asarray(robot.qd_max, dtype=float),
                    qdd_max=np.asarray(qdd_max, dtype=float), seed=scenario.seed, faults=scenario.hil_faults,
                    sensor_rates_hz={"camera": sensors.hand_eye.rate_hz, "global_camera": sensors.global_camera.rate_hz,
                                     "tick": 1.0 / scenario.hil["control_period_s"]},
                    camera_measures_twist=sensors.hand_eye.measures_twist, stack=stack, traffic=traffic,
                    clock=clock or (lambda: None), log=log)
