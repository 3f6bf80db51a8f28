"""FMI-LS-BUS: the CAN operations against the layered standard's byte layouts, Grapple's network FMUs
(the planner and the plant with the rig's CAN bus terminal, `build.py --bus can`) against its schemas
and its clock rules, and runs over the bus in the master: the same capture as the double interface,
and the same safe stops as HIL when frames are lost, corrupted or a drive falls silent."""

from __future__ import annotations

import os
import struct
import zipfile
from pathlib import Path

import fmpy
import fmpy.validation
import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from lxml import etree

from bus_adapters.dbc import database
from fmu_build import builder as build
from fmu_build import can_bus
from grapple.cosim.master import CoSimulation, run_and_write
from grapple.fmi import ls_bus
from grapple.fmi.fmu import PlannerFmu
from grapple.records.replay import ReplayError, read_record, replay
from grapple.spec.scenario import ScenarioError, load_scenario, parse_scenario
from tests.system_tools import require_file

ROOT = Path(__file__).resolve().parents[1]
FMPY_SCHEMAS = Path(fmpy.__file__).parent / "schema" / "fmi3"


# ---------------------------------------------------------------- the operations, byte for byte
# Each operation as the standard's tables lay it out (section 4.4.1 "Operations"; little-endian, packed:
# OP code 4 bytes, total length 4 bytes, then the arguments), written here with struct, not with the codec.
LAYOUTS = [
    (ls_bus.transmit(0x181, bytes(range(8))), struct.pack("<IIIBBH", 0x10, 24, 0x181, 0, 0, 8) + bytes(range(8))),
    (ls_bus.transmit(0x1ABCDEF, b"\x01\x02", extended=True), struct.pack("<IIIBBH", 0x10, 18, 0x1ABCDEF, 1, 0, 2) + b"\x01\x02"),
    (ls_bus.transmit(0x120, b"", remote=True), struct.pack("<IIIBBH", 0x10, 16, 0x120, 0, 1, 0)),
    (ls_bus.Operation(ls_bus.CANFD_TRANSMIT, id=0x7FF, brs=1, esi=1, data=bytes(12)),
     struct.pack("<IIIBBBH", 0x11, 29, 0x7FF, 0, 1, 1, 12) + bytes(12)),
    (ls_bus.Operation(ls_bus.CANXL_TRANSMIT, id=0x12, ide=0, sec=1, sdt=3, vcid=9, af=0xA1B2C3D4, data=b"xyz"),
     struct.pack("<IIIBBBBIH", 0x12, 25, 0x12, 0, 1, 3, 9, 0xA1B2C3D4, 3) + b"xyz"),
    (ls_bus.Operation(ls_bus.CONFIRM, id=0x101), struct.pack("<III", 0x20, 12, 0x101)),
    (ls_bus.Operation(ls_bus.ARBITRATION_LOST, id=0x102), struct.pack("<III", 0x30, 12, 0x102)),
    (ls_bus.Operation(ls_bus.BUS_ERROR, id=0x103, error_code=4, error_flag=1, is_sender=1),
     struct.pack("<IIIBBB", 0x31, 15, 0x103, 4, 1, 1)),
    (ls_bus.Operation(ls_bus.CONFIGURATION, parameter=ls_bus.CAN_BAUDRATE, value=500_000),
     struct.pack("<IIBI", 0x40, 13, 1, 500_000)),
    (ls_bus.Operation(ls_bus.CONFIGURATION, parameter=ls_bus.CANFD_BAUDRATE, value=2_000_000),
     struct.pack("<IIBI", 0x40, 13, 2, 2_000_000)),
    (ls_bus.Operation(ls_bus.CONFIGURATION, parameter=ls_bus.ARBITRATION_LOST_BEHAVIOR, value=ls_bus.DISCARD_AND_NOTIFY),
     struct.pack("<IIBB", 0x40, 10, 4, 2)),
    (ls_bus.Operation(ls_bus.STATUS, status=ls_bus.BUS_OFF), struct.pack("<IIB", 0x41, 9, 3)),
    (ls_bus.Operation(ls_bus.WAKEUP), struct.pack("<II", 0x42, 8)),
    (ls_bus.Operation(ls_bus.FORMAT_ERROR, data=b"\x10\x00"), struct.pack("<IIH", 0x01, 12, 2) + b"\x10\x00"),
]


@pytest.mark.parametrize("operation, layout", LAYOUTS, ids=[f"{o.name}-{i}" for i, (o, _) in enumerate(LAYOUTS)])
def test_every_operation_is_written_and_read_as_the_standard_lays_it_out(operation, layout):
    assert ls_bus.encode([operation]) == layout
    assert ls_bus.decode(layout) == [operation]


