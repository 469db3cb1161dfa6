"""The control side's C library (``wmr_control.h``): built once, loaded with ctypes.

The robot's formulas, the reference trajectories and the built-in laws' steps exist once, in
the C files of this folder; ``controller_service.robot``, ``controller_service.references`` and
``controller_service.laws`` call them here, and the controller FMU compiles the same files.

:func:`library` loads ``libwmr_control.so``: a copy built for these exact sources (keyed by a
hash of the sources and the compiler flags) from, in order, the package's own ``_build/``
folder (``python -m controller_service.native`` fills it at installation, so a deployed
service needs no compiler) or the cache (``$WMR_COSIM_CACHE/native``, default
``~/.cache/wmr-cosim/native``), where it is compiled on first use with the C compiler
``$CC`` (default ``cc``, else ``gcc``).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = [
    "NativeBuildError", "SOURCES", "CFLAGS", "library", "source_hash", "build", "Geometry", "Reference",
    "HcGains", "HcState", "FcGains", "FcState", "FtcGains", "FtcState", "DIAGNOSTICS", "OK", "ZERO_SPEED",
    "OUTSIDE", "KINDS", "cached_library", "library_path",
]

HERE = Path(__file__).resolve().parent
#: The C sources, relative to this folder (the header is wmr_control.h).
SOURCES = ("robot.c", "references.c", "laws/hc.c", "laws/fc.c", "laws/ftc.c")
HEADERS = ("wmr_control.h",)
#: No fused multiply-add and no fast math: the results must be the same on every machine and
#: every build, the controller FMU's included (it compiles these sources with these flags).
MATH_FLAGS = ("-ffp-contract=off", "-fno-fast-math")
CFLAGS = ("-std=c99", "-O2", *MATH_FLAGS, "-fPIC", "-shared", "-Wall", "-Wextra")
LIBRARY_NAME = "libwmr_control.so"
CACHE_ENV_VAR = "WMR_COSIM_CACHE"

OK, ZERO_SPEED, OUTSIDE = 0, 1, 2
DIAGNOSTICS = 10
#: ``WmrReference.kind`` by reference kind
KINDS = {"sinusoid": 0, "circle": 1, "figure_eight": 2, "waypoints": 3}


class NativeBuildError(RuntimeError):
    """The C library could not be built: no compiler, or the compiler refused (its output is attached)."""


class Geometry(ctypes.Structure):
    _fields_ = [("l", ctypes.c_double), ("delta", ctypes.c_double), ("phi_max", ctypes.c_double)]


class Reference(ctypes.Structure):
    _fields_ = [("kind", ctypes.c_int), ("p", ctypes.c_double * 5), ("n_pieces", ctypes.c_size_t),
                ("starts", ctypes.POINTER(ctypes.c_double)), ("coefficients", ctypes.POINTER(ctypes.c_double)),
                ("t_start", ctypes.c_double), ("t_end", ctypes.c_double), ("tolerance", ctypes.c_double)]


def _doubles(*names: str) -> list[tuple[str, type]]:
    return [(name, ctypes.c_double) for name in names]


class HcGains(ctypes.Structure):
    _fields_ = _doubles("ko1", "ko2", "lo1", "lo2", "beta2", "beta3", "beta5", "beta6")


class HcState(ctypes.Structure):
    _fields_ = [("started", ctypes.c_int), *_doubles("v1", "v2", "xc1", "xc2", "ehat1", "ehat2", "sig1", "sig2")]


class FcGains(ctypes.Structure):
    _fields_ = _doubles("ka1", "kv1", "kp1", "ka2", "kv2", "kp2", "xi1_min")


class FcState(ctypes.Structure):
    _fields_ = [("started", ctypes.c_int), *_doubles("xi1", "xi2")]


class FtcGains(ctypes.Structure):
    _fields_ = _doubles("k1", "k2", "k3", "k4", "alpha", "theta_max", "w1_min")


class FtcState(ctypes.Structure):
    _fields_ = _doubles("alpha1", "alpha2", "alpha3")


def source_hash(sources: tuple[Path, ...] | None = None, flags: tuple[str, ...] | None = None) -> str:
    """A hash of the sources, the headers and the flags: a new one for any change to what is compiled.

    Default: this library's own (:data:`SOURCES`, :data:`HEADERS`, :data:`CFLAGS`).
    """
    sources = tuple(HERE / name for name in (*HEADERS, *SOURCES)) if sources is None else sources
    flags = CFLAGS if flags is None else flags
    digest = hashlib.sha256()
    for path in sources:
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    digest.update(" ".join(flags).encode())
    return digest.hexdigest()[:16]


def _compiler() -> str:
    for candidate in (os.environ.get("CC"), "cc", "gcc"):
        if candidate and shutil.which(candidate):
            return candidate
    raise NativeBuildError("no C compiler found (tried $CC, cc, gcc): the control laws are C "
                           "(controller_service/native); install gcc (apt-get install gcc) or set CC")


def build(target_dir: Path, *, name: str = LIBRARY_NAME, sources: tuple[Path, ...] | None = None,
          flags: tuple[str, ...] = CFLAGS, include_dirs: tuple[Path, ...] = ()) -> Path:
    """Compile a shared library into ``target_dir/name`` (atomically); returns its path.

    Default: this library from its :data:`SOURCES`; another one (the orchestrator's step kernel)
    names its own sources, flags and include folders.
    """
    sources = tuple(HERE / s for s in SOURCES) if sources is None else sources
    target_dir.mkdir(parents=True, exist_ok=True)
    target = target_dir / name
    with tempfile.TemporaryDirectory(dir=target_dir, prefix=".build-") as scratch:
        partial = Path(scratch) / name
        command = [_compiler(), *flags, *(f"-I{folder}" for folder in include_dirs), "-o", str(partial),
                   *map(str, sources), "-lm"]
        # the compiler's own temporary files go to the scratch folder: a deployed service's
        # /tmp may be read-only
        completed = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "TMPDIR": scratch})
        if completed.returncode != 0:
            raise NativeBuildError(f"building {name} failed: {' '.join(command)}\n{completed.stderr}")
        os.replace(partial, target)
    return target


def _cache_root() -> Path:
    override = os.environ.get(CACHE_ENV_VAR)
    return (Path(override) if override else Path.home() / ".cache" / "wmr-cosim") / "native"


def cached_library(name: str, sources: tuple[Path, ...], *, headers: tuple[Path, ...] = (),
                   flags: tuple[str, ...] = CFLAGS, include_dirs: tuple[Path, ...] = ()) -> Path:
    """A library built for exactly these sources and flags, from the cache (built there on first use)."""
    key = source_hash((*headers, *sources), flags)
    cached = _cache_root() / key / name
    if not cached.is_file():
        build(cached.parent, name=name, sources=sources, flags=flags, include_dirs=include_dirs)
    return cached


def library_path() -> Path:
    """The library for these sources: the installed build, else the cache's (built there if missing)."""
    installed = HERE / "_build" / source_hash() / LIBRARY_NAME
    if installed.is_file():
        return installed
    return cached_library(LIBRARY_NAME, tuple(HERE / s for s in SOURCES), headers=tuple(HERE / h for h in HEADERS))


def _declare(lib: ctypes.CDLL) -> None:
    d, p_d, size = ctypes.c_double, ctypes.POINTER(ctypes.c_double), ctypes.c_size_t
    p_geometry = ctypes.POINTER(Geometry)
    columns = ctypes.POINTER(p_d)
    signatures = {
        "wmr_wrap_angle": (d, [d]),
        "wmr_clamp": (d, [d, d]),
        "wmr_output_map": (None, [d, d, d, d, p_geometry, p_d]),
        "wmr_solve_a": (None, [p_d, d, d, p_d]),
        "wmr_gamma1": (None, [d, d, p_d, p_geometry, p_d]),
        "wmr_flat_state": (ctypes.c_int, [p_d, d, p_d]),
        "wmr_wrap_angle_n": (None, [size, p_d, p_d]),
        "wmr_output_map_n": (None, [size, p_d, p_d, p_d, p_d, p_geometry, columns]),
        "wmr_gamma1_n": (None, [size, p_d, p_d, columns, p_geometry, columns]),
        "wmr_flat_state_n": (None, [size, columns, d, columns]),
        "wmr_reference_sample": (ctypes.c_int, [ctypes.POINTER(Reference), d, p_d]),
        "wmr_reference_sample_steps": (size, [ctypes.POINTER(Reference), ctypes.c_long, size, d, p_d]),
    }
    for law, gains, state in (("hc", HcGains, HcState), ("fc", FcGains, FcState), ("ftc", FtcGains, FtcState)):
        signatures[f"wmr_{law}_reset"] = (None, [ctypes.POINTER(state), ctypes.POINTER(gains)])
        signatures[f"wmr_{law}_step"] = (ctypes.c_int, [ctypes.POINTER(state), ctypes.POINTER(gains), p_geometry, d,
                                                        p_d, p_d, p_d, p_d])
    for name, (restype, argtypes) in signatures.items():
        function = getattr(lib, name)
        function.restype, function.argtypes = restype, argtypes


@functools.cache
def library() -> ctypes.CDLL:
    """The loaded library, its functions declared (built on first use if need be)."""
    lib = ctypes.CDLL(str(library_path()))
    _declare(lib)
    return lib


def main(argv: list[str] | None = None) -> int:
    """``python -m controller_service.native``: build the library into the package (at installation)."""
    key = source_hash()
    try:
        path = build(HERE / "_build" / key)
    except (NativeBuildError, OSError) as exc:
        print(f"controller_service.native: {exc}", file=sys.stderr)
        return 1
    print(path)
    return 0
