"""The scenario as an SSP 1.0 archive: plant, sensor and controller FMUs, connected and parameterized.

``SystemStructure.ssd`` holds the components:

* ``plant``: the scenario's plant FMU (the built-in model, built with the scenario's parameter
  values as start values; or the user's FMU as it is), its ``[plant.variables]`` mapping the
  names of the connections;
* ``sensor``: a table FMU that adds the bench's own noise samples of the seeded run
  (``resources/table.txt``) to the true pose, so a noisy case runs the same anywhere;
* ``controller``: the controller FMU (:mod:`.controller`);
* ``disturbance``: where the plant gets its disturbance through its ``d*_ext`` inputs (a
  disturbance step, or the profile of a plant that does not evaluate it), a table FMU
  playing back the bench's per-step values;

the connections (plant → sensor → controller → plant), one parameter set per component
(``resources/<component>.ssv``, all named ``scenario``; the same values are the FMUs' start
values, so a master that ignores parameter bindings still runs the scenario), the default
experiment and the fixed-step annotation libcosim reads.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
import uuid
import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

from ..faults import faults_active
from ..injectors import make_noise
from ..scenario import Scenario
from .controller import ExportError, INPUTS, OUTPUTS, controller_spec

__all__ = ["export_ssp", "PARAMETER_SET", "COMPONENTS"]

#: The name of every component's parameter set (Ecos applies a set only by name).
PARAMETER_SET = "scenario"
COMPONENTS = ("plant", "sensor", "controller", "disturbance")
_MEASURED = tuple(f"{name}_meas" for name, _, _ in INPUTS)
_D_EXT = ("d1_ext", "d2_ext", "d3_ext", "d4_ext")


def _refuse_what_cannot_run(scenario: Scenario) -> None:
    if faults_active(scenario.data["faults"]):
        raise ExportError(scenario.source, "faults", "active faults",
                          "no faults: the bench injects them between its own roles, and an SSP has none of its own")


def _table_text(rows) -> bytes:
    rows = list(rows)
    lines = [f"rows {len(rows)} columns {len(rows[0])}"]
    lines += [" ".join(repr(float(v)) for v in row) for row in rows]
    return ("\n".join(lines) + "\n").encode("ascii")


def _table_config(identifier: str, names_in, names_out, h: float, adds_inputs: bool) -> str:
    rows = [("time", "INDEPENDENT", "s", 0.0, "Simulation time")]
    rows += [(name, "INPUT", "", 0.0, f"True {name}") for name in names_in]
    rows += [(name, "OUTPUT", "", 0.0, f"{name} of the step") for name in names_out]
    rows += [("h", "PARAMETER", "s", h, "The table's step: row k is t_k = k h")]
    table = " \\\n".join(f'    X({vr:2d}, {name}, {causality}, "{unit}", {float(start)!r}, "{text}")'
                         for vr, (name, causality, unit, start, text) in enumerate(rows))
    body = f"""/* config.h - the variables of the {identifier} FMU of an exported SSP (orchestration/export/ssp.py). */
#ifndef MODEL_CONFIG_H
#define MODEL_CONFIG_H

#define MODEL_NAME "{identifier}"
#define INSTANTIATION_TOKEN "{{TOKEN}}"
#define MODEL_USES_RESOURCES 1
{"#define TABLE_ADDS_INPUTS 1" if adds_inputs else ""}
#define N_TABLE_COLUMNS {len(names_out)}
#define VR_INPUTS_FIRST 1
#define VR_OUTPUTS_FIRST {1 + len(names_in)}

#define MODEL_VARIABLES(X) \\
{table}

#define CAUSALITY_INDEPENDENT 0
#define CAUSALITY_PARAMETER   1
#define CAUSALITY_INPUT       2
#define CAUSALITY_OUTPUT      3

#define VR_ENUM_ENTRY(vr, name, causality, unit, start, description) VR_##name = vr,
enum ValueReference {{ MODEL_VARIABLES(VR_ENUM_ENTRY) N_VARIABLES }};
#undef VR_ENUM_ENTRY

