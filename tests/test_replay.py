"""grapple replay: a run.mcap holds every planner FMU input and output; fed to a fresh instance of the
same FMU, the recorded inputs give the recorded outputs exactly (both master loops); a changed
record is caught at its first divergence; records that cannot be replayed say why (exit 2)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from grapple.cli.main import main as cli_main
from grapple.cosim.master import CoSimulation
from grapple.records.mcap_record import FMU_STEPS_TOPIC, write_mcap
from grapple.records.replay import ReplayError, locate_fmu, read_record, recoverable_messages, replay
from grapple.records.run_folder import write_run
from grapple.spec.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def records(fmus, plant_fmus, tmp_path_factory):
    """run.mcap of exp. 4 on the Python kinematic plant (the step-by-step loop) and on the plant FMU
    (the compiled pair loop), 12 s each."""
    out = {}
    base = tmp_path_factory.mktemp("records")
    for label, plant in (("stepped", "kinematic"), ("compiled", f"fmu:{plant_fmus[('rig', 3)]}")):
        scenario = load_scenario(ROOT / "hil_scenarios" / "paper_exp4_moving_target.toml").with_overrides(plant=plant)
        scenario = dataclasses.replace(scenario, duration_s=12.0)
        with CoSimulation(scenario, fmus[("rig", 3)]) as cosim:
            record = cosim.run()
        write_run(record, base / label, figures=False)
        out[label] = (base / label / "run.mcap", record)
    return out


def _without_fmu_steps(path: Path, copy: Path) -> Path:
    """A copy of a run.mcap with every topic but /fmu/steps, and no metadata (as a tool that keeps only
    the standard topics leaves it)."""
    with open(path, "rb") as source, open(copy, "wb") as target:
        writer = Writer(target)
        writer.start(profile="ros2")
        schemas, channels = {}, {}
        for schema, channel, message in make_reader(source).iter_messages():
            if channel.topic == FMU_STEPS_TOPIC:
                continue
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schemas[schema.id],
                                                               channel.metadata)
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    return copy


@pytest.mark.parametrize("label", ["stepped", "compiled"])
def test_a_cosimulation_record_replays_exactly(records, label):
    path, record = records[label]
    recorded = read_record(path)
    assert len(recorded.input_rows) == len(record.steps) == 600
    assert np.array_equal(recorded.input_rows, record.fmu_io.input_rows)
    fmu, same = locate_fmu(recorded, None, [])
    assert same and fmu == Path(record.fmu_io.fmu_file)
    steps, divergence = replay(recorded, fmu)
    assert steps == 600 and divergence is None
    assert cli_main(["replay", str(path)]) == 0


def test_a_changed_output_is_the_first_divergence(records, tmp_path):
    path, record = records["stepped"]
    rows = record.fmu_io.output_rows.copy()
    names = [n for n, _ in record.fmu_io.outputs]
    column = sum(size for n, size in record.fmu_io.outputs[: names.index("qd_cmd")]) + 1  # qd_cmd[2]
    rows[321, column] += 1e-12
    tampered = dataclasses.replace(record, fmu_io=dataclasses.replace(record.fmu_io, output_rows=rows))
    copy = write_mcap(tmp_path / "run.mcap", tampered)
    steps, divergence = replay(read_record(copy), Path(record.fmu_io.fmu_file))
    assert steps == 322 and divergence.step == 321 and divergence.variable == "qd_cmd[2]"
    assert divergence.time == pytest.approx(321 * 0.02) and divergence.recorded - divergence.replayed == pytest.approx(1e-12)
    assert cli_main(["replay", str(copy)]) == 1


def test_records_that_cannot_be_replayed_say_why(records, tmp_path, fmus):
    path, record = records["stepped"]
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording")
    with pytest.raises(ReplayError, match="not an MCAP file"):
        read_record(text)
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 3 // 4])  # a write killed three quarters of the way
    with pytest.raises(ReplayError, match=r"truncated or damaged MCAP.*recoverable up to the last complete chunk"):
        read_record(cut)
    assert 0 < recoverable_messages(cut) < recoverable_messages(path)
    old = _without_fmu_steps(path, tmp_path / "old.mcap")
    with pytest.raises(ReplayError, match="holds no planner FMU inputs"):
        read_record(old)
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    fmu = Path(shutil.copy(record.fmu_io.fmu_file, moved))
    gone = write_mcap(tmp_path / "gone.mcap", dataclasses.replace(
        record, fmu_io=dataclasses.replace(record.fmu_io, fmu_file=str(tmp_path / "deleted" / fmu.name))))
    with pytest.raises(ReplayError, match="is not at .*give --fmu PATH"):
        locate_fmu(read_record(gone), None, [tmp_path])
    assert locate_fmu(read_record(gone), None, [moved]) == (fmu, True)  # found by its hash in a search folder
    other, same = locate_fmu(read_record(gone), fmus[("rig", 2)], [])
    assert not same  # another FMU is taken when given, and said to be another
    for bad in (text, cut, old):
        assert cli_main(["replay", str(bad)]) == 2