def test_a_buffer_of_operations_is_read_in_order():
    operations = [o for o, _ in LAYOUTS]
    data = ls_bus.encode(operations)
    assert data == b"".join(layout for _, layout in LAYOUTS)
    assert ls_bus.decode(data) == operations


@pytest.mark.parametrize("bad, refused", [
    (struct.pack("<IIIBBH", 0x10, 25, 0x181, 0, 0, 9) + bytes(9), "a classic CAN frame of 9 bytes"),
    (struct.pack("<IIIBBH", 0x10, 24, 0x181, 2, 0, 8) + bytes(8), "Ide neither TRUE nor FALSE"),
    (struct.pack("<IIIBBH", 0x10, 23, 0x181, 0, 0, 8) + bytes(7), "a length that disagrees with the data length"),
    (struct.pack("<IIIBBBH", 0x11, 26, 0x181, 0, 0, 0, 9) + bytes(9), "a CAN FD data length FD does not have"),
    (struct.pack("<IIIBBB", 0x31, 15, 0x103, 7, 1, 0), "a bus error code beyond 6"),
    (struct.pack("<IIB", 0x41, 9, 4), "a status kind beyond BUS_OFF"),
    (struct.pack("<IIBB", 0x40, 10, 4, 3), "an arbitration-lost behaviour beyond DISCARD_AND_NOTIFY"),
    (struct.pack("<IIBB", 0x40, 10, 9, 0), "a configuration parameter the standard does not define"),
    (struct.pack("<III", 0x20, 13, 0x101) + b"\x00", "a Confirm one byte too long"),
])
def test_a_malformed_operation_is_answered_with_a_format_error_and_the_rest_is_read(bad, refused):
    after = ls_bus.encode([ls_bus.Operation(ls_bus.CONFIRM, id=0x42)])
    got = ls_bus.decode(bad + after)
    assert got[0] == ls_bus.Operation(ls_bus.FORMAT_ERROR, data=bad), refused
    assert got[1:] == [ls_bus.Operation(ls_bus.CONFIRM, id=0x42)], refused


def test_bytes_whose_length_cannot_be_trusted_are_refused_whole():
    for bad in (b"\x10\x00\x00", struct.pack("<II", 0x10, 4), struct.pack("<II", 0x10, 400) + bytes(8)):
        assert ls_bus.decode(bad) == [ls_bus.Operation(ls_bus.FORMAT_ERROR, data=bad)]


def test_a_configuration_as_long_as_the_standard_headers_struct_is_read():
    """What writers that copy the header's C struct send (13 bytes, its union padded; fmi-ls-bus 0.3.0)."""
    padded = struct.pack("<IIBB", 0x40, 13, 4, 1) + bytes(3)
    assert ls_bus.decode(padded) == [ls_bus.Operation(ls_bus.CONFIGURATION, parameter=4, value=1)]


def test_an_operation_of_a_later_version_is_handed_on_as_it_is():
    later = struct.pack("<II", 0x77, 11) + b"abc"
    assert ls_bus.decode(later) == [ls_bus.Operation(0x77, data=b"abc")]


@pytest.mark.parametrize("operation", [
    ls_bus.transmit(0x181, bytes(9)), ls_bus.Operation(ls_bus.CANFD_TRANSMIT, id=1, data=bytes(13)),
    ls_bus.Operation(ls_bus.CANXL_TRANSMIT, id=1, data=b""), ls_bus.Operation(ls_bus.STATUS, status=0),
    ls_bus.Operation(ls_bus.BUS_ERROR, id=1, error_code=0, error_flag=1), ls_bus.Operation(0x99),
    ls_bus.Operation(ls_bus.CONFIGURATION, parameter=ls_bus.ARBITRATION_LOST_BEHAVIOR, value=5),
])
def test_the_writer_refuses_what_the_standard_does_not_define(operation):
    with pytest.raises(ValueError, match="not a well-formed"):
        ls_bus.encode([operation])


# ---------------------------------------------------------------- the network FMUs
@pytest.fixture(scope="module")
def bus_dist(tmp_path_factory, specs):
    """The rig's planner and plant FMUs, with the double interface and as network FMUs, in one folder
    (the master finds the plant FMU beside the planner's)."""
    dist = tmp_path_factory.mktemp("bus_dist")
    jobs = [(specs["rig"], 3, dist, True, kind, bus) for kind in ("planner", "plant") for bus in (None, "can")]
    paths = build.build_all(jobs)
    return {(kind, bus): path for (_, _, _, _, kind, bus), path in zip(jobs, paths, strict=True)}


