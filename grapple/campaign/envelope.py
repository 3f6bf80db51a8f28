"""The capture envelope: every `campaigns/envelope_*.toml` sweep as a campaign, and one Markdown table
per base scenario (variation x plant: whether a capture is physically possible, captured, contacts,
HOLD without capture, aborts, time to capture, largest entry offset), then a map per
`campaigns/reach_*.toml` sweep (the target placed over a grid, each cell against the witness of
plants/reach.py), written to docs/envelope.md. `grapple envelope` regenerates it."""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import json
import multiprocessing
import statistics
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from fmpy import read_model_description

from grapple.campaign.figures import REACH_KINDS, ReachGrid, reach_heat_map
from grapple.records.run_record import FAULTS
from grapple.spec.sweep import VARIANT_KEY, RunSpec, Sweep
from plants.reach import capture_possible

GOAL_CAPTURE_RATE = 0.99  # of the runs where a capture is physically possible
GOAL_NOISE_OFFSET_RATIO = 1.5  # largest entry offset at 3x noise over the noise-free one, 6-DOF
REACH_MAPS = "envelope_maps"  # the reach maps' heat maps: this folder beside the document


@functools.cache
def _start_values(fmu: Path) -> dict[str, str]:
    return {v.name: v.start for v in read_model_description(str(fmu)).modelVariables}


def fmu_start_value(fmu: Path, name: str) -> float:
    """A scalar parameter's start value, as the FMU declares it."""
    return float(_start_values(fmu)[name])


def corridor_width(sweep: Sweep, fmu: Path) -> float:
    """The base scenario's corridor_L (its override, else the FMU's start value)."""
    return float(sweep.base.fmu_parameters().get("corridor_L", fmu_start_value(fmu, "corridor_L")))


def cell_key(sweep: Sweep, values: dict) -> tuple:
    """A sweep's cell: its value on every axis, as the campaign table holds them (seeds are no axis)."""
    return tuple(json.dumps(v) if isinstance(v := values[a.key], list | dict) else v for a in sweep.axes)


def possible_verdicts(sweep: Sweep, fmu: Path, workers: int = 1,
                      on_judged: Callable[[int, int], None] | None = None) -> dict[tuple, bool]:
    """cell_key -> whether a capture is physically possible (plants/reach.py), judged once per cell:
    seeds change noise and dropout, not where the target is or how it moves. The distinct questions
    are answered in `workers` processes (a moving target's can take seconds each);
    `on_judged(answered, questions)` is called before the first answer and after each."""
    default_speed = fmu_start_value(fmu, "v_lin_max")
    first: dict[tuple, RunSpec] = {}
    for run in sweep.runs():
        first.setdefault(cell_key(sweep, run.point), run)
    questions, asked = {}, {}  # capture_possible's arguments by key; each cell's key
    for cell, run in first.items():
        scenario = sweep.scenario(run)
        speed = float(scenario.fmu_parameters().get("v_lin_max", default_speed))
        # plants that model the same scenario share a verdict (the check reads neither the plant nor the seed)
        key = (dataclasses.replace(scenario.plant_config, seed=0, physics_step_s=0.0), scenario.duration_s, speed)
        questions.setdefault(key, (scenario.plant_config, scenario.duration_s, speed))
        asked[cell] = key
    judged = dict(zip(questions, _answers(list(questions.values()), workers, on_judged), strict=True))
    return {cell: judged[key] for cell, key in asked.items()}


def _answers(questions: list[tuple], workers: int, on_judged) -> list[bool]:
    answers: list[bool] = []

    def report() -> None:
        if on_judged is not None:
            on_judged(len(answers), len(questions))

    report()
    parallel = workers > 1 and len(questions) > 1
    # spawned, as the campaign's workers are: nothing of the parent's pybullet or FMU state is inherited
    with (ProcessPoolExecutor(min(workers, len(questions)), mp_context=multiprocessing.get_context("spawn"))
          if parallel else contextlib.nullcontext()) as pool:
        for verdict in (pool.map if parallel else map)(_capture_possible, questions):
            answers.append(verdict)
            report()
    return answers


def _capture_possible(question: tuple) -> bool:
    return capture_possible(*question)


