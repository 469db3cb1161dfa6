"""The in-process lockstep loop in C (``kernel.c``): blocks of steps without Python in between.

A lockstep run over the in-process link with one of the bench's own laws (a
``controller_service.laws.native_law.NativeLaw``) and a plant FMU loaded by fmpy
(``orchestration.plant.FmuPlant`` with all eight outputs) is stepped by :func:`kernel_loop`:
per block of the recorder, C calls the plant FMU's ``SetReal``/``DoStep``/``GetReal`` that fmpy
bound, the law's and the reference's C, and writes the recorder's raw rows; Python draws the
block's noise and disturbance, derives the rows and streams them as before. The numbers are the
Python loop's (:func:`orchestration.loops.lockstep_steps`), bit for bit: the same operations on
the same doubles. A step that would end the run is handed back to Python, which ends it with
the same status and message. Any other run (a user law, the Zenoh or ROS 2 link, faults, a
plant with fewer outputs, real time) takes the Python loop.
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path
from typing import Callable

import numpy as np

from controller_service import native
from controller_service.laws.native_law import NativeLaw
from controller_service.robot import native_geometry

from ..injectors import NoNoise, _HeldGaussianNoise
from ..recorders.derive import RAW_WIDTH
from ..recorders.recorder import LOCKSTEP_BLOCK_ROWS

__all__ = ["eligible", "expected", "kernel_loop", "ENABLED"]

#: Off: every run takes the Python loop (the tests compare the two).
ENABLED = True

HERE = Path(__file__).resolve().parent
LIBRARY_NAME = "libwmr_kernel.so"
_P = ctypes.c_void_p
_STOP_DIVERGED, _STOP_LAW, _STOP_COMMAND, _STOP_REFERENCE, _STOP_FMI = 1, 2, 3, 4, 5


class _Kernel(ctypes.Structure):
    """``Kernel`` of kernel.c, field for field."""

    _fields_ = [
        ("fmi", ctypes.c_int), ("component", _P), ("set_real", _P), ("do_step", _P), ("get_real", _P),
        ("command_refs", ctypes.c_uint * 2), ("d_ext_refs", ctypes.c_uint * 4), ("n_d_ext", ctypes.c_int),
        ("d_ext_channel", ctypes.c_int * 4), ("output_refs", ctypes.c_uint * 8), ("n_outputs", ctypes.c_int),
        ("output_slots", ctypes.c_int * 8), ("fmu_out", ctypes.c_double * 8), ("out", ctypes.c_double * 8),
        ("d_ext_last", ctypes.c_double * 4), ("d_ext_known", ctypes.c_int),
        ("law_step", _P), ("law_state", _P), ("law_gains", _P), ("law_geometry", _P), ("h", ctypes.c_double),
        ("sample", _P), ("reference", _P),
        ("jacobi", ctypes.c_int), ("add_noise", ctypes.c_int), ("have_sensed", ctypes.c_int),
        ("sensed", ctypes.c_double * 4), ("held", ctypes.c_double * 2),
        ("stop", ctypes.c_int), ("fmi_call", ctypes.c_int), ("fmi_status", ctypes.c_int),
        ("last_v", ctypes.c_double * 2),
    ]


@functools.cache
def _library() -> ctypes.CDLL:
    path = native.cached_library(LIBRARY_NAME, (HERE / "kernel.c",), flags=native.CFLAGS)
    lib = ctypes.CDLL(str(path))
    lib.wmr_kernel_size.restype = ctypes.c_size_t
    if lib.wmr_kernel_size() != ctypes.sizeof(_Kernel):
        raise native.NativeBuildError(f"{path}: Kernel is {lib.wmr_kernel_size()} bytes in C but "
                                      f"{ctypes.sizeof(_Kernel)} here; the two definitions differ")
    lib.wmr_kernel_steps.restype = ctypes.c_size_t
    lib.wmr_kernel_steps.argtypes = [ctypes.POINTER(_Kernel), ctypes.c_long, ctypes.c_size_t, _P, _P, _P]
    return lib


def eligible(plant, link, noise, d_step, reference, recorder) -> bool:
    """Whether :func:`kernel_loop` can step this run (else the Python loop does)."""
    from ..links.inproc import InprocLink
    from ..plant import FmuPlant

    return (ENABLED and type(link) is InprocLink and isinstance(link.law, NativeLaw)
            and recorder.free_rows().shape[1] == RAW_WIDTH
            and type(plant) is FmuPlant
            and isinstance(noise, (NoNoise, _HeldGaussianNoise))
            and getattr(reference, "native", None) is not None
            and (d_step is None or hasattr(d_step, "d_ext")))


def expected(scenario, link) -> bool:
    """Whether the kernel is to step this run, from what is known before it starts (the scenario
    and the unopened link): a lockstep run over the in-process link with a built-in law."""
    from ..links.inproc import InprocLink

    return (ENABLED and scenario.mode == "lockstep" and type(link) is InprocLink
            and issubclass(scenario.law_class(), NativeLaw))


def _address(function) -> int:
    return ctypes.cast(function, _P).value


def _kernel(plant, law: NativeLaw, reference, h: float, jacobi: bool, add_noise: bool) -> _Kernel:
    kn = _Kernel()
    kn.fmi = plant.fmi
    kn.component = plant._component if isinstance(plant._component, int) else ctypes.cast(plant._component, _P).value
    kn.set_real, kn.do_step, kn.get_real = (_address(f) for f in (plant._set_real, plant._do_step, plant._get_real))
    kn.command_refs[:] = plant._command_refs[:]
    channels = plant._d_ext_channels
    kn.n_d_ext = len(channels)
    for j, channel in enumerate(channels):
        kn.d_ext_refs[j] = plant._d_ext_refs[j]
        kn.d_ext_channel[j] = channel
    n_outputs = plant._n_outputs
    kn.n_outputs = n_outputs
    kn.output_refs[:n_outputs] = plant._output_refs[:n_outputs]
    # a d the FMU lacks is the d_ext sent (FmuPlant._assemble), which the C holds as d_ext_last
    kn.output_slots[:] = range(8) if plant._complete_outputs else plant._output_slots
    kn.out[:] = plant.outputs()
    if plant._d_ext_last is not None:
        kn.d_ext_last[:] = plant._d_ext_last
        kn.d_ext_known = 1
    lib = native.library()
    kn.law_step = _address(lib[f"wmr_{law.native_name}_step"])
    kn.law_state = ctypes.addressof(law._state_c)
    kn.law_gains = ctypes.addressof(law._gains_c)
    kn.law_geometry = ctypes.addressof(native_geometry(law.geometry))
    kn.h = h
    kn.sample = _address(lib.wmr_reference_sample)
    kn.reference = ctypes.addressof(reference.native)
    kn.jacobi, kn.add_noise = int(jacobi), int(add_noise)
    return kn


def _d_ext_block(d_step, k0: int, n: int, held: tuple) -> np.ndarray | None:
    """The block's d*_ext, or None where no step sends one (as the Python loop sends none)."""
    if d_step is None:
        return None
    rows = [d_step.d_ext(k) for k in range(k0, k0 + n)]
    if all(row is None for row in rows):
        return None
    out = np.empty((n, 4))
    last = held
    for i, row in enumerate(rows):
        last = row if row is not None else last   # no d_ext: the FMU keeps the one it holds
        out[i] = last
    return out


