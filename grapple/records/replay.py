"""grapple replay RUN.mcap: the recorded planner FMU inputs fed to a fresh instance of the same FMU
(found by the hash the run recorded), its outputs compared with the recorded ones, step by step.

A co-simulation replays exactly: any difference is a divergence, reported with its time, variable
and both values. Exit codes: 0 identical, 1 diverged, 2 the record cannot be replayed (not MCAP,
truncated, no FMU inputs, the FMU not found), with a message saying which.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from grapple.fmi.fmu import FmuCallError, PlannerFmu, file_sha256, model_description
from grapple.records.mcap_record import FMU_STEPS_TOPIC, variable_slices

MCAP_MAGIC = b"\x89MCAP0\r\n"


class ReplayError(ValueError):
    """A record that cannot be replayed; the message says why."""


@dataclass
class Recorded:
    fmu: dict  # the `fmu` metadata: file, sha256, step_s, parameters (JSON)
    inputs: list[tuple[str, int]]
    outputs: list[tuple[str, int]]
    times: np.ndarray
    input_rows: np.ndarray
    output_rows: np.ndarray


@dataclass
class Divergence:
    step: int
    time: float
    variable: str  # name[index] where the variable is an array
    recorded: float
    replayed: float


def decoded_messages(path: Path, topics: list[str]) -> tuple[dict, list]:
    """A run record's metadata and its decoded messages on these topics, as (channel, message,
    decoded) tuples; ReplayError for a file that is not MCAP or is truncated or damaged."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such file")
    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ReplayError(f"{path}: not an MCAP file")
        f.seek(0)
        try:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            return metadata, [(channel, message, decoded)
                              for _, channel, message, decoded in reader.iter_decoded_messages(topics=topics)]
        except (McapError, EOFError, ValueError, KeyError) as exc:  # a killed write: no summary section, or cut mid-record
            raise ReplayError(f"{path}: truncated or damaged MCAP ({type(exc).__name__}: {exc}); "
                              f"{recoverable_messages(path)} messages are recoverable up to the last complete chunk") from None


def read_record(path: Path) -> Recorded:
    """The FMU inputs and outputs of a run.mcap, checked whole."""
    metadata, messages = decoded_messages(path, [FMU_STEPS_TOPIC])
    if "fmu" not in metadata or not messages:
        raise ReplayError(f"{path}: holds no planner FMU inputs and outputs ({FMU_STEPS_TOPIC} and the fmu metadata; "
                          "records made before they were added cannot be replayed)")
    variables = messages[0][0].metadata
    inputs, outputs = ([tuple(v) for v in json.loads(variables[key])] for key in ("inputs", "outputs"))

    def rows(field: str, columns: list[tuple[str, int]]) -> np.ndarray:
        return np.concatenate([np.asarray(getattr(d, field), float) for _, _, d in messages]).reshape(
            -1, sum(n for _, n in columns))

    return Recorded(metadata["fmu"], inputs, outputs, np.concatenate([np.asarray(d.times, float) for _, _, d in messages]),
                    rows("inputs", inputs), rows("outputs", outputs))


def recoverable_messages(path: Path) -> int:
    """How many messages a streaming read gets from the start of a damaged MCAP before it fails."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    count = 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                count += isinstance(record, Message)
        except Exception:  # noqa: BLE001 (the point: read until the damage, whatever it raises)
            pass
    return count


def locate_fmu(recorded: Recorded, given: Path | None, search: list[Path]) -> tuple[Path, bool]:
    """The FMU to replay on, and whether it is the recorded one (same sha256). A given FMU is used
    as it is (replaying a record on another FMU is how two builds are compared); otherwise the
    recorded path and the search folders are tried for a file with the recorded hash."""
    wanted, name = recorded.fmu["sha256"], Path(recorded.fmu["file"]).name
    if given is not None:
        if not given.is_file():
            raise ReplayError(f"--fmu {given}: no such file")
        return given, file_sha256(given) == wanted
    candidates = [Path(recorded.fmu["file"])] + [folder / name for folder in search]
    for candidate in candidates:
        if candidate.is_file() and file_sha256(candidate) == wanted:
            return candidate, True
    raise ReplayError(f"the FMU the run was recorded with ({name}, sha256 {wanted[:12]}) is not at "
                      f"{recorded.fmu['file']} nor in {', '.join(map(str, search)) or 'the FMU folder'}: give --fmu PATH")


def replay(recorded: Recorded, fmu_file: Path) -> tuple[int, Divergence | None]:
    """Feed the recorded inputs to a fresh instance; (steps replayed, the first divergence or None)."""
    if any(v.type == "Clock" for v in model_description(fmu_file).modelVariables):
        double = fmu_file.with_name(fmu_file.name.replace("_can_fmi3", "_fmi3"))
        raise ReplayError(f"{fmu_file.name} is a network FMU (FMI-LS-BUS): the record holds the inputs its bus "
                          f"terminal set as the double interface's, which replay on the double-interface planner of "
                          f"the same robot: --fmu {double}")
    h = float(recorded.fmu["step_s"])
    parameters = json.loads(recorded.fmu["parameters"])
    in_names, out_names = [n for n, _ in recorded.inputs], [n for n, _ in recorded.outputs]
    with PlannerFmu(fmu_file, instance_name="replay") as fmu:
        missing = [n for n in in_names + out_names if n not in fmu.variables]
        if missing:
            raise ReplayError(f"{fmu_file.name} has no variable {missing[0]!r} that the record holds")
        fmu.initialize(0.0, parameters)
        inputs, outputs = fmu.block(in_names), fmu.block(out_names)
        in_slices, out_slices = variable_slices(recorded.inputs), variable_slices(recorded.outputs)
        for k, (given, expected) in enumerate(zip(recorded.input_rows, recorded.output_rows, strict=True)):
            for name, part in in_slices:
                inputs.values[name][:] = given[part]
            inputs.write()
            try:
                fmu.fast_step(h)
            except FmuCallError as exc:
                raise ReplayError(f"the FMU refused step {k}: {exc}") from None
            outputs.read()
            got = np.concatenate([outputs.values[name] for name, _ in out_slices])
            differs = np.flatnonzero(~((got == expected) | (np.isnan(got) & np.isnan(expected))))
            if differs.size:
                return k + 1, _divergence(k, recorded, differs[0], expected, got)
    return len(recorded.input_rows), None


def _divergence(k: int, recorded: Recorded, column: int, expected: np.ndarray, got: np.ndarray) -> Divergence:
    name, part = next((name, part) for name, part in variable_slices(recorded.outputs) if column < part.stop)
    label = name if part.stop - part.start == 1 else f"{name}[{column - part.start + 1}]"
    t = float(recorded.times[k]) if k < len(recorded.times) else math.nan
    return Divergence(k, t, label, float(expected[column]), float(got[column]))
