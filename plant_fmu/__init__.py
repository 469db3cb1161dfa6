"""The WMR plant as an FMI co-simulation FMU (C model + build script).

Library code gets the FMU through :func:`fmu_path`, which builds it on demand
into a cache keyed by the hash of the sources.
"""

from plant_fmu.build import (
    CompilerNotFoundError,
    PlantBuildError,
    build_fmu,
    cache_root,
    fmu_path,
    read_variables,
)

__all__ = [
    "CompilerNotFoundError",
    "PlantBuildError",
    "build_fmu",
    "cache_root",
    "fmu_path",
    "read_variables",
]
