"""SSP export: a capture as an SSP 1.0 package that another co-simulation tool opens.

    grapple ssp SCENARIO --out system.ssp [--plant fmu:PATH] [--fmi 2|3] [--bus can]

The package holds the planner FMU, a plant FMU and each one's parameter values (`planner.ssv`,
`plant.ssv`) under `resources/`, and `SystemStructure.ssd`: the two components, their connections
(the plant's readings to the planner's inputs and the planner's `qd_cmd` and `close_gripper` to the
plant, name to name, scalar by scalar), parameter bindings to the `.ssv` files (the scenario's
planner and plant parameters), and a default experiment (duration, and the
communication step as OSP's fixed-step annotation, which libcosim reads, and as OMSimulator's
annotation on the system, without which OMSimulator does not add it). The plant is the
kinematic plant FMU of the scenario's robot, or the FMU the scenario or `--plant` names: the
pybullet plants have no FMU.

FMUs of FMI 3 make an SSP 2.0 package (arrays whole, with their Dimension). With `--bus can` it holds
the two network FMUs (FMI-LS-BUS): beside the connections of the same name, each CAN bus terminal's Tx_Data and Tx_Clock connect to the
other's Rx_Data and Rx_Clock (binary connectors with the layered standard's MIME type, triggered clock
connectors), the direct connection of docs/fmi_ls_bus.md; their parameter sets bind `bus_profile` and, for the secoc profile,
the run's `bus_key` (derived from the scenario's seed, as Grapple's master derives it).
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
from fmpy import read_model_description

from grapple.fmi.fmu import fmu_path
from grapple.fmi.fmu_plant import plant_parameters
from grapple.fmi.ls_bus import TerminalError, can_terminal, network_setup
from grapple.spec.scenario import FMU_PLANT, Scenario
from plants.description import describe

SSD = "SystemStructure.ssd"
NAMESPACES = ('xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription" '
              'xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon" '
              'xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues" '
              'xmlns:osp="https://opensimulationplatform.com/xsd/OspSystemStructure" '
              'xmlns:oms="https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd"')
SSC_TYPES = {"Real": "Real", "Float64": "Real", "Integer": "Integer", "Int32": "Integer", "Int64": "Integer",
             "Enumeration": "Integer", "Boolean": "Boolean", "Binary": "Binary", "Clock": "Clock"}


class SspError(ValueError):
    """The scenario cannot be exported as asked; the message says why."""


def _scalars(md) -> dict[str, tuple[str, str]]:
    """Each variable (FMI 2's scalars, FMI 3's variables, arrays whole): name -> (causality, SSC type)."""
    return {v.name: (v.causality, SSC_TYPES[v.type]) for v in md.modelVariables if v.causality != "independent"}


def _sizes(md) -> dict[str, int]:
    """The number of values of each FMI 3 array (an SSP 2.0 connector's or parameter's Dimension)."""
    return {v.name: int(np.prod([int(d.start) for d in v.dimensions])) for v in md.modelVariables if v.dimensions}


def terminal_connections(planner: Path, plant: Path) -> list[tuple[str, str, str, str]]:
    """Each network FMU's Tx_Data and Tx_Clock to the other's Rx_Data and Rx_Clock."""
    try:
        ends = {"planner": can_terminal(planner).variables, "plant": can_terminal(plant).variables}
    except TerminalError as exc:
        raise SspError(str(exc)) from None
    return [(a, ends[a][f"Tx_{m}"], b, ends[b][f"Rx_{m}"]) for a, b in (("planner", "plant"), ("plant", "planner"))
            for m in ("Data", "Clock")]


def connections(planner_md, plant_md) -> list[tuple[str, str, str, str]]:
    """(start element, start connector, end element, end connector): outputs to inputs of the same name."""
    planner, plant = _scalars(planner_md), _scalars(plant_md)
    pairs = [("plant", name, "planner", name) for name, (causality, _) in plant.items()
             if causality == "output" and planner.get(name, ("",))[0] == "input"]
    pairs += [("planner", name, "plant", name) for name, (causality, _) in planner.items()
              if causality == "output" and plant.get(name, ("",))[0] == "input"]
    return pairs


def _parameter_values(md, values: dict) -> list[tuple[str, str, str, int]]:
    """(name, SSV type, value text, values) of the given parameters, in the FMU's naming: FMI 2's scalar
    by scalar, FMI 3's arrays whole (an SSP 2.0 parameter with its Dimension)."""
    scalars, sizes = _scalars(md), _sizes(md)
    out = []
    for name, value in values.items():
        flat = np.atleast_1d(np.asarray(value, dtype=float)).ravel()
        whole = name in scalars and sizes.get(name, 1) == flat.size
        names = [name] if whole else [f"{name}[{i + 1}]" for i in range(flat.size)]
        if not all(n in scalars and scalars[n][0] == "parameter" for n in names):
            continue  # a parameter this FMU does not have (a plant FMU need not have them all)
        for scalar, items in zip(names, [flat] if whole else flat[:, None], strict=True):
            kind = scalars[scalar][1]
            text = " ".join(("true" if x else "false") if kind == "Boolean" else str(int(x)) if kind == "Integer"
                            else repr(float(x)) for x in items)
            out.append((scalar, kind, text, len(items)))
    return out


