"""Which plant a scenario runs: a built-in model or any FMU, and how the bench's roles map onto it.

A scenario's ``[plant]`` table (docs/scenarios.md) names a built-in model (``model = "wmr"``,
the default, or ``"dynamic_car"``) or an FMI 2.0 / 3.0 co-simulation FMU (``fmu = PATH``,
relative to the scenario file), maps bench roles onto the FMU's variable names
(``[plant.variables]``) and gives start values by FMU name (``[plant.start]``).
:func:`validate_plant` checks all of it against the model description before anything runs,
each refusal reading ``FILE: key: got X, expected Y``; :func:`plant_setup` turns the validated
table into what :class:`orchestration.plant.FmuPlant` takes.
"""

from __future__ import annotations

import platform
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .scenario import Scenario, ScenarioError, is_number

__all__ = ["ROLES", "REQUIRED_ROLES", "ROBOT_ROLES", "PlantSetup", "validate_plant", "plant_setup",
           "read_description", "BUILTIN_PROFILE_MODELS"]

#: Every bench role and the causality its FMU variable must have.
ROLES: dict[str, str] = {
    "v1": "input", "v2": "input",
    "x": "output", "y": "output", "theta": "output", "phi": "output",
    "l": "parameter", "phi_max": "parameter", "x0": "parameter", "y0": "parameter",
    "theta0": "parameter", "phi0": "parameter",
    "d1_ext": "input", "d2_ext": "input", "d3_ext": "input", "d4_ext": "input",
    "d1": "output", "d2": "output", "d3": "output", "d4": "output",
}
#: Roles a plant must map: the commands in, the pose and steering angle out.
REQUIRED_ROLES = ("v1", "v2", "x", "y", "theta", "phi")
#: Roles that are ``robot.*`` keys: a mapped one gets the scenario's ``robot.<role>`` value.
ROBOT_ROLES = ("l", "phi_max", "x0", "y0", "theta0", "phi0")
#: Built-in models whose FMU evaluates the disturbance profile itself (parameters ``d1_bias`` ...).
BUILTIN_PROFILE_MODELS = ("wmr",)
_REAL_TYPES = ("Real", "Float64")


@dataclass(frozen=True)
class PlantSetup:
    """What the plant adapter needs for one scenario (see :func:`plant_setup`).

    Attributes
    ----------
    model : str or None
        Built-in model name, or None for a user FMU.
    fmu : str or None
        Absolute path of a user FMU (None: the built-in model's FMU, built on demand).
    variables : dict of str to str
        Bench role -> FMU variable name.
    parameters : dict of str to float
        Values set before initialization, by FMU variable name: mapped ``robot.*`` keys, the
        built-in disturbance profile, then ``[plant.start]`` (which wins).
    profile_in_fmu : bool
        True when the FMU evaluates the disturbance profile itself (built-in ``wmr``); False
        when the bench samples it every step into the ``d*_ext`` inputs.
    """

    model: str | None
    fmu: str | None
    variables: dict[str, str]
    parameters: dict[str, float]
    profile_in_fmu: bool = field(default=False)

    def fmu_path(self, fmi: int) -> Path:
        """The FMU file: the user's, or the built-in model's for FMI version ``fmi``."""
        if self.fmu is not None:
            return Path(self.fmu)
        import plant_fmu

        return plant_fmu.fmu_path(fmi, model=self.model)

    def describe(self, fmi: int) -> dict[str, Any]:
        """The plant side of metrics.json's ``model`` block."""
        return {"model": self.model, "fmu": str(self.fmu_path(fmi)) if self.fmu else None,
                "fmi": fmi if self.fmu is None else None, "variables": dict(self.variables),
                "parameters": dict(self.parameters),
                "disturbance_profile": "fmu" if self.profile_in_fmu else "bench_d_ext"}


@dataclass(frozen=True)
class _Variable:
    name: str
    causality: str
    type: str                         # "Real" (FMI 2), "Float64" (FMI 3), "Integer", ...


