"""Sweep files (TOML): a base scenario, axes over any scenario key, a design and seeds per point.

    [sweep]
    name = "pose_vs_velocity_rig"
    base = "paper_exp4_moving_target"     # a name in hil_scenarios/, or a path relative to this file
    design = "grid"                        # grid | sobol | lhs
    seeds_per_point = 3

    [[axes]]
    key = "controller.mode"                # any scenario key by its dotted path
    values = ["pose_only", "velocity_feedback"]

    [[axes]]
    key = "target.linear_velocity[1]"      # one element of a vector key
    range = [0.0, 0.02]
    count = 5                              # grid: that many values, ends included

An axis with `key = "variant"` bundles several keys per value: each value is a table with a `name`
and dotted keys, e.g. `{ name = "noise x10", "sensors.hand_eye.position_noise_m" = 0.005 }`; the
table's column is the name.

Every run is held to the base scenario's `[expect]` (a run that misses it makes the campaign exit 1),
unless the sweep has an `[expect]` table of its own, which replaces the base's for every run (the
scenario schema's keys): a campaign meant to show where planning stops capturing holds its cells to
what must hold everywhere, e.g. `[expect]` `contact_before_capture = false`, and says so in report.md.

How axes combine: a grid crosses every axis (a `range` axis needs `count`); a sampled design
(`sobol`, `lhs`: scipy.stats.qmc) draws `samples` points over the `range` axes together and crosses
them with the `values` axes. Each run's seed comes from the campaign seed and the run's index
(numpy's SeedSequence), so the table is the same wherever and in whatever order runs ran.
Validated like scenarios: the message names the bad key and why. `python -m grapple.spec.sweep` prints
this schema as Markdown (docs/sweeps.md; a test checks it is current).
"""

from __future__ import annotations

import copy
import difflib
import itertools
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from grapple.spec.scenario import ANY_ROBOT_PLANTS, SCHEMA, VEC3, VECN, Key, Scenario, ScenarioError, check_table, parse_scenario, read_toml

DESIGNS = ("grid", "sobol", "lhs")
SWEEP_SCHEMA: dict[str, Key] = {
    "name": Key(str, required=True, doc="Short name, used for the campaign folder"),
    "description": Key(str, "", doc="What the campaign asks"),
    "base": Key(str, required=True, doc="Base scenario: a name in hil_scenarios/, or a path relative to the sweep file"),
    "seed": Key(int, 0, minimum=0, doc="Campaign seed: every run's seed derives from it and the run's index"),
    "seeds_per_point": Key(int, 1, minimum=1, doc="Runs per design point, each with its own seed"),
    "design": Key(("enum", DESIGNS), "grid", doc="grid (every combination) or a sampled design: sobol, lhs"),
    "samples": Key(int, 16, minimum=1, doc="Sampled designs: points drawn over the range axes"),
    "retries": Key(int, 2, minimum=0, doc="How often a run whose worker died is tried again before it counts as failed"),
}
AXIS_SCHEMA: dict[str, Key] = {
    "key": Key(str, required=True, doc="Scenario key by dotted path (`target.position[0]` for one element of a vector)"),
    "values": Key(list, None, doc="The values, listed"),
    "range": Key(VECN, None, doc="[low, high]: a grid takes `count` values from it, a sampled design draws from it"),
    "count": Key(int, None, minimum=1, doc="Grid values from `range`, ends included"),
    "scale": Key(("enum", ("linear", "log")), "linear", doc="Spacing of the values drawn from `range`"),
}
_INDEXED = re.compile(r"^(?P<path>[a-z_.]+?)(\[(?P<index>\d+)\])?$")
SEED_KEY = "scenario.seed"
VARIANT_KEY = "variant"