#endif /* MODEL_CONFIG_H */
"""
    token = "{" + str(uuid.UUID(hashlib.sha256(body.encode()).hexdigest()[:32])) + "}"
    return body.replace("{TOKEN}", token)


def _table_fmu(work: Path, fmi: int, identifier: str, description: str, names_in, names_out, h: float,
               rows, adds_inputs: bool) -> Path:
    from plant_fmu.build import MODELS_DIR, ModelInfo, ModelSpec, build_fmu

    folder = work / identifier
    folder.mkdir()
    (folder / "config.h").write_text(_table_config(identifier, names_in, names_out, h, adds_inputs), encoding="utf-8")
    spec = ModelSpec(info=ModelInfo("table", identifier, description), config_header=folder / "config.h",
                     model_source=MODELS_DIR / "table" / "model.c", resources=(("table.txt", _table_text(rows)),))
    return build_fmu(folder / "fmu", fmi, model=spec)


_CONFIG_ROW = re.compile(r'(X\(\s*\d+\s*,\s*(\w+)\s*,\s*(\w+)\s*,\s*"[^"]*"\s*,\s*)([-+0-9.eE]+)(\s*,)')


def _builtin_plant_fmu(work: Path, fmi: int, model: str, parameters: dict[str, float]) -> Path:
    """The built-in plant with the scenario's parameter values as its start values (C and XML)."""
    from plant_fmu.build import MODELS_DIR, ModelSpec, build_fmu, model_info

    info = model_info(model)
    text = (MODELS_DIR / info.name / "config.h").read_text(encoding="utf-8")

    def start(match: re.Match) -> str:
        name, causality = match.group(2), match.group(3)
        if causality == "PARAMETER" and name in parameters:
            return f"{match.group(1)}{float(parameters[name])!r}{match.group(5)}"
        return match.group(0)

    folder = work / "plant"
    folder.mkdir()
    (folder / "config.h").write_text(_CONFIG_ROW.sub(start, text), encoding="utf-8")
    spec = ModelSpec(info=info, config_header=folder / "config.h", model_source=MODELS_DIR / info.name / "model.c")
    return build_fmu(folder / "fmu", fmi, model=spec)


def _ssv(parameters: dict[str, float]) -> str:
    rows = "\n".join(f'    <ssv:Parameter name={quoteattr(name)}><ssv:Real value="{float(value)!r}"/></ssv:Parameter>'
                     for name, value in parameters.items())
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<ssv:ParameterSet version="1.0" name="{PARAMETER_SET}"
  xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues">
  <ssv:Parameters>
{rows}
  </ssv:Parameters>
</ssv:ParameterSet>
"""


def _connectors(inputs, outputs) -> str:
    lines = [f'        <ssd:Connector name={quoteattr(name)} kind="input"><ssc:Real/></ssd:Connector>' for name in inputs]
    lines += [f'        <ssd:Connector name={quoteattr(name)} kind="output"><ssc:Real/></ssd:Connector>'
              for name in outputs]
    return "\n".join(lines)


def _ssd(name: str, components: dict[str, tuple], connections: list[tuple[str, str, str, str]], h: float,
         stop: float) -> str:
    elements = []
    for component, (inputs, outputs, has_parameters) in components.items():
        binding = (f'\n      <ssd:ParameterBindings>\n        <ssd:ParameterBinding source="resources/{component}.ssv"/>'
                   f'\n      </ssd:ParameterBindings>') if has_parameters else ""
        elements.append(f"""    <ssd:Component name="{component}" type="application/x-fmu-sharedlibrary" source="resources/{component}.fmu">
      <ssd:Connectors>
{_connectors(inputs, outputs)}
      </ssd:Connectors>{binding}
    </ssd:Component>""")
    links = "\n".join(f'    <ssd:Connection startElement="{a}" startConnector={quoteattr(b)} endElement="{c}" '
                      f'endConnector={quoteattr(d)}/>' for a, b, c, d in connections)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription name={quoteattr(name)} version="1.0"
  xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription"
  xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon"
  xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues"
  xmlns:osp="http://opensimulationplatform.com/SSP/OSPAnnotations">
  <ssd:System name={quoteattr(name)}>
  <ssd:Elements>
{chr(10).join(elements)}
  </ssd:Elements>
  <ssd:Connections>
{links}
  </ssd:Connections>
  </ssd:System>
  <ssd:DefaultExperiment startTime="0.0" stopTime="{stop!r}">
    <ssd:Annotations>
      <ssc:Annotation type="com.opensimulationplatform">
        <osp:Algorithm><osp:FixedStepAlgorithm baseStepSize="{h!r}"/></osp:Algorithm>
      </ssc:Annotation>
    </ssd:Annotations>
  </ssd:DefaultExperiment>
</ssd:SystemStructureDescription>
"""