@dataclass(frozen=True)
class _Description:
    """The parts of a model description the checks read."""

    label: str                        # how messages name the plant
    fmi_version: str
    variables: dict[str, _Variable]
    can_handle_variable_step: bool
    fixed_internal_step: float | None
    default_step: float | None
    starts: dict[str, float] = field(default_factory=dict)   # built-in models: config.h defaults


def _builtin_description(model: str) -> _Description:
    from plant_fmu.build import model_info, read_variables

    info = model_info(model)
    rows = read_variables(model=model)
    variables = {v.name: _Variable(v.name, v.causality, "Real")
                 for v in rows}
    return _Description(f"the built-in {model} model ({info.identifier}.fmu)", "2.0", variables, True, None, None,
                        {v.name: v.start for v in rows})


def _platform_binary(fmi_version: str, identifier: str) -> str:
    machine = platform.machine().lower()
    machine = {"amd64": "x86_64", "arm64": "aarch64"}.get(machine, machine)
    system = platform.system().lower()
    if fmi_version.startswith("3"):
        return f"binaries/{machine}-{system}/{identifier}.so"
    return f"binaries/{system}{64 if machine in ('x86_64', 'aarch64') else 32}/{identifier}.so"


def read_description(path: Path, source: str) -> _Description:
    """Read and check an FMU file's model description; refusals name ``plant.fmu``.

    Raises
    ------
    ScenarioError
        If the file is missing, not an FMU, not FMI 2.0 / 3.0, not co-simulation, or has no
        binary for this platform.
    """
    import fmpy


    shown = str(path)
    if not path.is_file():
        raise ScenarioError(source, "plant.fmu", shown, "an existing FMU file (no such file)")
    if not zipfile.is_zipfile(path):
        raise ScenarioError(source, "plant.fmu", shown, "an FMU (a zip archive), not another kind of file")
    with zipfile.ZipFile(path) as archive:
        names = set(archive.namelist())
    if "modelDescription.xml" not in names:
        raise ScenarioError(source, "plant.fmu", shown, "an FMU (a zip archive with modelDescription.xml at its root)")
    try:
        description = fmpy.read_model_description(str(path), validate=False)
    except Exception as exc:  # fmpy raises bare Exception / lxml errors for a broken description
        raise ScenarioError(source, "plant.fmu", shown, f"a readable modelDescription.xml ({exc})") from None
    version = description.fmiVersion or "?"
    if not (version == "2.0" or version.startswith("3.")):
        raise ScenarioError(source, "plant.fmu", shown, f"an FMU of FMI 2.0 or 3.0 (this one is FMI {version})")
    cs = description.coSimulation
    if cs is None:
        raise ScenarioError(source, "plant.fmu", shown,
                            "a co-simulation FMU (its modelDescription.xml has no <CoSimulation>)")
    binary = _platform_binary(version, cs.modelIdentifier)
    if binary not in names:
        raise ScenarioError(source, "plant.fmu", shown, f"an FMU with a binary for this platform ({binary} is missing)")
    variables = {v.name: _Variable(v.name, v.causality, v.type) for v in description.modelVariables}
    experiment = description.defaultExperiment
    default_step = float(experiment.stepSize) if experiment is not None and experiment.stepSize else None
    fixed = getattr(cs, "fixedInternalStepSize", None)
    return _Description(f"FMU {path.name}", version, variables, bool(cs.canHandleVariableCommunicationStepSize),
                        float(fixed) if fixed else None, default_step)


def _resolve_fmu(value: Any, source: str, base_dir: Path) -> Path:

    if not isinstance(value, str) or not value:
        raise ScenarioError(source, "plant.fmu", value, "a path to an .fmu file (relative to the scenario file)")
    path = Path(value).expanduser()
    return (path if path.is_absolute() else base_dir / path).resolve()


def _names_with(description: _Description, causality: str) -> str:
    names = sorted(v.name for v in description.variables.values()
                   if v.causality == causality and v.type in _REAL_TYPES)
    return ", ".join(repr(n) for n in names[:12]) + (", ..." if len(names) > 12 else "") if names else "none"