def _ls_bus_manifest_schema() -> etree.XMLSchema:
    """FMI-LS-BUS's manifest schema, written here from the layered standard (its
    fmi3LayeredStandardBusManifest.xsd, v1.0.0-beta.1): no installed package carries it. It extends the
    FMI standard's layered-standard manifest schema, which fmpy ships and which it imports."""
    text = f"""<xs:schema xmlns:xs="http://www.w3.org/2001/XMLSchema" xmlns:fmi-ls="http://fmi-standard.org/fmi-ls-manifest"
        elementFormDefault="qualified" attributeFormDefault="qualified">
      <xs:import namespace="http://fmi-standard.org/fmi-ls-manifest"
                 schemaLocation="{(FMPY_SCHEMAS / 'fmi3LayeredStandardManifest.xsd').as_uri()}"/>
      <xs:element name="fmiLayeredStandardManifest"><xs:complexType>
        <xs:attribute ref="fmi-ls:fmi-ls-name" use="required" fixed="org.fmi-standard.fmi-ls-bus"/>
        <xs:attribute ref="fmi-ls:fmi-ls-version" use="required"/>
        <xs:attribute ref="fmi-ls:fmi-ls-description" use="required" fixed="{can_bus.LS_DESCRIPTION}"/>
        <xs:attribute name="isBusSimulationFMU" type="xs:boolean" default="false"/>
      </xs:complexType></xs:element>
    </xs:schema>"""
    return etree.XMLSchema(etree.fromstring(text.encode()))


@pytest.mark.parametrize("kind", ["planner", "plant"])
def test_the_network_fmus_are_valid_against_the_standards_schemas(bus_dist, kind):
    path = bus_dist[(kind, "can")]
    assert fmpy.validation.validate_fmu(str(path)) == []  # modelDescription.xml against FMI 3's schema, and its rules
    with zipfile.ZipFile(path) as z:
        icons = etree.fromstring(z.read(can_bus.TERMINALS_PATH))
        manifest = etree.fromstring(z.read(can_bus.MANIFEST_PATH))
    terminals_schema = etree.XMLSchema(etree.parse(str(FMPY_SCHEMAS / "fmi3TerminalsAndIcons.xsd")))
    assert terminals_schema.validate(icons), terminals_schema.error_log
    manifest_schema = _ls_bus_manifest_schema()
    assert manifest_schema.validate(manifest), manifest_schema.error_log
    wrong = etree.fromstring(etree.tostring(manifest).replace(b'"false"', b'"maybe"'))
    assert not manifest_schema.validate(wrong)  # the check can fail
    # the schema's fixed values, asserted: libxml2 does not hold an attribute reference to its `fixed`
    ns = "{http://fmi-standard.org/fmi-ls-manifest}"
    assert (manifest.get(f"{ns}fmi-ls-name"), manifest.get(f"{ns}fmi-ls-version"), manifest.get(f"{ns}fmi-ls-description")) \
        == ("org.fmi-standard.fmi-ls-bus", "1.0.0-beta.1", can_bus.LS_DESCRIPTION)
    terminal = ls_bus.can_terminal(path)
    assert terminal.name == can_bus.TERMINAL
    assert terminal.mime_type == 'application/org.fmi-standard.fmi-ls-bus.can; version="1.0.0-beta.1"'
    md = fmpy.read_model_description(str(path))
    assert md.coSimulation.hasEventMode
    notifications = next(v for v in md.modelVariables if v.name == can_bus.NOTIFICATIONS)
    assert (notifications.causality, notifications.variability, notifications.start) == ("structuralParameter", "fixed", "false")


def test_an_fmu_without_a_bus_terminal_is_named_as_such(bus_dist):
    with pytest.raises(ls_bus.TerminalError, match="no terminalsAndIcons"):
        ls_bus.can_terminal(bus_dist[("planner", None)])


def test_a_network_fmu_needs_event_mode_and_refuses_clocked_values_outside_it(bus_dist):
    with pytest.raises(Exception, match="Failed to instantiate"):  # without eventModeUsed: refused (a NULL instance)
        PlannerFmu(bus_dist[("planner", "can")])
    messages = []
    fmu = PlannerFmu(bus_dist[("planner", "can")], event_mode=True, logging_on=True,
                     logger=lambda status, category, message: messages.append(message))
    try:
        fmu.initialize(0.0)
        terminal = ls_bus.can_terminal(fmu.path)
        fmu.slave.enterStepMode()
        with pytest.raises(FMICallException):
            fmu.slave.setBinary([terminal.rx_data], [b""])
        assert any("only in event mode" in m for m in messages)
        with pytest.raises(FMICallException):
            fmu.slave.setClock([terminal.tx_clock], [True])  # an output clock
    finally:
        fmu.close()