def _cell_stats(rows: list[dict]) -> dict:
    done = [r for r in rows if r["error"] is None]
    aborts = collections.Counter(a for r in done for a in json.loads(r["aborts"] or "[]"))
    times = [r["time_to_capture_s"] for r in done if r["time_to_capture_s"] is not None]
    offsets = [r["max_offset_in_entry_m"] for r in done if r["captured"] and r["max_offset_in_entry_m"] is not None]
    # how an uncaptured run ended: its fault, or the phase it was in when the time ran out
    stops = collections.Counter(FAULTS[int(r["fault"])] if r["fault"] else f"{r['final_phase']} at time-out"
                                for r in done if not r["captured"])
    return {"n": len(rows), "captured": sum(bool(r["captured"]) for r in done),
            "contacts": sum(bool(r["contact_before_capture"]) for r in done),
            "hold_without": sum(bool(r["hold_without_capture"]) for r in done),
            "failed": len(rows) - len(done), "aborts": aborts, "stops": stops,
            "time": statistics.median(times) if times else None, "offset": max(offsets) if offsets else None}




def _noise_ratio_lines(sweep: Sweep, rows: list[dict]) -> list[str]:
    """The 6-DOF goal on noise: the largest entry offset at 3x noise against the noise-free one."""
    lines = []
    for plant in sorted({r["scenario.plant"] for r in rows}, key=lambda p: p != "kinematic"):
        free, noisy = (_cell_stats([r for r in rows if r["variant"] == v and r["scenario.plant"] == plant])["offset"]
                       for v in ("noise-free", "noise x3"))
        if free and noisy:
            ratio = noisy / free
            verdict = "met" if ratio <= GOAL_NOISE_OFFSET_RATIO else "**missed**"
            lines.append(f"- {plant}: largest entry offset {1000 * noisy:.1f} mm at 3x noise against {1000 * free:.1f} mm "
                         f"noise-free: {ratio:.2f}x (goal <= {GOAL_NOISE_OFFSET_RATIO}x: {verdict})")
    return lines + [""] if lines else []


def _offset_line(rows: list[dict], corridor: float) -> list[str]:
    """The goal on the entry: every captured run's offset below corridor_L."""
    offsets = [r["max_offset_in_entry_m"] for r in rows if r["captured"] and r["max_offset_in_entry_m"] is not None]
    if not offsets:
        return []
    verdict = "met" if max(offsets) < corridor else "**missed**"
    return [f"- Largest entry offset of a captured run: {1000 * max(offsets):.1f} mm, against corridor_L "
            f"{1000 * corridor:.0f} mm (goal: below it in every captured run: {verdict})"]


def _is_reach_sweep(sweep: Sweep) -> bool:
    """A reach sweep places the target over a grid (a map); an envelope sweep varies named variants (a table)."""
    return VARIANT_KEY not in {a.key for a in sweep.axes}


