"""Plant models behind one interface (plants.base.Plant): `kinematic`, the pybullet `rig` and `space`, and
`pybullet` (the same physics for any robot, a user's included)."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from plants.base import Plant


def plant_names() -> tuple[str, ...]:
    return ("kinematic", "rig", "space", "pybullet")


def make_plant(name: str) -> Plant:
    """A new plant by name; reset() it with a PlantConfig before use."""
    from plants.dynamic import PybulletPlant, RigPlant, SpacePlant
    from plants.kinematic import KinematicPlant

    classes = {"kinematic": KinematicPlant, "rig": RigPlant, "space": SpacePlant, "pybullet": PybulletPlant}
    if name not in classes:
        raise KeyError(f"unknown plant {name!r}; choose one of {sorted(classes)}")
    return classes[name]()