def _decoded_frames(data: bytes) -> dict[int, bytes]:
    return {o.id: o.data for o in ls_bus.decode(data) if o.op == ls_bus.CAN_TRANSMIT}


def test_a_frame_the_planner_sends_arrives_at_the_plant_with_the_clock_ticks(bus_dist):
    """By hand, as an LS-BUS importer does: the planner's Tx_Clock ticks after a step with frames to
    send (eventHandlingNeeded), once; its Tx_Data holds the DBC's command frames; given to the plant's
    Rx_Data with its Rx_Clock ticking, the drives take them, and the plant's next step applies them."""
    planner = PlannerFmu(bus_dist[("planner", "can")], event_mode=True)
    plant = PlannerFmu(bus_dist[("plant", "can")], event_mode=True)
    try:
        planner.initialize(0.0, {"mode": 0})
        plant.initialize(0.0)
        p_term, q_term = ls_bus.can_terminal(planner.path), ls_bus.can_terminal(plant.path)
        # the first exchange, both in event mode after initialization
        assert planner.slave.getClock([p_term.tx_clock]) == [True]
        first = ls_bus.decode(planner.slave.getBinary([p_term.tx_data])[0])
        assert [o.op for o in first[:2]] == [ls_bus.CONFIGURATION] * 2 and first[0].value == can_bus.BAUDRATE
        assert first[2].op == ls_bus.CAN_TRANSMIT and first[2].id == 0x010  # EnableEStop: enable
        assert planner.slave.getClock([p_term.tx_clock]) == [False]  # a triggered output clock ticks once
        states = plant.slave.getBinary([q_term.tx_data])[0]
        plant.slave.setBinary([q_term.rx_data], [planner.slave.getBinary([p_term.tx_data])[0]])
        plant.slave.setClock([q_term.rx_clock], [True])
        plant.slave.updateDiscreteStates()
        planner.slave.setBinary([p_term.rx_data], [states])
        planner.slave.setClock([p_term.rx_clock], [True])
        planner.slave.updateDiscreteStates()
        for fmu in (planner, plant):
            fmu.slave.enterStepMode()
        assert plant.get(["bus_frames_received"])["bus_frames_received"][0] == 1  # the enable frame
        assert planner.get(["bus_frames_received"])["bus_frames_received"][0] == 4  # 3 joint states, the gripper's
        q0 = plant.get(["q"])["q"]
        np.testing.assert_allclose(planner.get(["q"])["q"], q0, atol=1e-6)  # the DBC's 1e-6 rad
        # a step with a command: the planner's Tx_Data holds one frame per joint and the gripper's
        planner.set({"stop_request": 0})
        event = planner.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.01)[0]
        planner.time = 0.01
        assert event  # eventHandlingNeeded: frames to send
        planner.slave.enterEventMode()
        assert planner.slave.getClock([p_term.tx_clock]) == [True]
        frames = _decoded_frames(planner.slave.getBinary([p_term.tx_data])[0])
        assert sorted(frames) == [0x101, 0x102, 0x103, 0x120]
        decoded = {j: database("plain").get_message_by_frame_id(0x100 + j).decode(frames[0x100 + j]) for j in (1, 2, 3)}
        qd_cmd = planner.get(["qd_cmd"])["qd_cmd"]
        np.testing.assert_allclose([decoded[j]["VelocityCmd"] for j in (1, 2, 3)], qd_cmd, atol=1e-6)
        assert all(decoded[j]["Enable"] == 1 for j in (1, 2, 3))
        plant.slave.enterEventMode()
        plant.slave.setBinary([q_term.rx_data], [planner.slave.getBinary([p_term.tx_data])[0]])
        plant.slave.setClock([q_term.rx_clock], [True])
        plant.slave.updateDiscreteStates()
        plant.slave.enterStepMode()
        planner.slave.updateDiscreteStates()
        planner.slave.enterStepMode()
        assert plant.get(["bus_frames_received"])["bus_frames_received"][0] == 5
        plant.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.01)
        np.testing.assert_allclose(plant.get(["qd_cmd"])["qd_cmd"], [decoded[j]["VelocityCmd"] for j in (1, 2, 3)])
    finally:
        planner.close()
        plant.close()


# ---------------------------------------------------------------- runs over the bus
def _scenario(name: str, connection: str | None = None, faults: list[dict] | None = None, profile: str = "secoc",
              **scenario_keys):
    base = load_scenario(ROOT / "hil_scenarios" / f"{name}.toml").with_overrides(plant="kinematic-fmu")
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.raw.items()}
    raw["scenario"] = {**raw["scenario"], **scenario_keys}
    if connection is not None:
        raw["scenario"]["bus"] = "fmi-ls-bus"
        raw["bus"] = {"connection": connection, "profile": profile}
    if faults is not None:
        raw["faults"] = faults
    return parse_scenario(raw, base.path)