@dataclass(frozen=True)
class Axis:
    key: str
    values: tuple | None  # listed values, or None for a range axis
    low: float | None = None
    high: float | None = None
    count: int | None = None
    scale: str = "linear"

    def grid(self) -> tuple:
        if self.key == VARIANT_KEY:
            return tuple(v["name"] for v in self.values)
        if self.values is not None:
            return self.values
        return tuple(float(v) for v in self._spread(np.linspace(0.0, 1.0, self.count)))

    def bundle(self, name: str) -> dict:
        """The keys a variant sets."""
        return {k: v for k, v in next(v for v in self.values if v["name"] == name).items() if k != "name"}

    def _spread(self, unit: np.ndarray) -> np.ndarray:
        if self.scale == "log":
            return np.exp(np.log(self.low) + unit * (np.log(self.high) - np.log(self.low)))
        return self.low + unit * (self.high - self.low)


@dataclass(frozen=True)
class RunSpec:
    """One run of a campaign: its index, its design point (key -> value) and its seed."""

    index: int
    point: dict
    replicate: int
    seed: int


@dataclass
class Sweep:
    path: Path | None
    name: str
    description: str
    base_path: Path
    base_raw: dict
    base: Scenario
    campaign_seed: int
    seeds_per_point: int
    design: str
    samples: int
    retries: int
    axes: list[Axis] = field(default_factory=list)
    expect_from: str = "base"  # whose [expect] every run is held to: the base scenario's, or the sweep's own

    def held_to(self) -> str:
        """What every run is held to, in words (report.md, the console)."""
        expect = self.base.expect
        given = ", ".join(f"{k} = {str(v).lower() if isinstance(v, bool) else v}" for k, v in expect.items()) or "nothing"
        return f"{given} (the {'sweep' if self.expect_from == 'sweep' else 'base scenario'}'s [expect])"

    def run_count(self) -> int:
        """How many runs the design makes (without listing them)."""
        listed = [a for a in self.axes if a.values is not None or self.design == "grid"]
        per_grid = math.prod(len(a.grid()) for a in listed)
        drawn = len(listed) < len(self.axes)
        return per_grid * (self.samples if drawn else 1) * self.seeds_per_point

    def points(self) -> list[dict]:
        """Design points in a fixed order."""
        listed = [a for a in self.axes if a.values is not None or self.design == "grid"]
        drawn = [a for a in self.axes if a not in listed]
        grids = list(itertools.product(*[a.grid() for a in listed])) if listed else [()]
        if drawn:
            from scipy.stats import qmc

            engine = (qmc.Sobol(len(drawn), scramble=True, seed=self.campaign_seed) if self.design == "sobol"
                      else qmc.LatinHypercube(len(drawn), seed=self.campaign_seed))
            unit = engine.random(self.samples)
            samples = [tuple(float(a._spread(unit[i, j])) for j, a in enumerate(drawn)) for i in range(self.samples)]
        else:
            samples = [()]
        return [dict(zip([a.key for a in listed], g, strict=True)) | dict(zip([a.key for a in drawn], s, strict=True))
                for g in grids for s in samples]

    def runs(self) -> list[RunSpec]:
        out = []
        for p, point in enumerate(self.points()):
            for r in range(self.seeds_per_point):
                index = p * self.seeds_per_point + r
                out.append(RunSpec(index, point, r, run_seed(self.campaign_seed, index)))
        return out

    def scenario(self, run: RunSpec) -> Scenario:
        overrides = dict(run.point)
        if VARIANT_KEY in overrides:
            variant = next(a for a in self.axes if a.key == VARIANT_KEY)
            overrides |= variant.bundle(overrides.pop(VARIANT_KEY))
        raw = apply_overrides(self.base_raw, overrides, self.base.robot)
        raw["scenario"]["seed"] = run.seed
        return parse_scenario(raw, self.base_path)


def run_seed(campaign_seed: int, index: int) -> int:
    """The seed of run `index`: independent of workers, order and machine."""
    return int(np.random.SeedSequence([campaign_seed, index]).generate_state(1)[0] & 0x7FFFFFFF)


