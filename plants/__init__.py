"""Plant models behind one interface (plants.base.Plant): `kinematic`, `rig` and `space`."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from plants.base import Plant


def plant_names() -> tuple[str, ...]:
    return ("kinematic", "rig", "space")


def make_plant(name: str) -> Plant:
    """A new plant by name; reset() it with a PlantConfig before use."""
    from plants.dynamic import RigPlant, SpacePlant
    from plants.kinematic import KinematicPlant

    classes = {"kinematic": KinematicPlant, "rig": RigPlant, "space": SpacePlant}
    if name not in classes:
        raise KeyError(f"unknown plant {name!r}; choose one of {sorted(classes)}")
    return classes[name]()