def parameter_values(name: str, parameters: list[tuple[str, str, str, int]], version: str = "1.0") -> str:
    """An SSV file: one component's parameter set."""
    rows = [f'    <ssv:Parameter name={quoteattr(p)}><ssv:{kind} value="{text}"/>'
            + (f'<ssc:Dimension size="{size}"/>' if size > 1 else "") + "</ssv:Parameter>" for p, kind, text, size in parameters]
    return "\n".join(['<?xml version="1.0" encoding="UTF-8"?>',
                      f'<ssv:ParameterSet {NAMESPACES} version="{version}" name="{name}">', "  <ssv:Parameters>", *rows,
                      "  </ssv:Parameters>", "</ssv:ParameterSet>", ""])


def _component(name: str, source: str, md, used: set[str], has_parameters: bool, mime_type: str | None = None) -> list[str]:
    scalars, sizes = _scalars(md), _sizes(md)
    lines = [f'      <ssd:Component name="{name}" type="application/x-fmu-sharedlibrary" source="{source}">',
             "        <ssd:Connectors>"]
    attributes = {"Binary": f" mime-type={quoteattr(mime_type or 'application/octet-stream')}",
                  "Clock": ' intervalVariability="triggered"'}
    for connector in sorted(used, key=list(scalars).index):
        causality, kind = scalars[connector]
        dimension = f'<ssc:Dimension size="{sizes[connector]}"/>' if sizes.get(connector, 1) > 1 else ""
        lines.append(f'          <ssd:Connector name={quoteattr(connector)} kind="{causality}">'
                     f'<ssc:{kind}{attributes.get(kind, "")}/>{dimension}</ssd:Connector>')
    lines.append("        </ssd:Connectors>")
    if has_parameters:
        lines += ["        <ssd:ParameterBindings>",
                  f'          <ssd:ParameterBinding type="application/x-ssp-parameter-set" source="resources/{name}.ssv"/>',
                  "        </ssd:ParameterBindings>"]
    lines.append("      </ssd:Component>")
    return lines