def _check_variable(description: _Description, name: Any, causalities: tuple[str, ...], key: str,
                    source: str, what: str) -> None:
    if not isinstance(name, str) or not name:
        raise ScenarioError(source, key, name, f"the name of {what} of {description.label}")
    variable = description.variables.get(name)
    if variable is None:
        raise ScenarioError(source, key, name, f"{what} of {description.label}, which has no variable {name!r} "
                            f"({causalities[0]}s: {_names_with(description, causalities[0])})")
    if variable.causality not in causalities:
        raise ScenarioError(source, key, name, f"{what} of {description.label}: {name!r} has causality "
                            f"{variable.causality!r}, expected {' or '.join(repr(c) for c in causalities)}")
    if variable.type not in _REAL_TYPES:
        expected = "Float64" if description.fmi_version.startswith("3") else "Real"
        raise ScenarioError(source, key, name, f"{what} of {description.label} of type {expected}: "
                            f"{name!r} is {variable.type}")


def _role_mapping(given: Mapping[str, str], description: _Description, builtin: bool) -> dict[str, str]:
    """A built-in model maps every role it has to the variable of that name; a user FMU maps
    only what the scenario names. ``given`` (``[plant.variables]``) overrides either."""
    return {role: role for role in ROLES if builtin and role in description.variables} | dict(given)


def _mapping(plant: dict, description: _Description, builtin: bool, source: str) -> dict[str, str]:
    given = plant["variables"]
    if not isinstance(given, Mapping):
        raise ScenarioError(source, "plant.variables", given, "a table of bench role = FMU variable name")
    for role in given:
        if role not in ROLES:
            raise ScenarioError(source, f"plant.variables.{role}", given[role],
                                "a bench role (one of: " + ", ".join(ROLES) + ")")
    mapping = _role_mapping(given, description, builtin)
    for role, name in mapping.items():
        _check_variable(description, name, (ROLES[role],), f"plant.variables.{role}", source,
                        f"the {ROLES[role]} that is {role}")
    for role in REQUIRED_ROLES:
        if role not in mapping:
            raise ScenarioError.from_message(
                source, f"plant.variables.{role}: got no mapping, expected the name of the {ROLES[role]} of "
                        f"{description.label} that is {role} (a required role; {ROLES[role]}s: "
                        f"{_names_with(description, ROLES[role])})")
    seen: dict[str, str] = {}
    for role, name in mapping.items():
        if name in seen:
            raise ScenarioError(source, f"plant.variables.{role}", name,
                                f"a variable no other role maps (plant.variables.{seen[name]} maps it too)")
        seen[name] = role
    return mapping


def _check_start(plant: dict, description: _Description, source: str) -> None:
    start = plant["start"]
    if not isinstance(start, Mapping):
        raise ScenarioError(source, "plant.start", start, "a table of FMU variable name = start value")
    for name, value in start.items():
        key = f"plant.start.{name}"
        _check_variable(description, name, ("parameter", "input"), key, source, "a parameter or input")
        if not is_number(value):
            raise ScenarioError(source, key, value, "a finite number")
        start[name] = float(value)


def _check_step(data: dict, description: _Description, start: Mapping[str, float], builtin: bool,
                source: str) -> None:
    step = data["simulation"]["step"]

    def multiple(of: float) -> bool:
        n = round(step / of)
        return n >= 1 and abs(n * of - step) <= 1e-9 * step

    if builtin:
        h_int = start.get("h_int", description.starts["h_int"])
        if not h_int > 0.0:
            raise ScenarioError(source, "plant.start.h_int", h_int, "an internal step > 0 s")
        if not multiple(h_int):
            raise ScenarioError(source, "simulation.step", step,
                                f"a whole multiple of the internal step h_int = {h_int:g} of {description.label}")
    if description.fixed_internal_step is not None and not multiple(description.fixed_internal_step):
        raise ScenarioError(source, "simulation.step", step,
                            f"a whole multiple of the fixedInternalStepSize = {description.fixed_internal_step:g} "
                            f"of {description.label}")
    if not description.can_handle_variable_step and description.default_step is not None \
            and abs(step - description.default_step) > 1e-12 * description.default_step:
        raise ScenarioError(source, "simulation.step", step,
                            f"{description.default_step:g}, the DefaultExperiment stepSize of {description.label}, "
                            f"which cannot handle variable communication step sizes")