def _run(scenario, dist, out: Path | None = None):
    planner = dist[("planner", scenario.bus_terminal)]
    if out is not None:
        return run_and_write(scenario, planner, out, figures=False)
    with CoSimulation(scenario, planner) as cosim:
        return cosim.run()


def _phases(record) -> list[int]:
    phase = record.steps[:, 1]
    return [int(phase[0]), *(int(b) for a, b in zip(phase[:-1], phase[1:], strict=False) if a != b)]


@pytest.mark.parametrize("profile", ["secoc", "plain"])
@pytest.mark.parametrize("name", ["paper_exp3_capture_static", "paper_exp4_moving_target"])
def test_a_capture_over_the_bus_is_the_double_interfaces_capture(bus_dist, name, profile, tmp_path):
    double = _run(_scenario(name), bus_dist)
    direct = _run(_scenario(name, "direct", profile=profile), bus_dist, tmp_path / "direct")
    simulated = _run(_scenario(name, "simulated", profile=profile), bus_dist)
    assert double.summary["captured"] and not double.summary["contact_before_capture"]
    # the ideal connection: the same phases, the same time to capture
    assert _phases(direct) == _phases(double)
    assert direct.summary["time_to_capture_s"] == pytest.approx(double.summary["time_to_capture_s"], abs=0.1)
    assert direct.summary["bus"]["fault"] == 0 and direct.summary["bus"]["bus_overflow"] == 0
    assert direct.summary["bus"]["plant_bus_frames_rejected"] == direct.summary["bus"]["planner_bus_frames_rejected"] == 0
    # the simulated bus's transmission times cost a step each way: the capture stays, a little later
    assert simulated.summary["captured"] and not simulated.summary["contact_before_capture"]
    assert _phases(simulated) == _phases(double)
    assert simulated.summary["bus"]["fault"] == 0
    # the planner saw the drives' states as the bus carried them: replayed on the double-interface FMU,
    # the record's inputs give the record's outputs bit for bit
    recorded = read_record(tmp_path / "direct" / "run.mcap")
    steps, divergence = replay(recorded, bus_dist[("planner", None)])
    assert divergence is None and steps == len(direct.steps)
    with pytest.raises(ReplayError, match="network FMU .* --fmu"):  # the network FMU itself is named as such
        replay(recorded, bus_dist[("planner", "can")])


def test_the_run_records_every_frame_on_the_bus(bus_dist, tmp_path):
    record = _run(_scenario("paper_exp3_capture_static", "direct"), bus_dist, tmp_path / "run")
    from grapple.records.replay import decoded_messages

    _, messages = decoded_messages(tmp_path / "run" / "run.mcap", ["/can/frames"])
    assert len(messages) == record.summary["bus"]["frames_logged"] == record.summary["bus"]["bus_delivered"] > 1000
    sent = {m.id for _, _, m in messages if m.transmitted}
    received = {m.id for _, _, m in messages if not m.transmitted}
    assert sent == {0x021, 0x022, 0x023, 0x027, 0x041, 0x042, 0x043, 0x047, 0x101, 0x102, 0x103, 0x120, 0x770}
    assert received == {0x181, 0x182, 0x183, 0x191, 0x192, 0x193, 0x1A0, 0x1B1, 0x1B2, 0x1B3, 0x1B7, 0x701, 0x702, 0x703, 0x707}
    import can

    from grapple.export.can_export import export_can

    assert export_can(tmp_path / "run" / "run.mcap", tmp_path / "bus.asc", "asc") == len(messages)  # as a HIL run's
    logged = list(can.ASCReader(str(tmp_path / "bus.asc")))
    assert len(logged) == len(messages) and {m.arbitration_id for m in logged} == sent | received


