"""Build the hand-written FMU of tests/fmus/kinematic_car (not made by plant_fmu's build).

Compiled with gcc against fmpy's FMI 2 headers into a temporary directory and zipped to the
standard layout: ``modelDescription.xml``, ``binaries/linux64/KinematicCar.so``, ``sources/``.
"""

from __future__ import annotations

import pathlib
import subprocess
import zipfile

from plant_fmu.build import fmi_include_directory

SOURCE = pathlib.Path(__file__).resolve().parent / "fmus" / "kinematic_car"

#: The FMU's names for the bench roles, as a scenario's [plant.variables] maps them.
KINEMATIC_CAR_VARIABLES = {
    "v1": "speed", "v2": "steering_rate", "x": "px", "y": "py", "theta": "yaw", "phi": "steer",
    "l": "wheelbase", "phi_max": "steer_max", "x0": "px0", "y0": "py0", "theta0": "yaw0", "phi0": "steer0",
}


def build_kinematic_car(out_dir: pathlib.Path, *, description: str | None = None,
                        name: str = "KinematicCar.fmu", fault: tuple[int, float] | None = None) -> pathlib.Path:
    """Compile and zip the FMU into ``out_dir``; ``description`` replaces modelDescription.xml.

    ``fault = (kind, t)``: from communication point t on, kind 1 refuses doStep, kind 2 steps px to NaN.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    library = out_dir / f"{pathlib.Path(name).stem}.so"
    defines = [] if fault is None else [f"-DFAULT_KIND={fault[0]}", f"-DFAULT_AT={fault[1]!r}"]
    subprocess.run(["gcc", "-std=c99", "-O2", "-fPIC", "-shared", "-Wall", *defines, f"-I{fmi_include_directory()}",
                    str(SOURCE / "kinematic_car.c"), "-o", str(library), "-lm"], check=True, capture_output=True)
    fmu = out_dir / name
    with zipfile.ZipFile(fmu, "w") as archive:
        if description is None:
            archive.write(SOURCE / "modelDescription.xml", "modelDescription.xml")
        else:
            archive.writestr("modelDescription.xml", description)
        archive.write(library, "binaries/linux64/KinematicCar.so")
        archive.write(SOURCE / "kinematic_car.c", "sources/kinematic_car.c")
    return fmu