def _check_disturbance_roles(data: dict, mapping: Mapping[str, str], profile_in_fmu: bool,
                             label: str, source: str) -> None:
    """A disturbance the scenario asks for must reach the plant: refuse it by name otherwise."""

    scenario = Scenario(data=data, source=source)
    if not profile_in_fmu:
        for channel, profile in scenario.disturbance_profiles().items():
            if (profile["bias"] != 0.0 or profile["amp"] != 0.0) and f"{channel}_ext" not in mapping:
                raise ScenarioError(
                    source, "disturbance.kind", data["disturbance"]["kind"],
                    f"a plant that takes {channel}: {label} has no built-in disturbance profile, so the bench "
                    f"feeds {channel} through an input; map plant.variables.{channel}_ext to it")
    step = scenario.disturbance_step()
    if step is not None:
        for i, value in enumerate(step[1]):
            channel = f"d{i + 1}"
            if value != 0.0 and f"{channel}_ext" not in mapping:
                raise ScenarioError(
                    source, "disturbance.step_value", data["disturbance"]["step_value"],
                    f"a plant that takes {channel}: {label} maps no input to {channel}_ext "
                    f"(map plant.variables.{channel}_ext, or set this channel's step to 0)")


def validate_plant(data: dict, source: str, base_dir: Path) -> None:
    """Check the scenario's ``[plant]`` against the model description, in place.

    A user FMU's path is replaced by its absolute path, so that the resolved scenario (its
    ``scenario.toml``, a sweep's worker processes) finds it from anywhere.

    Raises
    ------
    ScenarioError
        Naming the key: ``plant.model``, ``plant.fmu``, ``plant.variables.<role>``,
        ``plant.start.<name>``, ``simulation.step`` or the disturbance key that cannot be fed.
    """
    from plant_fmu.build import MODELS

    plant = data["plant"]
    if plant["fmu"] is not None:
        if plant["model"] is not None:
            raise ScenarioError(source, "plant.model", plant["model"],
                                "no plant.model together with plant.fmu (the FMU is the model)")
        path = _resolve_fmu(plant["fmu"], source, base_dir)
        description = read_description(path, source)
        plant["fmu"] = str(path)
        builtin = False
    else:
        model = "wmr" if plant["model"] is None else plant["model"]
        if model not in MODELS:
            raise ScenarioError(source, "plant.model", model,
                                "a built-in model (one of: " + ", ".join(repr(m) for m in MODELS) + ")")
        description = _builtin_description(model)
        builtin = True
    mapping = _mapping(plant, description, builtin, source)
    _check_start(plant, description, source)
    _check_step(data, description, plant["start"], builtin, source)
    profile_in_fmu = builtin and (plant["model"] or "wmr") in BUILTIN_PROFILE_MODELS
    _check_disturbance_roles(data, mapping, profile_in_fmu, description.label, source)


def plant_setup(data: Mapping[str, Any]) -> PlantSetup:
    """The plant of a validated scenario table, ready for :class:`orchestration.plant.FmuPlant`."""

    plant = data["plant"]
    builtin = plant["fmu"] is None
    model = (plant["model"] or "wmr") if builtin else None
    description = _builtin_description(model) if builtin else None
    mapping = _role_mapping(plant["variables"], description, builtin)
    robot = data["robot"]
    parameters = {mapping[role]: float(robot[role]) for role in ROBOT_ROLES if role in mapping}
    profile_in_fmu = model in BUILTIN_PROFILE_MODELS
    if profile_in_fmu:
        for channel, profile in Scenario(data=dict(data)).disturbance_profiles().items():
            for key, value in profile.items():
                parameters[f"{channel}_{key}"] = float(value)
    parameters.update({name: float(value) for name, value in plant["start"].items()})
    return PlantSetup(model=model, fmu=plant["fmu"], variables=mapping, parameters=parameters,
                      profile_in_fmu=profile_in_fmu)

