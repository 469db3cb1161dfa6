"""Per-step cost of the plant FMU: FmuPlant.step beside a bare ctypes loop.

Both loops do the same three FMI calls per 1 ms step: set 2 inputs (v1, v2),
doStep, get the outputs. ``fmu_step_us`` goes through ``FmuPlant.step``
(fmpy's wrapped low-level functions with status checks, 8 outputs);
``fmu_bare_step_us`` calls ``fmi2SetReal`` / ``fmi2DoStep`` / ``fmi2GetReal``
directly on the extracted shared library through ctypes (4 outputs), which
bounds what any Python adapter can reach. ``fmu_convenience_step_us`` is
fmpy's list-converting ``setReal`` / ``doStep`` / ``getReal``, for comparison.

Run ``python benchmarks/bench_fmu.py [--quick]``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import pathlib
import sys
import time
from collections.abc import Callable, Iterator

if __package__ in (None, ""):
    # Run as a script: make the repository importable without installing it.
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import fmpy
from fmpy import fmi2

import plant_fmu
from benchmarks.rounds import put, rounds_for
from orchestration.plant import FmuPlant, extract_fmu

STEP = 1e-3


def _microseconds_per_step(loop, n_steps: int) -> float:
    start = time.perf_counter()
    loop(n_steps)
    return (time.perf_counter() - start) / n_steps * 1e6


def _best_microseconds_per_step(loop, n_steps: int, repetitions: int) -> float:
    return min(_microseconds_per_step(loop, n_steps) for _ in range(repetitions))


@contextlib.contextmanager
def _fmu_plant_loop(fmi: int) -> Iterator[Callable[[int], None]]:
    """``loop(n)``: n steps of ``FmuPlant.step`` on one instance, open for the block."""
    with FmuPlant(fmi=fmi, step=STEP) as plant:
        def loop(n: int) -> None:
            step = plant.step
            for _ in range(n):
                step(1.0, 0.1)
        yield loop


def _time_fmpy_convenience(n_steps: int, repetitions: int) -> float:
    unzip_dir = extract_fmu(plant_fmu.fmu_path(2))
    description = fmpy.read_model_description(str(unzip_dir), validate=False)
    vr = {v.name: v.valueReference for v in description.modelVariables}
    fmu = fmi2.FMU2Slave(guid=description.guid, unzipDirectory=str(unzip_dir), modelIdentifier="WMR",
                         instanceName="bench_convenience")
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    inputs = [vr["v1"], vr["v2"]]
    outputs = [vr["x"], vr["y"], vr["theta"], vr["phi"]]
    k = 0

    def loop(n: int) -> None:
        nonlocal k
        for _ in range(n):
            fmu.setReal(inputs, [1.0, 0.1])
            fmu.doStep(k * STEP, STEP)
            k += 1
            fmu.getReal(outputs)

    try:
        return _best_microseconds_per_step(loop, n_steps, repetitions)
    finally:
        fmu.terminate()
        fmu.freeInstance()


@contextlib.contextmanager
def _bare_ctypes_loop() -> Iterator[Callable[[int], None]]:
    """``loop(n)``: n steps of the three FMI calls through raw ctypes, one instance open for the block."""
    unzip_dir = extract_fmu(plant_fmu.fmu_path(2))
    description = fmpy.read_model_description(str(unzip_dir), validate=False)
    vr = {v.name: v.valueReference for v in description.modelVariables}
    library = ctypes.CDLL(str(unzip_dir / "binaries" / "linux64" / "WMR.so"))

    instantiate = library.fmi2Instantiate
    instantiate.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_char_p,
                            ctypes.POINTER(fmi2.fmi2CallbackFunctions), ctypes.c_int, ctypes.c_int]
    instantiate.restype = ctypes.c_void_p
    set_real = library.fmi2SetReal
    set_real.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint), ctypes.c_size_t,
                         ctypes.POINTER(ctypes.c_double)]
    set_real.restype = ctypes.c_int
    get_real = library.fmi2GetReal
    get_real.argtypes = set_real.argtypes
    get_real.restype = ctypes.c_int
    do_step = library.fmi2DoStep
    do_step.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
    do_step.restype = ctypes.c_int
    for name in ("fmi2SetupExperiment",):
        getattr(library, name).argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_double, ctypes.c_double,
                                           ctypes.c_int, ctypes.c_double]
    for name in ("fmi2EnterInitializationMode", "fmi2ExitInitializationMode", "fmi2Terminate"):
        getattr(library, name).argtypes = [ctypes.c_void_p]
    library.fmi2FreeInstance.argtypes = [ctypes.c_void_p]
    library.fmi2FreeInstance.restype = None

    component = instantiate(b"bench_bare", 1, description.guid.encode(), b"", ctypes.byref(fmi2.defaultCallbacks), 0, 0)
    if not component:
        raise RuntimeError("fmi2Instantiate failed")
    for status in (library.fmi2SetupExperiment(component, 0, 0.0, 0.0, 0, 0.0),
                   library.fmi2EnterInitializationMode(component),
                   library.fmi2ExitInitializationMode(component)):
        if status != 0:
            raise RuntimeError(f"initializing the bare instance failed with status {status}")

    input_refs = (ctypes.c_uint * 2)(vr["v1"], vr["v2"])
    input_values = (ctypes.c_double * 2)()
    output_refs = (ctypes.c_uint * 4)(vr["x"], vr["y"], vr["theta"], vr["phi"])
    output_values = (ctypes.c_double * 4)()
    k = 0

    def loop(n: int) -> None:
        nonlocal k
        for _ in range(n):
            input_values[0] = 1.0
            input_values[1] = 0.1
            if set_real(component, input_refs, 2, input_values) != 0:
                raise RuntimeError("fmi2SetReal failed")
            if do_step(component, k * STEP, STEP, 1) != 0:
                raise RuntimeError("fmi2DoStep failed")
            k += 1
            if get_real(component, output_refs, 4, output_values) != 0:
                raise RuntimeError("fmi2GetReal failed")

    try:
        yield loop
    finally:
        library.fmi2Terminate(component)
        library.fmi2FreeInstance(component)


def fmu_vs_bare(rounds: int, n_steps: int) -> dict:
    """``FmuPlant.step`` against the bare ctypes calls, interleaved in rounds.

    Both instances stay open; each round times ``n_steps`` steps of one and then of the other,
    round 0 only warms both up. Returns ``fmu_step_us``, ``fmu_bare_step_us`` and
    ``fmu_vs_bare`` (the per-round ratio), each as a median with its ``_rounds``.
    """
    fmu, bare, ratios = [], [], []
    with _fmu_plant_loop(2) as fmu_loop, _bare_ctypes_loop() as bare_loop:
        for index in range(rounds + 1):
            wrapped, raw = _microseconds_per_step(fmu_loop, n_steps), _microseconds_per_step(bare_loop, n_steps)
            if index:
                fmu.append(wrapped)
                bare.append(raw)
                ratios.append(wrapped / raw)
    results: dict = {}
    put(results, "fmu_step_us", fmu)
    put(results, "fmu_bare_step_us", bare)
    put(results, "fmu_vs_bare", ratios)
    return results


def run(quick: bool = False) -> dict:
    """Measure the per-step cost of the plant FMU.

    Parameters
    ----------
    quick : bool
        Fewer steps, repetitions and rounds (for smoke tests); the figures are noisier.

    Returns
    -------
    dict
        ``fmu_step_us``: FmuPlant.step (FMI 2) per step, in microseconds, and
        ``fmu_bare_step_us``: the same three calls through raw ctypes, in interleaved rounds
        (:func:`fmu_vs_bare`, medians and ``_rounds``, their ratio ``fmu_vs_bare``);
        ``fmu3_step_us``: FmuPlant.step with the FMI 3 build;
        ``fmu_convenience_step_us``: fmpy's list-based setReal/doStep/getReal, these two the
        best of several repetitions in this process.
    """
    n_steps, repetitions = (2000, 3) if quick else (20000, 7)
    results = fmu_vs_bare(rounds_for(quick), n_steps)
    with _fmu_plant_loop(3) as loop:
        results["fmu3_step_us"] = _best_microseconds_per_step(loop, n_steps, repetitions)
    results["fmu_convenience_step_us"] = _time_fmpy_convenience(n_steps, repetitions)
    return results


def main(argv: list[str] | None = None) -> int:
    """Print the figures of :func:`run`."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and repetitions")
    arguments = parser.parse_args(argv)
    for name, value in run(quick=arguments.quick).items():
        print(f"{name}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