def system_structure(scenario: Scenario, planner: Path, plant: Path) -> tuple[str, dict[str, str]]:
    """SystemStructure.ssd of the scenario with these two FMUs, and the .ssv files it binds (name -> text)."""
    planner_md, plant_md = read_model_description(str(planner)), read_model_description(str(plant))
    bus = scenario.bus_terminal is not None
    version = "2.0" if planner_md.fmiVersion.startswith("3") else "1.0"  # FMI 3's arrays and clocks are SSP 2.0's
    pairs = connections(planner_md, plant_md) + (terminal_connections(planner, plant) if bus else [])
    missing = [n for n, (c, _) in _scalars(planner_md).items() if c == "input" and n != "stop_request"
               and n not in {end for _, _, end_element, end in pairs if end_element == "planner"}]
    if missing:
        raise SspError(f"{plant.name} does not provide the planner's inputs {missing} (docs/plant_fmu.md)")
    used = {"planner": set(), "plant": set()}
    for start, start_conn, end, end_conn in pairs:
        used[start].add(start_conn)
        used[end].add(end_conn)
    config = scenario.plant_config
    plant_values = plant_parameters(config, describe(scenario.robot).fov_deg)
    h = scenario.timing["communication_step_s"]
    values = {"planner": _parameter_values(planner_md, scenario.fmu_parameters()),
              "plant": _parameter_values(plant_md, plant_values)}
    network = network_setup(scenario)
    if network is not None:  # both network FMUs: the profile, and the secoc profile's key (SSP 2.0's binary parameter)
        for component in values.values():
            component += [(name, "Integer", str(value), 1) for name, value in network.parameters.items()]
            if network.key is not None:
                component.append(("bus_key", "Binary", network.key.hex(), 1))
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             f'<ssd:SystemStructureDescription {NAMESPACES} version="{version}" name={quoteattr(scenario.name)}>',
             f'  <ssd:System name="capture" description={quoteattr(scenario.description or scenario.name)}>',
             "    <ssd:Elements>",
             *_component("planner", f"resources/{planner.name}", planner_md, used["planner"], bool(values["planner"]),
                         can_terminal(planner).mime_type if bus else None),
             *_component("plant", f"resources/{plant.name}", plant_md, used["plant"], bool(values["plant"]),
                         can_terminal(plant).mime_type if bus else None),
             "    </ssd:Elements>", "    <ssd:Connections>"]
    lines += [f'      <ssd:Connection startElement="{a}" startConnector={quoteattr(ac)} endElement="{b}" '
              f'endConnector={quoteattr(bc)}/>' for a, ac, b, bc in pairs]
    # OMSimulator takes the system's kind from its own annotation on the system (SSP 1.0 allows any
    # tool's annotation there; without it OMSimulator adds no system at all): a weakly coupled system,
    # stepped by its fixed-step master at the communication step, as libcosim steps it from OSP's
    lines += ["    </ssd:Connections>",
              '    <ssd:Annotations><ssc:Annotation type="org.openmodelica"><oms:Annotations><oms:SimulationInformation>'
              f'<oms:FixedStepMaster description="oms-ma" stepSize="{h!r}"/></oms:SimulationInformation>'
              "</oms:Annotations></ssc:Annotation></ssd:Annotations>",
              "  </ssd:System>",
              f'  <ssd:DefaultExperiment startTime="0" stopTime="{scenario.duration_s!r}">',
              '    <ssd:Annotations><ssc:Annotation type="com.opensimulationplatform"><osp:Algorithm>'
              f'<osp:FixedStepAlgorithm baseStepSize="{h!r}"/></osp:Algorithm></ssc:Annotation></ssd:Annotations>',
              "  </ssd:DefaultExperiment>", "</ssd:SystemStructureDescription>", ""]
    return "\n".join(lines), {f"resources/{k}.ssv": parameter_values(k, v, version) for k, v in values.items() if v}


def plant_fmu_of(scenario: Scenario, dist: Path, version: int) -> Path:
    if scenario.plant.startswith(FMU_PLANT):
        return Path(scenario.plant[len(FMU_PLANT):])
    return fmu_path(dist, scenario.robot, version, "plant", scenario.bus_terminal)


def write_ssp(scenario: Scenario, planner: Path, plant: Path, out: Path) -> Path:
    """The .ssp package (a zip: SystemStructure.ssd and resources/), written whole or not at all."""
    ssd, ssv_files = system_structure(scenario, planner, plant)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".part")
    with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(SSD, ssd)
        for name, text in ssv_files.items():
            zf.writestr(name, text)
        zf.write(planner, f"resources/{planner.name}")
        zf.write(plant, f"resources/{plant.name}")
    partial.replace(out)
    return out
