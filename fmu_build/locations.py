"""Where the FMUs' sources are and where built FMUs go; light (no CasADi), so the master uses it too.

In a source checkout FMUs go to `dist/` beside the packages. An installed package builds them on
first use into the user's cache, in a folder named after the hash of everything they are made
from, so a new version of the package never picks up an old FMU. GRAPPLE_FMU_DIR overrides both.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
from importlib import metadata
from pathlib import Path

from plants.models.catalog import cache_root, robot_files, robot_name, table_file

PACKAGES = Path(__file__).resolve().parents[1]  # the folder holding controller/, fmu_src/, plants/, ...
CHECKOUT = (PACKAGES / "pyproject.toml").is_file()  # a source tree, not site-packages
SOURCE_FOLDERS = ("controller", "plant_fmu", "fmu_src", "fmu_build", "plants/models")
SOURCE_FILES = ("plants/config.py", "plants/description.py")


def shared_folder(name: str) -> Path:
    """docs/ or the example robots of this installation: in a checkout its own folders, installed
    the wheel's share/grapple/<name> under the environment's prefix."""
    if CHECKOUT:
        return PACKAGES / {"docs": "docs", "examples": "tests/robots"}[name]
    return Path(sys.prefix) / "share" / "grapple" / name


def model_identifier(robot: str, kind: str = "planner", bus: str | None = None) -> str:
    """The FMU's model identifier (its C symbols' prefix and its file's stem, less the FMI version);
    `robot` a name or a robot reference (plants/models/catalog.py); `bus` the network FMU's bus terminal
    (FMI-LS-BUS, fmu_build/can_bus.py), None for the double interface."""
    return f"Grapple{kind.capitalize()}_{robot_name(robot)}" + (f"_{bus}" if bus else "")


def fmu_path(folder: Path, robot: str, version: int, kind: str = "planner", bus: str | None = None) -> Path:
    """An FMU's file: the planner's, or with kind="plant" the kinematic plant's; with a bus, its network FMU."""
    return Path(folder) / f"{model_identifier(robot, kind, bus)}_fmi{version}.fmu"


def fmu_cache() -> Path:
    """Where an installed package builds FMUs: a folder per sources hash inside it."""
    return cache_root() / "fmus"


def sources_digest() -> str:
    """Hash of the FMUs' sources as installed, and of the code generator and FMI tool versions."""
    h = hashlib.sha256()
    files = [p for folder in SOURCE_FOLDERS for p in sorted((PACKAGES / folder).iterdir())
             if p.is_file() and p.suffix in (".py", ".c", ".h", ".toml", ".urdf")]
    for path in files + [PACKAGES / name for name in SOURCE_FILES]:
        h.update(str(path.relative_to(PACKAGES)).encode())
        h.update(path.read_bytes())
    for package in ("casadi", "fmpy"):
        h.update(metadata.version(package).encode())
    return h.hexdigest()[:16]


def fmi_headers() -> Path:
    """fmpy's FMI headers (found without importing fmpy)."""
    return Path(importlib.util.find_spec("fmpy").origin).parent / "c-code"


def inputs_digest(spec_key: str, urdf: Path, version: int, kind: str, table: Path | None, bus: str | None = None) -> str:
    """Hash of everything one FMU is made from: the control law's and the builder's sources, the robot's
    URDF and table, the plant's sources for a plant FMU, the FMI headers and the code generator's and
    FMI tool's versions. Light (no CasADi, no fmpy import), so that a run checks it in-process."""
    h = hashlib.sha256()
    files = [*sorted((PACKAGES / "controller").glob("*.py")), *sorted((PACKAGES / "fmu_src").iterdir()),
             PACKAGES / "fmu_build" / "builder.py", urdf, *([table] if table else [])]
    if kind == "plant":
        files += [*sorted((PACKAGES / "plant_fmu").glob("*.py")), PACKAGES / "plants" / "config.py"]
    if bus:
        files += [PACKAGES / "fmu_build" / "can_bus.py", PACKAGES / "bus_adapters" / "grapple_rig_plain.dbc"]
    for path in files:
        if path.is_file():
            h.update(path.name.encode())
            h.update(path.read_bytes())
    h.update(repr((spec_key, version, kind, metadata.version("casadi"), metadata.version("fmpy"))
                  + ((bus,) if bus else ())).encode())
    h.update((fmi_headers() / f"fmi{version}Functions.h").read_bytes())
    return h.hexdigest()


def stamp_path(folder: Path, fmu: Path) -> Path:
    """Where the builder keeps the inputs digest an FMU was built from."""
    return Path(folder) / ".stamps" / f"{fmu.name}.sha256"


def built_fmu(robot: str, version: int, kind: str = "planner", folder: Path | None = None,
              bus: str | None = None) -> Path | None:
    """The FMU of a robots-table robot in `folder` (default fmu_folder()) if it was built from the
    sources as they are now; None when it must be built (missing, or its inputs changed)."""
    folder = Path(folder) if folder is not None else fmu_folder()
    path = fmu_path(folder, robot, version, kind, bus)
    stamp = stamp_path(folder, path)
    if not (path.is_file() and stamp.is_file()):
        return None
    digest = inputs_digest(robot, robot_files(robot)[0], version, kind, table_file(robot), bus)
    return path if stamp.read_text() == digest else None


def fmu_folder() -> Path:
    """Where FMUs are built and looked for by default."""
    if os.environ.get("GRAPPLE_FMU_DIR"):
        return Path(os.environ["GRAPPLE_FMU_DIR"]).expanduser()
    if CHECKOUT:
        return PACKAGES / "dist"
    return fmu_cache() / sources_digest()
