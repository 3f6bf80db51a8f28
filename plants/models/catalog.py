"""Which robots there are: the shipped table (robots.toml) and users' robot tables, by reference.

A robot reference is a shipped robot's name (`rig`), or `PATH#NAME`: the entry NAME of a user's robot
table at the absolute PATH, a TOML file with robots.toml's schema (docs/custom_robot.md). A reference
is a plain string, so it travels in a PlantConfig to campaign workers and into build commands.
User robots' URDFs are generated into the user's cache, in a folder named after the entry's content,
so every process that asks finds the same files and an edited entry never meets a stale URDF.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tomllib
from functools import cache
from pathlib import Path

from plants.models.generate import TABLE_PATH, load_table, robot_urdf, target_urdf, target_urdf_path, urdf_path

SHIPPED = tuple(load_table())
IDENTIFIER = r"[A-Za-z_][A-Za-z0-9_]*"


class RobotTableError(ValueError):
    """A user's robot table that cannot describe a robot; the message names the file and the key."""


def cache_root() -> Path:
    """The user's cache for Grapple (GRAPPLE_CACHE overrides): built and unpacked FMUs, generated URDFs,
    the compiled pair loop."""
    import platformdirs

    return Path(os.environ.get("GRAPPLE_CACHE") or platformdirs.user_cache_dir("grapple"))


def split_ref(ref: str) -> tuple[Path | None, str]:
    """(table file or None for the shipped table, robot name)."""
    if "#" not in ref:
        return None, ref
    path, name = ref.rsplit("#", 1)
    return Path(path), name


def robot_name(ref: str) -> str:
    """The robot's name: it names its FMUs (GrapplePlanner_<name>_fmi3.fmu)."""
    return split_ref(ref)[1]


def resolve_robot(text: str, relative_to: Path | None = None) -> str:
    """The reference for a scenario's `robot` value: a shipped name, or `FILE.toml` (its only entry) or
    `FILE.toml#NAME`, FILE relative to `relative_to` (a folder); RobotTableError says what is wrong."""
    if text in SHIPPED:
        return text
    file_text, _, name = text.partition("#")
    if not file_text.endswith(".toml"):
        raise RobotTableError(f"{text!r} is neither a shipped robot ({', '.join(SHIPPED)}) nor a robot table "
                              "(a .toml file, optionally with #NAME)")
    path = Path(file_text).expanduser()
    if not path.is_absolute():
        path = (relative_to or Path.cwd()) / path
    path = path.resolve()
    if not path.is_file():
        raise RobotTableError(f"{text!r}: no robot table at {path}")
    table = _read_table(path, path.stat().st_mtime_ns)
    if not name:
        if len(table) != 1:
            raise RobotTableError(f"{path.name} holds {len(table)} robots ({', '.join(table)}): name one as "
                                  f"{file_text}#NAME")
        name = next(iter(table))
    if name not in table:
        raise RobotTableError(f"{path.name} has no robot {name!r} (it has {', '.join(table) or 'none'})")
    ref = f"{path}#{name}"
    robot_entry(ref)  # validated now, so a bad table fails where it is named
    return ref


def robot_entry(ref: str) -> dict:
    """The robot's table entry (validated, for a user's table)."""
    path, name = split_ref(ref)
    if path is None:
        table = load_table()
        if name not in table:
            raise KeyError(f"unknown robot {name!r}; robots.toml has {sorted(table)}")
        return table[name]
    return _user_entry(path, name, path.stat().st_mtime_ns)


def table_file(ref: str) -> Path:
    """The table the robot comes from."""
    path, _ = split_ref(ref)
    return TABLE_PATH if path is None else path


def robot_files(ref: str) -> tuple[Path, Path]:
    """The robot's URDF and its target's URDF."""
    path, name = split_ref(ref)
    if path is None:
        return urdf_path(name), target_urdf_path(name)
    entry = robot_entry(ref)
    digest = hashlib.sha256(json.dumps([name, entry], sort_keys=True).encode()).hexdigest()[:16]
    folder = cache_root() / "robots" / digest
    files = {folder / f"{name}_robot.urdf": robot_urdf(f"{name}_robot", entry),
             folder / f"{name}_target.urdf": target_urdf(f"{name}_target", entry["target"])}
    for file, text in files.items():
        if not file.is_file() or file.read_text() != text:
            folder.mkdir(parents=True, exist_ok=True)
            staged = file.with_name(f".{file.name}.{os.getpid()}")
            staged.write_text(text)
            os.replace(staged, file)  # atomic: a worker reading it never sees half a file
    return tuple(files)


# ---------------------------------------------------------------- validating a user's table
@cache
def _read_table(path: Path, mtime_ns: int) -> dict:
    try:
        with open(path, "rb") as f:
            table = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise RobotTableError(f"{path.name}: not valid TOML: {exc}") from None
    for name, entry in table.items():
        if not isinstance(entry, dict):
            raise RobotTableError(f"{path.name}: {name}: must be a table (a robot), got {entry!r}")
    return table


@cache
def _user_entry(path: Path, name: str, mtime_ns: int) -> dict:
    entry = _read_table(path, mtime_ns)[name]
    problems = entry_problems(name, entry)
    if problems:
        raise RobotTableError(f"{path.name}: " + "; ".join(problems))
    return entry


