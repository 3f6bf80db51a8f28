"""Plant models behind one interface (plants.base.Plant): `kinematic`, the pybullet `rig` and `space`, and
`pybullet` (the same physics for any robot, a user's included).

The plants are a registry, as python-can's interfaces are: a name, the module and class that make it
(imported only when one is made), and the robot it models (None: the scenario's robot, whichever it
is). A new plant is a module behind plants.base.Plant and one line in PLANTS; a third party's
registers an entry point in the `grapple.plants` group (`name = "package.module:Class"`; the class
may say `models_robot = "NAME"`), and every scenario, command and rehearsal can name it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from functools import cache
from importlib.metadata import entry_points
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from plants.base import Plant

ENTRY_POINT_GROUP = "grapple.plants"


@dataclass(frozen=True)
class PlantEntry:
    module: str
    cls: str
    robot: str | None = None  # the one robot it models; None: whichever the scenario names


PLANTS = {
    "kinematic": PlantEntry("plants.kinematic", "KinematicPlant"),
    "rig": PlantEntry("plants.dynamic", "RigPlant", robot="rig"),
    "space": PlantEntry("plants.dynamic", "SpacePlant", robot="space"),
    "pybullet": PlantEntry("plants.dynamic", "PybulletPlant"),
}


@cache
def registry() -> dict[str, PlantEntry]:
    """The shipped plants, then those installed packages register (entry points; a shipped name wins)."""
    found = dict(PLANTS)
    for point in entry_points(group=ENTRY_POINT_GROUP):
        if point.name not in found:
            module, _, cls = point.value.partition(":")
            robot = getattr(getattr(importlib.import_module(module), cls), "models_robot", None)
            found[point.name] = PlantEntry(module, cls, robot)
    return found


def plant_names() -> tuple[str, ...]:
    return tuple(registry())


def plant_robots() -> dict[str, str]:
    """The plants that model one robot only, with that robot."""
    return {name: entry.robot for name, entry in registry().items() if entry.robot is not None}


def make_plant(name: str) -> Plant:
    """A new plant by name; reset() it with a PlantConfig before use."""
    entry = registry().get(name)
    if entry is None:
        raise KeyError(f"unknown plant {name!r}; choose one of {sorted(registry())}")
    return getattr(importlib.import_module(entry.module), entry.cls)()
