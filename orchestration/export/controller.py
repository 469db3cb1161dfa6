"""The controller FMU: a scenario's built-in law, gains, robot model and reference in one component.

The FMU compiles the bench's own control math (``controller_service/native``) with the FMI
glue (``plant_fmu/c``) and the controller model (``plant_fmu/models/controller/model.c``);
this module writes its ``config.h`` (the variable table, with the scenario's values as start
values) and, for a waypoint reference, ``resources/reference.txt`` (the spline's pieces).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path

from controller_service import native
from controller_service.laws import DIAGNOSTIC_FIELDS, LAWS, is_builtin
from controller_service.references import Waypoints

from ..scenario import Scenario, ScenarioError

__all__ = ["ExportError", "export_controller", "controller_spec", "IDENTIFIER", "INPUTS", "OUTPUTS", "FMI_VERSIONS"]

#: The FMU's model identifier (its library is WmrController.so).
IDENTIFIER = "WmrController"
INPUTS = (("x", "m", "Measured rear-axle position x"), ("y", "m", "Measured rear-axle position y"),
          ("theta", "rad", "Measured heading"), ("phi", "rad", "Measured steering angle"))
OUTPUTS = (("v1", "m/s", "Drive speed command, held over the step"),
           ("v2", "rad/s", "Steering rate command, held over the step"),
           *((name, "", f"Diagnostic {name} of the law (NaN where it has none)") for name in DIAGNOSTIC_FIELDS))
FMI_VERSIONS = (2, 3)
_LAW_NUMBERS = {"hc": 0, "fc": 1, "ftc": 2}
_NATIVE_SOURCES = ("robot.c", "references.c", "laws/hc.c", "laws/fc.c", "laws/ftc.c")


class ExportError(ScenarioError):
    """A scenario that cannot be exported; the message names the key and why (exit 2)."""


@dataclass(frozen=True)
class _Variable:
    name: str
    causality: str
    unit: str
    start: float
    description: str


def _law(scenario: Scenario):
    kind = scenario.controller_kind
    if not is_builtin(kind):
        raise ExportError(scenario.source, "controller.kind", kind,
                          f"a built-in law ({', '.join(sorted(LAWS))}): a user law is Python and cannot run "
                          "inside an FMU")
    return LAWS[kind](scenario.gains, scenario.geometry, scenario.step)


def _variables(scenario: Scenario, law, reference) -> tuple[list[_Variable], dict[str, int]]:
    """The table, in its sections, and the first value reference of each."""
    x0, y0, theta0, phi0 = scenario.initial_state()
    geometry = scenario.geometry
    rows = [_Variable("time", "INDEPENDENT", "s", 0.0, "Simulation time")]
    for (name, unit, description), start in zip(INPUTS, (x0, y0, theta0, phi0)):
        rows.append(_Variable(name, "INPUT", unit, start, description))
    first = {"DIAGNOSTICS": len(rows) + 2}
    rows += [_Variable(name, "OUTPUT", unit, 0.0, description) for name, unit, description in OUTPUTS]
    rows += [_Variable("l", "PARAMETER", "m", geometry.l, "Wheelbase of the controller's robot model (> 0)"),
             _Variable("delta", "PARAMETER", "m", geometry.delta, "Look-ahead distance of the output zeta (!= 0)"),
             _Variable("phi_max", "PARAMETER", "rad", geometry.phi_max, "Steering limit (0 < phi_max < pi/2)"),
             _Variable("h", "PARAMETER", "s", scenario.step, "Control period: the only communication step accepted")]
    first["GAINS"] = len(rows)
    for name, _ in law.native_gains._fields_:
        rows.append(_Variable(name, "PARAMETER", "", getattr(law.gains, name), f"Gain {name} of {law.kind.upper()}"))
    first["REFERENCE"] = len(rows)
    if not isinstance(reference, Waypoints):
        for name, value in reference.parameters().items():
            rows.append(_Variable(f"reference_{name}", "PARAMETER", "", value,
                                  f"Parameter {name} of the {reference.kind} reference"))
    first["STATE"] = len(rows)
    law.reset()
    for name, value in law.state_fields().items():
        rows.append(_Variable(f"state_{name}", "LOCAL", "", value, f"The law's internal state: {name}"))
    return rows, first


def _config_h(scenario: Scenario, law, reference) -> str:
    rows, first = _variables(scenario, law, reference)
    table = " \\\n".join(
        f'    X({vr:2d}, {row.name}, {row.causality}, "{row.unit}", {float(row.start)!r}, "{row.description}")'
        for vr, row in enumerate(rows))
    n_gains = first["REFERENCE"] - first["GAINS"]
    gain_names = ", ".join(f'"{row.name}"' for row in rows[first["GAINS"]:first["REFERENCE"]])
    body = f"""/*
 * config.h - the variables of the controller FMU exported from {scenario.source}
 * ({law.kind.upper()}, {reference.kind} reference). Written by orchestration/export/controller.py.
 *
 * X(valueReference, name, causality, unit, start, description)
 */