@pytest.mark.parametrize("profile", ["secoc", "plain"])
@pytest.mark.parametrize("fault, code, rejected_by", [
    ({"kind": "can_loss", "probability": 1.0}, 3, None),  # the drives lag our commands
    ({"kind": "can_corrupt", "probability": 1.0}, 3, "plant"),  # CRC or MAC: refused by the drives, which then lag too
    ({"kind": "drive_silent", "joint": 2}, 1, None),
    ({"kind": "can_delay", "delay_s": 0.2}, 3, None),  # commands 10 frames late: the echo lags
])
def test_lost_or_corrupted_frames_on_the_bus_stop_the_run_as_in_hil(bus_dist, fault, code, rejected_by, profile):
    faults = [{"start_s": 4.0, "end_s": 9.0, **fault}]
    record = _run(_scenario("paper_exp3_capture_static", "simulated", faults, profile), bus_dist)
    s, bus = record.summary, record.summary["bus"]
    assert s["safe_stop"] and not s["captured"] and not s["contact_before_capture"]
    assert bus["fault"] == code and can_bus.BUS_FAULTS[code - 1][1] in s["stop_reason"]
    stop = np.flatnonzero(record.steps[:, 1] == 6)  # SAFE_STOP
    assert 4.0 < record.steps[stop[0], 0] < 4.5  # within a few frames of the fault
    counter = {"can_loss": "bus_lost", "can_corrupt": "bus_corrupted", "drive_silent": "bus_silenced",
               "can_delay": "bus_delayed"}[fault["kind"]]
    assert bus[counter] > 0
    if rejected_by:
        assert bus[f"{rejected_by}_bus_frames_rejected"] > 0


def test_bus_keys_that_cannot_make_a_run_are_named():
    with pytest.raises(ScenarioError, match="scenario.bus: fmi-ls-bus runs Grapple's network FMUs"):
        _scenario("paper_exp3_capture_static", "direct", plant="rig")
    with pytest.raises(ScenarioError, match="fmi_version = 3"):
        _scenario("paper_exp3_capture_static", "direct", fmi_version=2)
    with pytest.raises(ScenarioError, match='needs bus.connection = "simulated"'):
        _scenario("paper_exp3_capture_static", "direct", [{"kind": "can_loss", "end_s": 2.0, "probability": 0.5}])
    base = _scenario("paper_exp3_capture_static")
    with pytest.raises(ScenarioError, match=r"\[bus\]: only with scenario.bus"):
        parse_scenario({**base.raw, "bus": {"connection": "simulated"}}, base.path)
    with pytest.raises(ScenarioError, match="bus.connection"):
        parse_scenario({**base.raw, "scenario": {**base.raw["scenario"], "bus": "fmi-ls-bus"},
                        "bus": {"connection": "wireless"}}, base.path)


def test_the_bus_system_exports_as_an_ssp_with_its_binary_and_clock_connections(bus_dist, tmp_path):
    import pyssp_standard

    from grapple.export.ssp import SSD, write_ssp

    scenario = _scenario("paper_exp3_capture_static", "direct")
    path = write_ssp(scenario, bus_dist[("planner", "can")], bus_dist[("plant", "can")], tmp_path / "bus.ssp")
    with zipfile.ZipFile(path) as zf:
        ssd = etree.fromstring(zf.read(SSD))
    schema = etree.XMLSchema(etree.parse(str(Path(pyssp_standard.__file__).parent / "resources" / "ssp2"
                                             / "SystemStructureDescription.xsd")))
    assert schema.validate(etree.ElementTree(ssd)), schema.error_log.last_error
    ns = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
          "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon"}
    wired = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector"))
             for c in ssd.iterfind(".//ssd:Connection", ns)}
    for a, b in (("planner", "plant"), ("plant", "planner")):
        assert {(a, "Rig.Tx_Data", b, "Rig.Rx_Data"), (a, "Rig.Tx_Clock", b, "Rig.Rx_Clock")} <= wired
    assert ("plant", "q", "planner", "q") not in wired  # the joint states go over the bus
    assert ("plant", "marker_pos_cam", "planner", "marker_pos_cam") in wired  # the poses as values
    rx = ssd.find(".//ssd:Component[@name='plant']/ssd:Connectors/ssd:Connector[@name='Rig.Rx_Data']/ssc:Binary", ns)
    assert rx.get("mime-type") == can_bus.MIME_TYPE
    clock = ssd.find(".//ssd:Component[@name='plant']/ssd:Connectors/ssd:Connector[@name='Rig.Tx_Clock']/ssc:Clock", ns)
    assert clock.get("intervalVariability") == "triggered"


# ---------------------------------------------------------------- a network FMU someone else wrote
PEER_FMU = Path(os.environ.get("GRAPPLE_LS_BUS_PEER_FMU",
                               Path.home() / ".cache" / "grapple" / "ls_bus_peer" / "fmu" / "ls_bus_echo.fmu"))
PEER_INSTALL = ("cargo install --locked cargo-fmi@0.3.0, then in tests/ls_bus_peer: "
                "CARGO_TARGET_DIR=~/.cache/grapple/ls_bus_peer cargo fmi --package ls-bus-echo bundle --release "
                "(.ci/run does both; fmi-sys's bindings need libclang, as for fmi-sim)")