_POSITIVE, _NUMBER, _VEC3, _TEXT = "positive", "number", "vec3", "text"
_SCHEMA = {
    "description": _TEXT, "base_joint": ("planar", "free-flyer"), "ee_frame": _TEXT, "camera_frame": _TEXT,
    "base": {"mass": _POSITIVE, "size": _VEC3},
    "arm_mount": _VEC3,
    "end_effector": {"mass": _POSITIVE, "palm_size": _VEC3, "finger_length": _POSITIVE,
                     "finger_thickness": _POSITIVE, "finger_gap": _POSITIVE, "groove_depth": _POSITIVE},
    "camera": {"position": _VEC3, "fov_deg": _POSITIVE, "toe_in_deg": _NUMBER},
    "target": {"description": _TEXT, "base_joint": ("planar", "free-flyer"), "mass": _POSITIVE, "size": _VEC3,
               "interface_frame": _TEXT,
               "handle": {"radius": _POSITIVE, "length": _POSITIVE, "stalk_length": _POSITIVE,
                          "stalk_radius": _POSITIVE},
               "marker": {"radius": _POSITIVE, "spread": _POSITIVE}},
    "planner": {"tracking_offset": _POSITIVE, "capture_offset": _POSITIVE, "corridor_L": _POSITIVE,
                "capture_radius": _POSITIVE},
    "joints": None, "initial_q": None,  # checked by entry_problems
}
_JOINT = {"name": _TEXT, "axis": _VEC3, "length": _POSITIVE, "mass": _POSITIVE, "radius": _POSITIVE,
          "lower": _NUMBER, "upper": _NUMBER, "velocity": _POSITIVE, "acceleration": _POSITIVE, "effort": _POSITIVE}


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _value_problem(kind, value) -> str | None:
    if kind == _TEXT:
        return None if isinstance(value, str) else f"must be a string, got {value!r}"
    if isinstance(kind, tuple):
        return None if value in kind else f"must be one of {', '.join(map(repr, kind))}, got {value!r}"
    if kind == _VEC3:
        ok = isinstance(value, list) and len(value) == 3 and all(map(_is_number, value))
        return None if ok else f"must be an array of 3 finite numbers, got {value!r}"
    if not _is_number(value):
        return f"must be a finite number, got {value!r}"
    if kind == _POSITIVE and not value > 0:
        return f"must be positive, got {value!r}"
    return None


def _table_problems(where: str, schema: dict, table) -> list[str]:
    if not isinstance(table, dict):
        return [f"{where}: must be a table, got {table!r}"]
    problems = [f"{where}.{key}: unknown key (known: {', '.join(schema)})" for key in table if key not in schema]
    for key, kind in schema.items():
        if key not in table:
            problems.append(f"{where}.{key}: missing")
        elif kind is None:
            continue
        elif isinstance(kind, dict):
            problems += _table_problems(f"{where}.{key}", kind, table[key])
        elif (problem := _value_problem(kind, table[key])) is not None:
            problems.append(f"{where}.{key}: {problem}")
    return problems


def entry_problems(name: str, entry: dict) -> list[str]:
    """Every problem of a user's robot entry, each naming its key; empty when it describes a robot."""
    problems = []  # the name's problems with, not instead of, the entry's: one pass names them all
    if not re.fullmatch(IDENTIFIER, name):
        problems.append(f"{name}: the robot's name must be a C identifier (it names the FMU's C symbols)")
    if name in SHIPPED:
        problems.append(f"{name}: a shipped robot has this name; choose another")
    problems += _table_problems(name, _SCHEMA, entry)
    joints = entry.get("joints")
    if not isinstance(joints, list) or not joints:
        problems.append(f"{name}.joints: must be a non-empty array of joint tables, got {joints!r}")
        joints = []
    for i, joint in enumerate(joints):
        where = f"{name}.joints[{i}]"
        problems += _table_problems(where, _JOINT, joint)
        if isinstance(joint, dict) and _is_number(joint.get("lower")) and _is_number(joint.get("upper")) \
                and not joint["lower"] < joint["upper"]:
            problems.append(f"{where}.upper: must exceed lower ({joint['lower']}), got {joint['upper']}")
        if isinstance(joint, dict) and isinstance(joint.get("name"), str) and not re.fullmatch(IDENTIFIER, joint["name"]):
            problems.append(f"{where}.name: must be an identifier, got {joint['name']!r}")
    names = [j.get("name") for j in joints if isinstance(j, dict)]
    if len(set(names)) != len(names):
        problems.append(f"{name}.joints: joint names repeat: {names}")
    q0 = entry.get("initial_q")
    if not (isinstance(q0, list) and len(q0) == len(joints) and all(map(_is_number, q0))):
        problems.append(f"{name}.initial_q: must be {len(joints)} finite angles (one per joint), got {q0!r}")
    camera = entry.get("camera")
    if isinstance(camera, dict) and _is_number(camera.get("fov_deg")) and not 1 <= camera["fov_deg"] <= 179:
        problems.append(f"{name}.camera.fov_deg: must be within [1, 179], got {camera['fov_deg']}")
    return problems