#ifndef MODEL_CONFIG_H
#define MODEL_CONFIG_H

#define MODEL_NAME "{IDENTIFIER}"
#define INSTANTIATION_TOKEN "{{TOKEN}}"

#define CONTROLLER_LAW {_LAW_NUMBERS[law.native_name]}
#define REFERENCE_KIND {native.KINDS[reference.kind]}
{"#define MODEL_USES_RESOURCES 1" if isinstance(reference, Waypoints) else ""}
#define VR_DIAGNOSTICS_FIRST {first["DIAGNOSTICS"]}
#define VR_GAINS_FIRST {first["GAINS"]}
#define N_GAINS {n_gains}
#define GAIN_NAMES {{{gain_names}}}
#define VR_REFERENCE_FIRST {first["REFERENCE"]}
#define N_REFERENCE_PARAMETERS {first["STATE"] - first["REFERENCE"]}
#define VR_STATE_FIRST {first["STATE"]}

#define MODEL_VARIABLES(X) \\
{table}

#define CAUSALITY_INDEPENDENT 0
#define CAUSALITY_PARAMETER   1
#define CAUSALITY_INPUT       2
#define CAUSALITY_OUTPUT      3
#define CAUSALITY_LOCAL       4

#define VR_ENUM_ENTRY(vr, name, causality, unit, start, description) VR_##name = vr,
enum ValueReference {{ MODEL_VARIABLES(VR_ENUM_ENTRY) N_VARIABLES }};
#undef VR_ENUM_ENTRY

#endif /* MODEL_CONFIG_H */
"""
    # the token names this exact table: an FMU whose variables differ has another one
    token = "{" + str(uuid.UUID(hashlib.sha256(body.encode()).hexdigest()[:32])) + "}"
    return body.replace("{TOKEN}", token)


def _waypoint_resource(reference: Waypoints) -> bytes:
    """The spline's pieces as text (repr: every double reads back to itself)."""
    pieces = reference.pieces()
    lines = [f"pieces {len(pieces)} {reference.t_start!r} {reference.t_end!r} {reference.time_tolerance!r}"]
    lines += [" ".join(repr(float(v)) for v in (start, *x_coeffs, *y_coeffs)) for start, x_coeffs, y_coeffs in pieces]
    return ("\n".join(lines) + "\n").encode("ascii")


def controller_spec(scenario: Scenario, build_dir: Path):
    """The :class:`plant_fmu.build.ModelSpec` of the scenario's controller FMU (its config.h written to ``build_dir``).

    Raises
    ------
    ExportError
        For a user law.
    """
    from plant_fmu.build import MODELS_DIR, ModelInfo, ModelSpec

    law = _law(scenario)
    reference = scenario.reference()
    config = build_dir / "config.h"
    config.write_text(_config_h(scenario, law, reference), encoding="utf-8")
    info = ModelInfo("controller", IDENTIFIER, f"{law.kind.upper()} tracking controller of the wheeled mobile robot "
                     f"with its {reference.kind} reference (wmr-cosim, scenario {scenario.name})")
    resources = (("reference.txt", _waypoint_resource(reference)),) if isinstance(reference, Waypoints) else ()
    return ModelSpec(
        info=info, config_header=config, model_source=MODELS_DIR / "controller" / "model.c",
        extra_sources=tuple((native.HERE / name, name) for name in _NATIVE_SOURCES),
        extra_headers=((native.HERE / "wmr_control.h", "wmr_control.h"),), include_dirs=(native.HERE,),
        resources=resources, variable_step=False, compiler_flags=native.MATH_FLAGS,
        default_experiment={"startTime": 0.0, "stopTime": scenario.n_steps * scenario.step,
                            "stepSize": scenario.step})


def export_controller(scenario: Scenario, out: str | os.PathLike, *, fmi_version: int = 2) -> Path:
    """Write the scenario's controller as an FMI ``fmi_version`` co-simulation FMU to ``out``.

    Parameters
    ----------
    scenario : Scenario
        A validated scenario with a built-in law.
    out : path
        The FMU file to write (its folder is created); replaced atomically.
    fmi_version : {2, 3}, default 2

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    ExportError
        For a user law or an FMI version other than 2 or 3.
    """
    from plant_fmu.build import build_fmu

    if fmi_version not in FMI_VERSIONS:
        raise ExportError("--fmi-version", "fmi_version", fmi_version, "2 or 3")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".wmr-export-", dir=out.parent) as work:
        work_dir = Path(work)
        spec = controller_spec(scenario, work_dir)
        built = build_fmu(work_dir / "fmu", fmi_version, model=spec)
        shutil.move(str(built), str(work_dir / "done.fmu"))
        os.replace(work_dir / "done.fmu", out)
    return out