def test_a_third_party_network_fmu_and_ours_exchange_frames_both_ways(bus_dist):
    """The CAN echo node of tests/ls_bus_peer, written with the Rust fmi-ls-bus crate (its own codec of the
    operations, its own terminal and FMI 3 API through fmi-export), joined to Grapple's planner in the
    compiled pair loop: each of the planner's frames reaches it and comes back, under its identifier +
    0x400, byte for byte. What it departs from in the standard is named, not refused."""
    from grapple.fmi.pair_loop import BusSettings, PairLoop

    peer = ls_bus.can_terminal(require_file(PEER_FMU, PEER_INSTALL))
    assert peer.name == "CanChannel" and peer.mime_type == can_bus.MIME_TYPE
    assert any("memberName CanChannel.Rx_Data" in d for d in peer.deviations)
    assert any("hasEventMode" in d for d in peer.deviations)
    for simulated in (False, True):
        planner = PlannerFmu(bus_dist[("planner", "can")], event_mode=True)
        echo = PlannerFmu(PEER_FMU, instance_name="echo", event_mode=True)
        try:
            planner.initialize(0.0, {"mode": 0})
            echo.initialize(0.0)
            loop = PairLoop((planner, echo), (["bus_frames_sent", "bus_frames_rejected", "bus_format_errors"],
                                              ["frames_received", "frames_echoed"]), ({}, {}),
                            bus=BusSettings(simulated=simulated))
            loop.start_bus()
            rows, _ = loop.run(0.01, 200)
            frames = np.concatenate(loop.frames)
            counters = loop.bus_counters()
            loop.close()
        finally:
            planner.close()
            echo.close()
        last = dict(zip(["sent", "rejected", "format_errors", "echo_received", "echoed"], rows[-1], strict=True))
        ours, theirs = frames[frames["sender"] == 0], frames[frames["sender"] == 1]
        assert set(ours["id"].tolist()) == {0x010, 0x101, 0x102, 0x103, 0x120}
        assert set(theirs["id"].tolist()) == {i + 0x400 for i in ours["id"].tolist()}
        assert last["echo_received"] == last["echoed"] >= last["sent"] - 14  # all but the frames still in flight
        # the echoes reached the planner, which knows no such frame (but the last step's, still on their way)
        assert len(theirs) - 5 <= last["rejected"] <= len(theirs) and len(theirs) > 700
        assert last["format_errors"] == 0 and counters["format_errors"] == 0
        for frame_id in (0x101, 0x120):  # the echoes carry the frames' bytes, in the order they were sent
            sent = [bytes(f["data"][: f["dlc"]]) for f in ours[ours["id"] == frame_id]]
            echoed = [bytes(f["data"][: f["dlc"]]) for f in theirs[theirs["id"] == frame_id + 0x400]]
            assert len(echoed) > 190 and echoed == sent[: len(echoed)]


def test_a_campaign_runs_on_the_bus(bus_dist, tmp_path):
    """A sweep whose runs are on FMI-LS-BUS: its workers open the network FMUs it needs, the connection
    an axis of the sweep."""
    from grapple.campaign.runner import fmus_needed, run_campaign
    from grapple.spec.sweep import VARIANT_KEY, parse_sweep

    raw = {"sweep": {"name": "bus", "base": str(ROOT / "hil_scenarios" / "paper_exp3_capture_static.toml"),
                     "seeds_per_point": 1},
           "axes": [{"key": "scenario.duration_s", "values": [25.0]},
                    {"key": VARIANT_KEY, "values": [{"name": connection, "scenario.plant": "kinematic-fmu",
                                                     "scenario.bus": "fmi-ls-bus", "bus.connection": connection}
                                                    for connection in ("direct", "simulated")]}]}
    sweep = parse_sweep(raw, None, lambda name, _folder: Path(name))
    needed = fmus_needed(sweep)
    assert needed == {("rig", 3, "planner", "can"), ("rig", 3, "plant", "can")}
    result = run_campaign(sweep, tmp_path / "bus", {key: bus_dist[(key[2], key[3])] for key in needed}, workers=1,
                          figures=False, log=lambda *_: None)
    assert len(result.rows) == 2 and all(r["captured"] and not r["contact_before_capture"] for r in result.rows)


