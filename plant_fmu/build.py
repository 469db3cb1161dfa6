"""Build FMUs (FMI 2.0 or 3.0 Co-Simulation) from their C sources: the plants, and components.

Per-model layout, as the Reference FMUs: ``models/<model>/config.h`` (the
variable table) and ``models/<model>/model.c`` (the equations and three
hooks) compiled with the FMI glue shared by every model in ``c/``
(``model.h``, ``instance.{h,c}``, ``fmi2.c``, ``fmi3.c``). The variables are
declared once, in ``config.h``; this module parses that table to write
``modelDescription.xml`` so that the C code and the XML cannot disagree. The
shared library is compiled with the system C compiler against the FMI headers
that ship inside fmpy.

The built-in plants (:data:`MODELS`) have their ``config.h`` here. A component
FMU (the controller, the sensor of an exported SSP) is built from a
:class:`ModelSpec`: its ``model.c`` under ``models/``, a ``config.h`` its
exporter wrote, and any further C sources, include folders and resources.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pathlib
import platform
import re
import shlex
import shutil
import subprocess
import tempfile
import zipfile
from xml.sax.saxutils import escape, quoteattr

MODEL_IDENTIFIER = "WMR"
#: The FMI glue shared by every model.
SOURCE_DIR = pathlib.Path(__file__).resolve().parent / "c"
#: One directory per model, holding its ``config.h`` and ``model.c``.
MODELS_DIR = pathlib.Path(__file__).resolve().parent / "models"
#: Files of a build that come from the model's directory; the rest from ``SOURCE_DIR``.
MODEL_FILES = ("config.h", "model.c")
COMPILER_FLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-Werror")
LINKER_FLAGS = ("-lm",)
HEADERS = ("config.h", "model.h", "instance.h")
COMMON_SOURCES = ("model.c", "instance.c")
GLUE_SOURCE = {2: "fmi2.c", 3: "fmi3.c"}
DEFAULT_EXPERIMENT = {"startTime": 0.0, "stopTime": 20.0, "stepSize": 1e-3}
CACHE_ENV_VAR = "WMR_COSIM_CACHE"
INSTALL_HINT = "install a C compiler, e.g. `apt-get install gcc` (Debian/Ubuntu)"

# The unit of each variable's unit string, as SI base-unit exponents.
BASE_UNITS = {
    "s": {"s": 1},
    "m": {"m": 1},
    "m/s": {"m": 1, "s": -1},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "s2/m": {"s": 2, "m": -1},
}


@dataclasses.dataclass(frozen=True)
class ModelInfo:
    """A built-in plant model: its directory under ``MODELS_DIR`` and its FMU's names.

    Attributes
    ----------
    name : str
        Model name (the directory, and ``plant.model`` of a scenario).
    identifier : str
        FMI model identifier: the FMU is ``<identifier>.fmu``, its library ``<identifier>.so``.
    description : str
        ``description`` attribute of the model description.
    """

    name: str
    identifier: str
    description: str


#: The built-in models, by ``plant.model`` name.
MODELS = {
    "wmr": ModelInfo("wmr", MODEL_IDENTIFIER, "Car-like wheeled mobile robot kinematics with disturbances, "
                     "classical RK4 with a fixed internal step"),
    "dynamic_car": ModelInfo("dynamic_car", "DynamicCar", "Car-like robot with first-order actuator lags on "
                             "drive speed and steering rate and lateral tyre slip, classical RK4 with a fixed "
                             "internal step"),
}


class PlantBuildError(RuntimeError):
    """Building the FMU failed (compile error, bad source table, ...)."""


class CompilerNotFoundError(PlantBuildError):
    """No C compiler could be found to build the FMU."""


@dataclasses.dataclass(frozen=True)
class Variable:
    """One row of the variable table in ``c/config.h``.

    Attributes
    ----------
    value_reference : int
        FMI value reference (the same in the FMI 2 and FMI 3 builds).
    name : str
        Variable name as it appears in modelDescription.xml.
    causality : str
        ``"independent"``, ``"parameter"``, ``"input"``, ``"output"`` or ``"local"`` (internal
        state kept in the variable store, so FMU-state snapshots carry it).
    unit : str
        Unit string (one of ``BASE_UNITS``).
    start : float
        Start (default) value; not written for outputs and the independent variable.
    description : str
        Human-readable description.
    """

    value_reference: int
    name: str
    causality: str
    unit: str
    start: float
    description: str


_VARIABLE_ROW = re.compile(
    r'X\(\s*(\d+)\s*,\s*(\w+)\s*,\s*(INDEPENDENT|PARAMETER|INPUT|OUTPUT|LOCAL)\s*,\s*"([^"]*)"\s*,'
    r'\s*([-+0-9.eE]+)\s*,\s*"([^"]*)"\s*\)'
)
_TOKEN = re.compile(r'#define\s+INSTANTIATION_TOKEN\s+"([^"]+)"')


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """What an FMU is built from.

    Attributes
    ----------
    info : ModelInfo
        Identifier and description.
    config_header : pathlib.Path
        The ``config.h`` with the variable table.
    model_source : pathlib.Path
        The ``model.c`` with the hooks.
    extra_sources : tuple of (pathlib.Path, str)
        Further C files compiled into the library, each with its name under ``sources/``.
    extra_headers : tuple of (pathlib.Path, str)
        Headers shipped under ``sources/`` with them.
    include_dirs : tuple of pathlib.Path
        Folders searched for the extra sources' headers.
    resources : tuple of (str, bytes)
        Files of ``resources/``: name and content.
    variable_step : bool
        ``canHandleVariableCommunicationStepSize``.
    default_experiment : dict
        ``startTime``, ``stopTime``, ``stepSize`` of ``DefaultExperiment``.
    compiler_flags : tuple of str
        Flags beyond :data:`COMPILER_FLAGS`.
    """

    info: ModelInfo
    config_header: pathlib.Path
    model_source: pathlib.Path
    extra_sources: tuple = ()
    extra_headers: tuple = ()
    include_dirs: tuple = ()
    resources: tuple = ()
    variable_step: bool = True
    default_experiment: dict = dataclasses.field(default_factory=lambda: dict(DEFAULT_EXPERIMENT))
    compiler_flags: tuple = ()


def builtin_spec(model: str) -> ModelSpec:
    """The :class:`ModelSpec` of a built-in plant model."""
    info = model_info(model)
    return ModelSpec(info, MODELS_DIR / info.name / "config.h", MODELS_DIR / info.name / "model.c")


def model_info(model: str) -> ModelInfo:
    """The built-in model named ``model``; a ``ValueError`` names the known ones otherwise."""
    if model not in MODELS:
        raise ValueError(f"unknown plant model {model!r}; built-in models are: {', '.join(MODELS)}")
    return MODELS[model]


def source_path(name: str, model: str = "wmr") -> pathlib.Path:
    """Path of source file ``name`` of a build of ``model`` (its own directory or the shared glue)."""
    return MODELS_DIR / model_info(model).name / name if name in MODEL_FILES else SOURCE_DIR / name


def read_variables(config_header: pathlib.Path | None = None, *, model: str = "wmr") -> list[Variable]:
    """Parse the variable table of ``config.h``.

    Parameters
    ----------
    config_header : pathlib.Path, optional
        Path to ``config.h``; default: the one of ``model``.
    model : str
        Built-in model whose ``config.h`` to read (default ``"wmr"``).

    Returns
    -------
    list of Variable
        The variables ordered by value reference.

    Raises
    ------
    PlantBuildError
        If the value references are not contiguous from 0 or a name repeats.
    """
    config_header = source_path("config.h", model) if config_header is None else config_header
    text = config_header.read_text(encoding="utf-8")
    variables = [
        Variable(int(vr), name, causality.lower(), unit, float(start), description)
        for vr, name, causality, unit, start, description in _VARIABLE_ROW.findall(text)
    ]
    references = [v.value_reference for v in variables]
    if references != list(range(len(variables))):
        raise PlantBuildError(f"{config_header}: value references must be 0..N-1 in order, got {references}")
    names = [v.name for v in variables]
    if len(set(names)) != len(names):
        raise PlantBuildError(f"{config_header}: duplicate variable names in {names}")
    unknown_units = {v.unit for v in variables} - BASE_UNITS.keys() - {""}
    if unknown_units:
        raise PlantBuildError(f"{config_header}: units without a definition: {sorted(unknown_units)}")
    return variables


def read_instantiation_token(config_header: pathlib.Path | None = None, *, model: str = "wmr") -> str:
    """Return the GUID / instantiationToken declared in ``config.h`` (default: ``model``'s)."""
    config_header = source_path("config.h", model) if config_header is None else config_header
    match = _TOKEN.search(config_header.read_text(encoding="utf-8"))
    if match is None:
        raise PlantBuildError(f"{config_header}: no INSTANTIATION_TOKEN definition")
    return match.group(1)


def source_files(fmi: int) -> list[str]:
    """C files (headers and sources) that make up the build for FMI version ``fmi``."""
    _check_fmi_version(fmi)
    return [*HEADERS, *COMMON_SOURCES, GLUE_SOURCE[fmi]]


def _check_fmi_version(fmi: int) -> None:
    if fmi not in GLUE_SOURCE:
        raise ValueError(f"fmi must be 2 or 3, got {fmi!r}")


def _machine() -> str:
    machine = platform.machine().lower()
    if machine in ("x86_64", "amd64"):
        return "x86_64"
    if machine in ("aarch64", "arm64"):
        return "aarch64"
    raise PlantBuildError(f"unsupported machine {platform.machine()!r}: expected x86_64 or aarch64")


def binary_directory(fmi: int) -> str:
    """Platform directory under ``binaries/`` that fmpy loads the library from.

    FMI 2 names 64-bit Linux ``linux64`` whatever the CPU (fmpy does the same
    on aarch64); FMI 3 uses the ``<arch>-linux`` platform tuple.
    """
    _check_fmi_version(fmi)
    if platform.system() != "Linux":
        raise PlantBuildError(f"building the FMU is supported on Linux only, not {platform.system()}")
    return "linux64" if fmi == 2 else f"{_machine()}-linux"


def _format_real(value: float) -> str:
    return repr(float(value))


def _unit_definitions_xml() -> str:
    lines = ["  <UnitDefinitions>"]
    for unit, exponents in BASE_UNITS.items():
        attributes = " ".join(f'{base}="{exponent}"' for base, exponent in exponents.items())
        lines.append(f'    <Unit name="{unit}">\n      <BaseUnit {attributes}/>\n    </Unit>')
    lines.append("  </UnitDefinitions>")
    return "\n".join(lines)


def _default_experiment_xml(experiment: dict = DEFAULT_EXPERIMENT) -> str:
    attributes = " ".join(f'{key}="{_format_real(value)}"' for key, value in experiment.items())
    return f"  <DefaultExperiment {attributes}/>"


def _variability(variable: Variable) -> str:
    return {"parameter": "fixed", "local": "discrete"}.get(variable.causality, "continuous")


def _spec(model: str | ModelSpec) -> ModelSpec:
    return model if isinstance(model, ModelSpec) else builtin_spec(model)


def _compiled_names(spec: ModelSpec, fmi: int) -> list[str]:
    return [*COMMON_SOURCES, GLUE_SOURCE[fmi], *(name for _, name in spec.extra_sources)]


def _attributes(variable: Variable) -> str:
    """The attributes FMI 2 and FMI 3 share: name, reference, description, causality, variability, initial."""
    attributes = (f'name="{variable.name}" valueReference="{variable.value_reference}" '
                  f'description={quoteattr(variable.description)} causality="{variable.causality}" '
                  f'variability="{_variability(variable)}"')
    if variable.causality in ("parameter", "local"):
        attributes += ' initial="exact"'
    return attributes


def _has_start(variable: Variable) -> bool:
    return variable.causality in ("parameter", "input", "local")


def model_description_fmi2(variables: list[Variable], guid: str, model: str | ModelSpec = "wmr") -> str:
    """Return the FMI 2.0 ``modelDescription.xml`` text of ``model`` (a built-in name or a spec)."""
    spec = _spec(model)
    info = spec.info
    source_list = "\n".join(f'        <File name="{name}"/>' for name in _compiled_names(spec, 2))
    scalar_variables = []
    for variable in variables:
        attributes = _attributes(variable)
        real = f'<Real unit="{escape(variable.unit)}"' if variable.unit else "<Real"
        if _has_start(variable):
            real += f' start="{_format_real(variable.start)}"'
        scalar_variables.append(
            f"    <!-- {variable.value_reference + 1} -->\n"
            f"    <ScalarVariable {attributes}>\n      {real}/>\n    </ScalarVariable>"
        )
    # FMI 2 refers to variables by their 1-based position in ModelVariables.
    outputs = "\n".join(
        f'      <Unknown index="{v.value_reference + 1}"/>' for v in variables if v.causality == "output"
    )
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="{info.identifier}"
  description={quoteattr(info.description)}
  guid="{guid}"
  generationTool="wmr-cosim plant_fmu.build"
  variableNamingConvention="structured"
  numberOfEventIndicators="0">
  <CoSimulation
    modelIdentifier="{info.identifier}"
    canHandleVariableCommunicationStepSize="{str(spec.variable_step).lower()}"
    canNotUseMemoryManagementFunctions="true"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="true">
    <SourceFiles>
{source_list}
    </SourceFiles>
  </CoSimulation>
{_unit_definitions_xml()}
{_default_experiment_xml(spec.default_experiment)}
  <ModelVariables>
{chr(10).join(scalar_variables)}
  </ModelVariables>
  <ModelStructure>
    <Outputs>
{outputs}
    </Outputs>
    <InitialUnknowns>
{outputs}
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""


def model_description_fmi3(variables: list[Variable], instantiation_token: str, model: str | ModelSpec = "wmr") -> str:
    """Return the FMI 3.0 ``modelDescription.xml`` text of ``model`` (a built-in name or a spec)."""
    spec = _spec(model)
    info = spec.info
    float_variables = []
    for variable in variables:
        attributes = _attributes(variable) + (f' unit="{escape(variable.unit)}"' if variable.unit else "")
        if _has_start(variable):
            attributes += f' start="{_format_real(variable.start)}"'
        float_variables.append(f"    <Float64 {attributes}/>")
    output_references = [v.value_reference for v in variables if v.causality == "output"]
    structure = [f'    <Output valueReference="{vr}"/>' for vr in output_references]
    structure += [f'    <InitialUnknown valueReference="{vr}"/>' for vr in output_references]
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="3.0"
  modelName="{info.identifier}"
  description={quoteattr(info.description)}
  instantiationToken="{instantiation_token}"
  generationTool="wmr-cosim plant_fmu.build"
  variableNamingConvention="structured">
  <CoSimulation
    modelIdentifier="{info.identifier}"
    canHandleVariableCommunicationStepSize="{str(spec.variable_step).lower()}"
    canGetAndSetFMUState="true"
    canSerializeFMUState="true"
    hasEventMode="false"
    providesIntermediateUpdate="false"/>
{_unit_definitions_xml()}
{_default_experiment_xml(spec.default_experiment)}
  <ModelVariables>
{chr(10).join(float_variables)}
  </ModelVariables>
  <ModelStructure>
{chr(10).join(structure)}
  </ModelStructure>
</fmiModelDescription>
"""


def build_description_fmi3(model: str | ModelSpec = "wmr") -> str:
    """Return ``sources/buildDescription.xml`` for the FMI 3 archive of ``model``."""
    spec = _spec(model)
    info = spec.info
    files = "\n".join(f'      <SourceFile name="{name}"/>' for name in _compiled_names(spec, 3))
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiBuildDescription fmiVersion="3.0">
  <BuildConfiguration modelIdentifier="{info.identifier}">
    <SourceFileSet language="C99">
{files}
    </SourceFileSet>
    <Library name="m"/>
  </BuildConfiguration>
</fmiBuildDescription>
"""


def fmi_include_directory() -> pathlib.Path:
    """Directory holding the FMI 2 and FMI 3 headers shipped with fmpy."""
    import fmpy

    return pathlib.Path(os.path.dirname(fmpy.__file__)) / "c-code"


def find_compiler() -> list[str]:
    """Return the compiler command: ``$CC`` if set, else ``cc`` or ``gcc`` from PATH.

    Raises
    ------
    CompilerNotFoundError
        If no compiler is found; the message says what to install.
    """
    requested = os.environ.get("CC", "").strip()
    if requested:
        command = shlex.split(requested)
        if shutil.which(command[0]) is not None:
            return command
        raise CompilerNotFoundError(
            f"no C compiler found to build the plant FMU: $CC = {requested!r} is not an executable "
            f"on PATH; {INSTALL_HINT}, or point $CC at a C compiler"
        )
    for candidate in ("cc", "gcc"):
        if shutil.which(candidate) is not None:
            return [candidate]
    raise CompilerNotFoundError(
        f"no C compiler found to build the plant FMU (neither $CC nor cc/gcc on PATH); {INSTALL_HINT}"
    )


def compile_library(fmi: int, output: pathlib.Path, *, model: str | ModelSpec = "wmr") -> None:
    """Compile the shared library of ``model`` (a built-in name or a spec) for FMI version ``fmi`` to ``output``.

    Raises
    ------
    CompilerNotFoundError
        If no compiler is available.
    PlantBuildError
        If compilation fails; the message carries the compiler's stderr.
    """
    spec = _spec(model)
    info = spec.info
    compiler = find_compiler()
    sources = [str(spec.model_source), str(SOURCE_DIR / "instance.c"), str(SOURCE_DIR / GLUE_SOURCE[fmi]),
               *(str(path) for path, _ in spec.extra_sources)]
    command = [
        *compiler,
        *COMPILER_FLAGS,
        *spec.compiler_flags,
        f"-I{fmi_include_directory()}",
        f"-I{spec.config_header.parent}",
        f"-I{SOURCE_DIR}",
        *(f"-I{folder}" for folder in spec.include_dirs),
        *sources,
        "-o",
        str(output),
        *LINKER_FLAGS,
    ]
    try:
        result = subprocess.run(command, capture_output=True, text=True, check=False)
    except FileNotFoundError as error:
        raise CompilerNotFoundError(f"cannot run the C compiler {compiler[0]!r} ({error}); {INSTALL_HINT}") from error
    if result.returncode != 0:
        raise PlantBuildError(
            f"compiling {info.identifier}.fmu (FMI {fmi}) failed with exit code {result.returncode}:\n"
            f"$ {shlex.join(command)}\n{result.stderr}"
        )


def build_fmu(out_dir: str | os.PathLike, fmi: int = 2, *, model: str | ModelSpec = "wmr") -> pathlib.Path:
    """Build the FMU of ``model`` (``WMR.fmu`` by default) into ``out_dir`` and return its path.

    The archive is assembled in a temporary file in ``out_dir`` and moved into
    place with ``os.replace``, so readers never see a half-written FMU.

    Parameters
    ----------
    out_dir : str or os.PathLike
        Destination directory (created if missing).
    fmi : int
        FMI version, 2 or 3.
    model : str or ModelSpec
        Built-in model, a key of ``MODELS`` (default ``"wmr"``), or the spec of a component.

    Returns
    -------
    pathlib.Path
        Path of the written ``<identifier>.fmu``.
    """
    _check_fmi_version(fmi)
    spec = _spec(model)
    info = spec.info
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    variables = read_variables(spec.config_header)
    token = read_instantiation_token(spec.config_header)
    if fmi == 2:
        model_description = model_description_fmi2(variables, token, spec)
    else:
        model_description = model_description_fmi3(variables, token, spec)
    binary_dir = binary_directory(fmi)

    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".wmr-build-") as work:
        work_dir = pathlib.Path(work)
        library = work_dir / f"{info.identifier}.so"
        compile_library(fmi, library, model=spec)
        archive = work_dir / f"{info.identifier}.fmu"
        with zipfile.ZipFile(archive, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("modelDescription.xml", model_description)
            zf.write(library, f"binaries/{binary_dir}/{info.identifier}.so")
            shipped = {"config.h": spec.config_header, "model.c": spec.model_source,
                       **{name: SOURCE_DIR / name for name in source_files(fmi) if name not in MODEL_FILES},
                       **{name: path for path, name in (*spec.extra_sources, *spec.extra_headers)}}
            for name, path in shipped.items():
                zf.write(path, f"sources/{name}")
            if fmi == 3:
                zf.writestr("sources/buildDescription.xml", build_description_fmi3(spec))
            for name, content in spec.resources:
                zf.writestr(f"resources/{name}", content)
        target = out_dir / f"{info.identifier}.fmu"
        os.replace(archive, target)
    return target


def source_hash(fmi: int, *, model: str = "wmr") -> str:
    """SHA-256 over the C sources of ``model``, this build script and the FMI version.

    Any change to what would be compiled or how gives a new cache key.
    """
    _check_fmi_version(fmi)
    digest = hashlib.sha256()
    digest.update(f"fmi={fmi}\nmodel={model_info(model).name}\n".encode())
    for path in [*(source_path(name, model) for name in sorted(source_files(fmi))), pathlib.Path(__file__)]:
        digest.update(path.name.encode() + b"\0")
        digest.update(path.read_bytes())
        digest.update(b"\0")
    return digest.hexdigest()


def cache_root() -> pathlib.Path:
    """Cache directory: ``$WMR_COSIM_CACHE`` or ``~/.cache/wmr-cosim/fmu``."""
    override = os.environ.get(CACHE_ENV_VAR)
    if override:
        return pathlib.Path(override)
    return pathlib.Path.home() / ".cache" / "wmr-cosim" / "fmu"


def fmu_path(fmi: int = 2, *, model: str = "wmr") -> pathlib.Path:
    """Path of a built FMU of ``model`` for FMI version ``fmi``, building it on demand.

    The FMU lives in ``cache_root()/<source_hash(fmi, model=model)>/<identifier>.fmu``:
    it is reused while the sources are unchanged and rebuilt when they change.

    Parameters
    ----------
    fmi : int
        FMI version, 2 or 3.
    model : str
        Built-in model, a key of ``MODELS`` (default ``"wmr"``: ``WMR.fmu``).

    Returns
    -------
    pathlib.Path
        Path of the FMU.

    Raises
    ------
    ValueError
        If ``model`` is not a built-in model.
    CompilerNotFoundError
        If the FMU must be built and no C compiler is available.
    PlantBuildError
        If the build fails.
    """
    info = model_info(model)
    target_dir = cache_root() / source_hash(fmi, model=model)
    target = target_dir / f"{info.identifier}.fmu"
    if target.is_file():
        return target
    return build_fmu(target_dir, fmi, model=model)