def _key_spec(key: str) -> tuple[list[str], int | None, Key | None]:
    """(path parts, vector index, schema Key) of a dotted sweep key; ScenarioError if it names nothing."""
    if key == VARIANT_KEY:
        return [key], None, None
    m = _INDEXED.match(key)
    if not m:
        raise ScenarioError(f"not a dotted scenario key: {key!r}")
    parts, index = m["path"].split("."), (int(m["index"]) if m["index"] is not None else None)
    if parts[:2] == ["controller", "parameters"] and len(parts) == 3:
        return parts, index, None  # an FMU parameter: checked against the FMU when the campaign starts
    if key == SEED_KEY:
        raise ScenarioError(f"{key}: seeds come from [sweep] seed and seeds_per_point, not from an axis")
    section, name = ".".join(parts[:-1]), parts[-1]
    if section not in SCHEMA or section == "faults[]":
        near = difflib.get_close_matches(section, [s for s in SCHEMA if s != "faults[]"], n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise ScenarioError(f"{key}: no scenario table [{section}]{hint}")
    if name not in SCHEMA[section]:
        near = difflib.get_close_matches(name, list(SCHEMA[section]), n=1)
        hint = f"; did you mean {section}.{near[0]!r}?" if near else f"; [{section}] has {', '.join(SCHEMA[section])}"
        raise ScenarioError(f"{key}: no such key{hint}")
    spec = SCHEMA[section][name]
    if index is not None and spec.kind not in (VEC3, VECN):
        raise ScenarioError(f"{key}: [{index}] indexes a vector, but {section}.{name} is not one")
    if index is not None and spec.kind is VEC3 and index > 2:
        raise ScenarioError(f"{key}: index {index} is past the 3 elements of {section}.{name}")
    return parts, index, spec


def apply_overrides(raw: dict, overrides: dict, base_robot: str) -> dict:
    """A copy of a scenario's raw TOML with dotted keys set (vector elements by index)."""
    out = copy.deepcopy(raw)
    for key, value in overrides.items():
        parts, index, spec = _key_spec(key)
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        if index is None:
            node[parts[-1]] = value
        else:
            current = node.get(parts[-1])
            if current is None:
                current = list(spec.default) if spec is not None and spec.default is not None else [0.0] * (index + 1)
            current = list(current)
            if index >= len(current):
                raise ScenarioError(f"{key}: index {index} is past the {len(current)} elements of the base scenario")
            current[index] = value
            node[parts[-1]] = current
    scenario = out.setdefault("scenario", {})
    if scenario.get("plant") in ANY_ROBOT_PLANTS and "robot" not in scenario:
        scenario["robot"] = base_robot  # the kinematic plants model the base scenario's robot
    return out


def _check_variants(where: str, values: list) -> None:
    names = []
    for j, variant in enumerate(values):
        if not isinstance(variant, dict) or not isinstance(variant.get("name"), str):
            raise ScenarioError(f"{where}.values[{j}]: a variant is a table with a name and dotted keys, got {variant!r}")
        names.append(variant["name"])
        for dotted in variant:
            if dotted != "name":
                try:
                    _key_spec(dotted)
                except ScenarioError as exc:
                    raise ScenarioError(f"{where}.values[{j}] ({variant['name']}): {exc}") from None
    if len(set(names)) != len(names):
        raise ScenarioError(f"{where}.values: variant names must differ, got {names}")


def _check_axis(i: int, raw: Any) -> Axis:
    where = f"axes[{i}]"
    table = check_table(where, raw, AXIS_SCHEMA)
    key = table["key"]
    try:
        _key_spec(key)
    except ScenarioError as exc:
        raise ScenarioError(f"{where}.key: {exc}") from None
    if (table["values"] is None) == (table["range"] is None):
        raise ScenarioError(f"{where}: give either values or range (axis {key})")
    if table["values"] is not None:
        if not table["values"]:
            raise ScenarioError(f"{where}.values: an empty axis (axis {key})")
        if key == VARIANT_KEY:
            _check_variants(where, table["values"])
        return Axis(key, tuple(table["values"]))
    rng = table["range"]
    if len(rng) != 2 or not rng[0] < rng[1]:
        raise ScenarioError(f"{where}.range: must be [low, high] with low < high, got {list(rng)}")
    if table["scale"] == "log" and rng[0] <= 0:
        raise ScenarioError(f"{where}.range: a log scale needs low > 0, got {rng[0]:g}")
    return Axis(key, None, rng[0], rng[1], table["count"], table["scale"])


def parse_sweep(raw: dict, path: Path | None, resolve) -> Sweep:
    """Validate a sweep; `resolve(name, relative_to)` finds the base scenario file."""
    label = f"{path.name}: " if path else ""
    try:
        unknown = set(raw) - {"sweep", "axes", "expect"}
        if unknown:
            raise ScenarioError(f"[{sorted(unknown)[0]}]: unknown table; a sweep has [sweep], [[axes]] and [expect]")
        meta = check_table("sweep", raw.get("sweep", {}), SWEEP_SCHEMA)
        axes_raw = raw.get("axes", [])
        if not isinstance(axes_raw, list):
            raise ScenarioError("axes: must be an array of tables ([[axes]])")
        axes = [_check_axis(i, a) for i, a in enumerate(axes_raw)]
        keys = [a.key for a in axes]
        if len(set(keys)) != len(keys):
            raise ScenarioError(f"axes: {next(k for k in keys if keys.count(k) > 1)} is swept twice")
        if meta["design"] == "grid":
            for i, a in enumerate(axes):
                if a.values is None and a.count is None:
                    raise ScenarioError(f"axes[{i}].count: a grid over a range needs a count (axis {a.key})")
        base_path = resolve(meta["base"], path.parent if path else Path.cwd())
        if not base_path.is_file():
            raise ScenarioError(f"sweep.base: no scenario {meta['base']!r}")
        base_raw = read_toml(base_path)  # a base that is not TOML is named by the error
        if "expect" in raw:  # the sweep's own [expect] holds every run to it, in place of the base's
            base_raw = {**base_raw, "expect": raw["expect"]}
        base = parse_scenario(base_raw, base_path)
    except ScenarioError as exc:
        raise ScenarioError(f"{label}{exc}") from None
    sweep = Sweep(path, meta["name"], meta["description"], base_path, base_raw, base, meta["seed"],
                  meta["seeds_per_point"], meta["design"], meta["samples"], meta["retries"], axes,
                  "sweep" if "expect" in raw else "base")
    for axis in axes:  # every value of every axis must make a valid scenario before anything runs
        for value in axis.grid() if axis.values is not None else (axis.low, axis.high):
            try:
                sweep.scenario(RunSpec(0, {axis.key: value}, 0, 0))
            except ScenarioError as exc:
                raise ScenarioError(f"{label}axis {axis.key} = {value!r}: {exc}") from None
    return sweep


def load_sweep(path: Path, resolve) -> Sweep:
    return parse_sweep(read_toml(path, "sweep"), path, resolve)


def is_sweep_file(path: Path) -> bool:
    """A TOML file with a [sweep] table (else it is a scenario)."""
    try:
        return "sweep" in read_toml(path)
    except ScenarioError:
        return False


def schema_markdown() -> str:
    from grapple.spec.scenario import _type_name

    lines = ["# Sweep files", "", "Generated by `python -m grapple.spec.sweep > docs/sweeps.md` from `grapple/spec/sweep.py`.", "",
             *[line[4:] if line.startswith("    ") else line for line in (__doc__ or "").strip().splitlines()], ""]
    for title, schema in (("[sweep]", SWEEP_SCHEMA), ("[[axes]] (array of tables)", AXIS_SCHEMA)):
        lines += [f"## {title}", "", "| key | type | default | meaning |", "|---|---|---|---|"]
        for name, key in schema.items():
            default = "required" if key.required else ("—" if key.default is None else f"`{key.default}`")
            kind = "array" if key.kind is list else _type_name(key.kind)
            if key.minimum is not None:
                kind += f" (>= {key.minimum:g})"
            lines.append(f"| `{name}` | {kind} | {default} | {key.doc} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    print(schema_markdown())
