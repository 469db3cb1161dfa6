"""The built-in plant FMUs, FMI co-simulation (C models + build script): ``wmr``
(``WMR.fmu``, the paper's kinematics) and ``dynamic_car`` (``DynamicCar.fmu``).

Library code gets the FMU through :func:`fmu_path`, which builds it on demand
into a cache keyed by the hash of the sources.
"""

from plant_fmu.build import (
    MODELS,
    CompilerNotFoundError,
    PlantBuildError,
    build_fmu,
    cache_root,
    fmu_path,
    read_variables,
)

__all__ = [
    "MODELS",
    "CompilerNotFoundError",
    "PlantBuildError",
    "build_fmu",
    "cache_root",
    "fmu_path",
    "read_variables",
]