def envelope_markdown(results: list[tuple[Sweep, list[dict], dict, float]], command: str,
                      maps: str | None = None) -> str:
    """`results`: per sweep, its rows, its possible_verdicts and its corridor_L; `maps`: the folder,
    relative to the document, where write_reach_maps put each reach sweep's heat map (linked)."""
    lines = ["# The capture envelope", "",
             f"Generated by `{command}` from the sweeps `campaigns/envelope_*.toml` (each variation on the",
             "kinematic plant and on pybullet, over seeds; the seeds derive from each sweep's seed, so the",
             "table is the same on any machine up to floating point). Columns per plant: whether a capture",
             "is physically possible, runs captured, contacts before capture, runs ending in HOLD without a capture, entry aborts by",
             "reason, how the runs that did not capture ended, median time to capture, and the largest",
             "offset from the entry line during ENTER in captured runs.", "",
             "\"Possible\" is the witness of `plants/reach.py` (`capture_possible`), independent of the planner:",
             "captures flown on the kinematic plant with the true poses (the camera need only see the handle) and exact kinematics, the",
             "base free (zero momentum: it recoils and turns as the arm moves), judged by the plant's own",
             "contact and capture checks. A try moves the arm to a via configuration (none on the first, then",
             "sampled about the start: where the base ends up depends on the path), then by resolved rates to",
             "the tracking pose and down the entry line, the EE within the planner's speed bound (`v_lin_max`)",
             "and turn rate on every leg (before a moving target, two more tries hold 15 and 30 s",
             "at the tracking pose first: it may drift into reach), and closes the fingers with the handle half-way into",
             "the capture zone; it fails on a contact, on the zone reached only at a singularity, on the handle out of the",
             "hand-eye camera's view during the entry, on a stall,",
             "or at the run's duration. A capture on any try says \"yes\". The planner's reach gate",
             "shares none of it: from the estimated poses, in the FMU, it flies the rest of its own entry ahead",
             "in 8 steps of its damped least squares, the base's reaction taken at each, and asks that the",
             "arm end short of its singular stretch (docs/capture.md, OUT_OF_REACH); no contact check. Its",
             "retry goes home by one fixed loop (the stretched arm swung back, then folded), not by sampled",
             "via configurations, and only where its own flight ahead keeps the EE clear of the handle. A",
             "\"yes\" the planner does not capture is a refusal to look at.", "",
             "The reach maps at the end come from `campaigns/reach_*.toml`: the targets of experiments 3 and 4",
             "placed over a grid (lateral offset x distance, and yaw) and the space robot's target tumbling",
             "about x and z at a grid of rates, a run per cell on the kinematic-fmu plant, each cell against",
             "the witness.", ""]
    grand = collections.Counter()
    reach: list[str] = []
    for sweep, rows, verdicts, corridor in results:
        if _is_reach_sweep(sweep):
            reach += _reach_map(sweep, rows, verdicts, None if maps is None else f"{maps}/{sweep.name}.png")
            continue
        plants = sorted({r["scenario.plant"] for r in rows}, key=lambda p: p != "kinematic")
        lines += [f"## {sweep.base.name}: {sweep.description}", "",
                  "| variation | plant | possible | captured | contacts | HOLD w/o capture | aborts | not captured: ended in "
                  "| t capture (s) | max offset (mm) |", "|---|---|---|---|---|---|---|---|---|---|"]
        variants = list(dict.fromkeys(r["variant"] for r in sorted(rows, key=lambda r: r["index"])))
        for variant in variants:
            for plant in plants:
                cell = [r for r in rows if r["variant"] == variant and r["scenario.plant"] == plant]
                st = _cell_stats(cell)
                possible = verdicts[cell_key(sweep, cell[0])]
                grand.update({"runs": st["n"], "captured": st["captured"], "contacts": st["contacts"],
                              "hold_without": st["hold_without"], "failed": st["failed"],
                              "possible": st["n"] if possible else 0, "captured_possible": st["captured"] if possible else 0})
                aborts = ", ".join(f"{k} {v}" for k, v in sorted(st["aborts"].items())) or "-"
                stops = ", ".join(f"{k} {v}" for k, v in sorted(st["stops"].items())) or "-"
                if st["failed"]:
                    stops += f", {st['failed']} failed"
                time = "-" if st["time"] is None else f"{st['time']:.1f}"
                offset = "-" if st["offset"] is None else f"{1000 * st['offset']:.1f}"
                lines.append(f"| {variant} | {plant} | {'yes' if possible else 'no'} | {st['captured']}/{st['n']} | "
                             f"{st['contacts']} | {st['hold_without']} | {aborts} | {stops} | {time} | {offset} |")
        lines.append("")
        lines += _offset_line(rows, corridor) + _noise_ratio_lines(sweep, rows)
    rate = grand["captured_possible"] / grand["possible"] if grand["possible"] else 0.0
    verdict = "met" if rate >= GOAL_CAPTURE_RATE else "**missed**"
    first_section = next((i for i, line in enumerate(lines) if line.startswith("## ")), len(lines))
    lines[first_section:first_section] = [f"In all: {grand['runs']} runs, {grand['captured']} captured, {grand['contacts']} with contact "
                    f"before capture, {grand['hold_without']} in HOLD without a capture, {grand['failed']} failed. "
                    f"Where a capture is possible: {grand['captured_possible']} of {grand['possible']} captured "
                    f"({100 * rate:.1f} %; goal >= {100 * GOAL_CAPTURE_RATE:.0f} %: {verdict}).", ""]
    return "\n".join(lines + reach) + "\n"


# the heat map's letters, in bold where a cell needs a look (a refusal, a contact)
REACH_SYMBOLS = {kind: f"**{letter}**" if kind in ("refused", "contact") else letter
                 for kind, (_, letter, _) in REACH_KINDS.items()}


def _reach_grid(sweep: Sweep, rows: list[dict], verdicts: dict[tuple, bool]) -> tuple[ReachGrid, collections.Counter]:
    """A reach sweep's cells over its one or two placement axes, per plant: each cell's symbol (what its
    runs did against the witness's verdict), and the counts of the sweep's goal figures."""
    placed = [a.key for a in sweep.axes if a.key != "scenario.plant"]
    x_key, y_key = placed[0], (placed[1] if len(placed) > 1 else None)
    xs = sorted({r[x_key] for r in rows})
    ys = sorted({r[y_key] for r in rows}, reverse=True) if y_key else [None]
    counts = collections.Counter()
    symbols = {}
    for plant in sorted({r.get("scenario.plant", sweep.base.plant) for r in rows}):
        symbols[plant] = [[_reach_symbol(cell, verdicts[cell_key(sweep, cell[0])], counts)
                           for cell in ([r for r in rows if r[x_key] == x and (y_key is None or r[y_key] == y)
                                         and r.get("scenario.plant", sweep.base.plant) == plant] for x in xs)]
                          for y in ys]
    return ReachGrid(placed, x_key, y_key, xs, ys, symbols), counts