def kernel_loop(n_steps: int, h: float, plant, link, reference, noise, d_step, recorder,
                progress: Callable[[int], None] | None = None, *, coupling: str = "feedthrough") -> None:
    """Lockstep as :func:`orchestration.loops.lockstep_loop`, the steps in C (:func:`eligible` runs only)."""
    from ..links.base import LinkError
    from ..loops import RunStopped
    from ..plant import FMICallException

    lib = _library()
    law = link.law
    add_noise = not isinstance(noise, NoNoise)
    kn = _kernel(plant, law, reference, h, coupling == "jacobi", add_noise)
    steps = lib.wmr_kernel_steps
    progress_every = max(1, n_steps // 100)
    t_end = getattr(reference, "t_end", None)
    next_progress = 0   # a block ends at a progress step, so the call comes when the Python loop's would
    k = 0
    while k < n_steps:
        rows = recorder.free_rows()
        n = min(len(rows), n_steps - k)
        if progress is not None:
            n = min(n, next_progress - k + 1)
        if t_end is not None and k % LOCKSTEP_BLOCK_ROWS == 0:
            # a reference that ends (waypoints) refuses a block reaching past its end where the
            # Python loop's draw of the block does
            block = min(LOCKSTEP_BLOCK_ROWS, n_steps - k)
            if (k + block - 1) * h > t_end:
                reference.sample_steps(k, block, h)
        noise_block = noise.samples(k, n) if add_noise else None
        d_block = _d_ext_block(d_step, k, n, tuple(kn.d_ext_last))
        done = steps(kn, k, n, None if noise_block is None else noise_block.ctypes.data,
                     None if d_block is None else d_block.ctypes.data, rows.ctypes.data)
        completed = done - (1 if kn.stop == _STOP_FMI else 0)   # a refused doStep's row is written, its step not done
        plant.k = k + completed
        if kn.d_ext_known:
            plant._d_ext_last = tuple(kn.d_ext_last)
        recorder.filled(done, k)
        if progress is not None and k + completed > next_progress:
            progress(next_progress)
            next_progress += progress_every
        k += done
        if kn.stop == 0:
            continue
        if kn.stop == _STOP_FMI:
            names = plant._names
            raise plant._plant_error(FMICallException(function=names[kn.fmi_call if kn.fmi_call < 3 else 0],
                                                      status=kn.fmi_status))
        q = tuple(kn.out[:4])
        if kn.stop == _STOP_DIVERGED:
            raise RunStopped("diverged", f"plant state is not finite at step {k}: {q}")
        if kn.stop == _STOP_COMMAND:
            v1, v2 = kn.last_v
            raise RunStopped("diverged", f"the controller's command is not finite at step {k}: v = ({v1}, {v2})")
        # the law or the reference refused step k: the Python loop's own call raises what it always has
        given = tuple(kn.sensed) if (coupling == "jacobi" and kn.have_sensed) else noise.apply(k, q)
        link.step(k, given, reference.sample(k * h))
        raise LinkError(f"the law refused step {k} in C but not in Python", code="law_error")