def export_ssp(scenario: Scenario, out: str | os.PathLike, *, fmi_version: int | None = None) -> Path:
    """Write the scenario as an SSP 1.0 archive to ``out``.

    Parameters
    ----------
    scenario : Scenario
        A validated scenario with a built-in law and no faults.
    out : path
        The ``.ssp`` file to write (its folder is created); replaced atomically.
    fmi_version : {2, 3}, optional
        FMI version of the plant (built-in), sensor, controller and disturbance FMUs; default the
        scenario's ``simulation.fmi``.

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    ExportError
        For a user law, active faults, or an FMI version other than 2 or 3.
    """
    from plant_fmu.build import build_fmu

    fmi = scenario.data["simulation"]["fmi"] if fmi_version is None else fmi_version
    if fmi not in (2, 3):
        raise ExportError("--fmi-version", "fmi_version", fmi, "2 or 3")
    _refuse_what_cannot_run(scenario)
    h, n = scenario.step, scenario.n_steps
    setup = scenario.plant()
    names = setup.variables    # bench role -> the plant FMU's variable name
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".wmr-ssp-", dir=out.parent) as work_name:
        work = Path(work_name)
        (work / "controller").mkdir()
        controller = build_fmu(work / "controller" / "fmu", fmi, model=controller_spec(scenario, work / "controller"))
        plant = (_builtin_plant_fmu(work, fmi, setup.model, setup.parameters) if setup.fmu is None
                 else Path(setup.fmu))
        noise = make_noise(scenario.data["noise"], h, scenario.seed)
        sample = getattr(noise, "sample", lambda k: (0.0, 0.0, 0.0, 0.0))
        sensor = _table_fmu(work, fmi, "WmrSensor", "The bench's measurement noise of the seeded run, added to the "
                            "true pose", [name for name, _, _ in INPUTS], _MEASURED, h, (sample(k) for k in range(n)),
                            adds_inputs=True)
        fmus = {"plant": plant, "sensor": sensor, "controller": controller}
        components = {
            "plant": ([names[r] for r in ("v1", "v2")], [names[r] for r in ("x", "y", "theta", "phi")], True),
            "sensor": ([name for name, _, _ in INPUTS], list(_MEASURED), True),
            "controller": ([name for name, _, _ in INPUTS], [name for name, _, _ in OUTPUTS[:2]], True),
        }
        connections = [("plant", names[role], "sensor", role) for role in ("x", "y", "theta", "phi")]
        connections += [("sensor", f"{role}_meas", "controller", role) for role in ("x", "y", "theta", "phi")]
        connections += [("controller", role, "plant", names[role]) for role in ("v1", "v2")]
        d_ext = _disturbance_rows(scenario, setup, n)
        if d_ext is not None:
            channels = [i for i, role in enumerate(_D_EXT) if role in names]
            fmus["disturbance"] = _table_fmu(work, fmi, "WmrDisturbance", "The bench's external disturbance d*_ext "
                                             "per step", [], [_D_EXT[i] for i in channels], h,
                                             ([row[i] for i in channels] for row in d_ext), adds_inputs=False)
            components["disturbance"] = ([], [_D_EXT[i] for i in channels], True)
            components["plant"][0].extend(names[_D_EXT[i]] for i in channels)
            connections += [("disturbance", _D_EXT[i], "plant", names[_D_EXT[i]]) for i in channels]
        parameters = {"plant": dict(setup.parameters), "sensor": {"h": h},
                      "controller": _controller_parameters(controller), "disturbance": {"h": h}}
        archive = work / "case.ssp"
        with zipfile.ZipFile(archive, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("SystemStructure.ssd", _ssd(scenario.name, components, connections, h, n * h))
            for component, path in fmus.items():
                zf.write(path, f"resources/{component}.fmu")
                zf.writestr(f"resources/{component}.ssv", _ssv(parameters[component]))
        os.replace(archive, out)
    return out


def _controller_parameters(fmu: Path) -> dict[str, float]:
    """The controller FMU's parameters and their start values (the scenario's)."""
    from fmpy import read_model_description

    return {v.name: float(v.start) for v in read_model_description(str(fmu)).modelVariables
            if v.causality == "parameter"}


def _disturbance_rows(scenario: Scenario, setup, n: int):
    """Per-step d*_ext of the run (the bench's own values), or None when the plant gets none."""
    from ..run import disturbance_input

    d_input = disturbance_input(scenario)
    if d_input is None or not any(role in setup.variables for role in _D_EXT):
        return None
    zero = (0.0, 0.0, 0.0, 0.0)
    return [tuple(d_input.d_ext(k) or zero) for k in range(n)]