def _reach_map(sweep: Sweep, rows: list[dict], verdicts: dict[tuple, bool], image: str | None = None) -> list[str]:
    """A reach sweep's section: per plant, a map over its one or two placement axes of what the runs of
    each cell did against the witness's verdict (and its heat map, where one was drawn), and the
    sweep's goal figures."""
    grid, counts = _reach_grid(sweep, rows, verdicts)
    lines = [f"## Reach: {sweep.base.name}: {sweep.description}", "",
             f"Each cell: {REACH_SYMBOLS['captured']} every run captured, {REACH_SYMBOLS['some']} some, "
             f"{REACH_SYMBOLS['refused']} none although the witness captures (a refusal), {REACH_SYMBOLS['impossible']} "
             f"none and the witness finds no capture either, {REACH_SYMBOLS['unforeseen']} captured where the witness "
             f"found none, {REACH_SYMBOLS['contact']} a contact before capture. Base scenario: "
             + ", ".join(f"`{k}` = {_base_value(sweep, k):g}" for k in grid.placed) + ".", ""]
    if image is not None:
        lines += [f"![{sweep.name}: captured, refused and impossible cells]({image})", ""]
    for plant, cells in grid.symbols.items():
        header = f"| {plant}: {grid.y_key or ''} \\ {grid.x_key} | " + " | ".join(f"{x:.3g}" for x in grid.xs) + " |"
        lines += [header, "|---|" + "---|" * len(grid.xs)]
        for y, row in zip(grid.ys, cells, strict=True):
            lines.append(f"| {'' if y is None else f'{y:.3g}'} | " + " | ".join(REACH_SYMBOLS[c] for c in row) + " |")
        lines.append("")
    rate = counts["captured_possible"] / counts["runs_possible"] if counts["runs_possible"] else 0.0
    lines += [f"- {counts['cells']} cells, {counts['cells_possible']} possible; runs captured where possible: "
              f"{counts['captured_possible']} of {counts['runs_possible']} ({100 * rate:.1f} %; goal >= "
              f"{100 * GOAL_CAPTURE_RATE:.0f} %: {'met' if rate >= GOAL_CAPTURE_RATE else '**missed**'})",
              f"- refusals where a capture is possible: {counts['refused']} cells (goal 0: "
              f"{'met' if counts['refused'] == 0 else '**missed**'}); contacts before capture: {counts['contacts']} runs; "
              f"HOLD without a capture: {counts['hold_without']} runs", ""]
    return lines


def write_reach_maps(results: list[tuple[Sweep, list[dict], dict, float]], folder: Path) -> list[Path]:
    """A heat map per reach sweep of `results` (the envelope sweeps have none), folder/<sweep>.png."""
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for sweep, rows, verdicts, _ in results:
        if not _is_reach_sweep(sweep):
            continue
        grid, _ = _reach_grid(sweep, rows, verdicts)
        written.append(reach_heat_map(f"{sweep.base.name}: {sweep.description}", grid, folder / f"{sweep.name}.png"))
    return written


def _reach_symbol(cell: list[dict], possible: bool, counts: collections.Counter) -> str:
    st = _cell_stats(cell)
    counts.update({"cells": 1, "cells_possible": int(possible), "runs_possible": st["n"] if possible else 0,
                   "captured_possible": st["captured"] if possible else 0, "contacts": st["contacts"],
                   "hold_without": st["hold_without"]})
    if st["contacts"]:
        return "contact"
    if st["captured"] and not possible:
        return "unforeseen"
    if st["captured"]:
        return "captured" if st["captured"] == st["n"] else "some"
    if possible:
        counts["refused"] += 1
        return "refused"
    return "impossible"


def _base_value(sweep: Sweep, key: str) -> float:
    """The base scenario's value at a sweep key such as target.position[1]."""
    path, _, index = key.partition("[")
    node = sweep.base_raw
    for part in path.split("."):
        node = node[part]
    return float(node[int(index.rstrip("]"))] if index else node)


def envelope_sweeps(folder: Path, resolve) -> list[Sweep]:
    """The envelope's sweeps: envelope_*.toml (variations of a scenario), then reach_*.toml (its target
    placed over a grid: a map each)."""
    from grapple.spec.sweep import load_sweep

    return [load_sweep(path, resolve) for pattern in ("envelope_*.toml", "reach_*.toml")
            for path in sorted(folder.glob(pattern))]