# ---------------------------------------------------------------- the secoc profile: the rig's own frames
def test_the_network_fmus_secoc_frames_are_the_rigs(bus_dist):
    """The frames a secoc run puts on the bus verify with the rig's own secoc code (bus_adapters/secoc.py):
    the states under each node's state key from its heartbeat's challenge, the sessions the planner opens
    at freshness 0, the commands in them. And the plant's drives take what that code's bridge signs."""
    import can

    from bus_adapters import secoc
    from bus_adapters.can_protocol import ENABLE
    from bus_adapters.dbc import database as dbc
    from grapple.fmi.ls_bus import initialize_fmu, network_setup

    scenario = _scenario("paper_exp3_capture_static", "direct", duration_s=3.0)
    key = network_setup(scenario).key
    record = _run(scenario, bus_dist)
    codec, db = secoc._Codec(), dbc("secoc")
    challenges, sessions, last, verified = {}, {}, {}, {"state": 0, "command": 0, "session": 0}
    for _, frame_id, _, sent, data in record.bus_frames:
        msg, name = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False), db.get_message_by_frame_id(frame_id).name
        if name.startswith("Heartbeat") and not sent:
            challenges[frame_id - 0x700] = db.decode_message(frame_id, data)["Challenge"]
        elif name.startswith(("JointState", "JointRate", "GripperState")):
            node = secoc.state_node(frame_id)
            verdict = codec.verify(msg, secoc.state_key(key, node, challenges[node]), last.get(frame_id, 0))
            assert not isinstance(verdict, str), (name, verdict)
            last[frame_id], verified["state"] = verdict[0], verified["state"] + 1
        elif name.startswith("SessionEnable"):
            node = frame_id - 0x20
            sessions[node] = secoc.session_key(key, node, challenges[node], db.decode_message(frame_id, data)["BridgeNonce"])
            assert not isinstance(codec.verify(msg, sessions[node], -1), str)  # opened at freshness 0
            verified["session"] += 1
        elif name.startswith(("JointCommand", "GripperCommand")):
            node = 7 if name == "GripperCommand" else frame_id - 0x100
            verdict = codec.verify(msg, sessions[node], last.get(frame_id, 0))
            assert not isinstance(verdict, str), (name, verdict)
            last[frame_id] = verdict[0]
            verified["command"] += 1
    assert verified["session"] == 4 and verified["state"] > 1000 and verified["command"] > 500, verified
    # the other way: the rig's bridge code opens the sessions and commands the plant FMU's drives
    plant = PlannerFmu(bus_dist[("plant", "can")], event_mode=True)
    try:
        initialize_fmu(plant, {}, network_setup(scenario))  # the secoc profile, with the run's key
        terminal = ls_bus.can_terminal(plant.path)
        bridge = secoc.SecocBridge(key, nodes=(1, 2, 3, 7))
        for o in ls_bus.decode(plant.slave.getBinary([terminal.tx_data])[0]):
            if o.op == ls_bus.CAN_TRANSMIT:
                bridge.read(can.Message(arbitration_id=o.id, data=o.data, is_extended_id=False))
        assert bridge.ready()
        frames = [*bridge.enable_frames(ENABLE), *bridge._encoder().messages(bridge._command_items([1, 2, 3], [0.1, -0.2, 0.3],
                                                                                                     [0, 0, 0], True))]
        plant.slave.setBinary([terminal.rx_data], [ls_bus.encode([ls_bus.transmit(m.arbitration_id, bytes(m.data))
                                                                  for m in frames])])
        plant.slave.setClock([terminal.rx_clock], [True])
        plant.slave.updateDiscreteStates()
        plant.slave.enterStepMode()
        got = plant.get(["bus_frames_received", "bus_frames_rejected"])
        assert (got["bus_frames_received"][0], got["bus_frames_rejected"][0]) == (len(frames), 0)
        plant.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.01)
        np.testing.assert_allclose(plant.get(["qd_cmd"])["qd_cmd"], [0.1, -0.2, 0.3], atol=2e-5)  # the DBC's 2e-5 rad/s
    finally:
        plant.close()


def test_the_secoc_profile_needs_the_key_and_never_gives_it_back(bus_dist):
    messages = []
    fmu = PlannerFmu(bus_dist[("planner", "can")], event_mode=True, logging_on=True,
                     logger=lambda status, category, message: messages.append(message))
    try:
        with pytest.raises(FMICallException):
            fmu.initialize(0.0, {"bus_profile": 1})  # no bus_key
        assert any("bus_key: the secoc profile needs the rig key, 32 bytes (got 0)" in m for m in messages)
    finally:
        fmu.slave.freeInstance()
    fmu = PlannerFmu(bus_dist[("planner", "can")], event_mode=True, logging_on=True,
                     logger=lambda status, category, message: messages.append(message))
    try:
        vr = next(v.valueReference for v in fmu.md.modelVariables if v.name == "bus_key")
        fmu.slave.setBinary([vr], [bytes(range(32))])
        with pytest.raises(FMICallException):
            fmu.slave.getBinary([vr])
        assert any("(bus_key) is write-only" in m for m in messages)
        with pytest.raises(FMICallException):
            fmu.slave.setBinary([vr], [bytes(33)])  # no more than the key's 32 bytes
    finally:
        fmu.slave.freeInstance()
