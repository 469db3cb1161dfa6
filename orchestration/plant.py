"""The robot plant as seen by the orchestrator: an FMU (``WMR.fmu`` by default) stepped through fmpy.

:class:`FmuPlant` wraps one FMU instance (FMI 2 or FMI 3 Co-Simulation), any FMU whose
variables are mapped onto the bench's roles (``variables``: role -> FMU name). It is
called once per communication step, so the per-step path avoids fmpy's
list-converting convenience methods: value-reference and value arrays are
created once and passed to fmpy's wrapped low-level functions
(``fmi2SetReal`` / ``fmi3SetFloat64`` ...), which still check the status and
raise on error.
"""

from __future__ import annotations

import collections
import ctypes
import hashlib
import itertools
import logging
import math
import os
import pathlib
import shutil
import tempfile
import threading
import weakref
import zipfile
from typing import Any, Callable

import fmpy
from fmpy import fmi2, fmi3
from fmpy.fmi1 import FMICallException

import plant_fmu

STATE_NAMES = ("x", "y", "theta", "phi")
DISTURBANCE_NAMES = ("d1", "d2", "d3", "d4")
OUTPUT_NAMES = STATE_NAMES + DISTURBANCE_NAMES
COMMAND_NAMES = ("v1", "v2")
EXTERNAL_DISTURBANCE_NAMES = ("d1_ext", "d2_ext", "d3_ext", "d4_ext")
STATUS_LABELS = ("OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING")
LOG_LEVELS = (logging.DEBUG, logging.WARNING, logging.WARNING, logging.ERROR, logging.CRITICAL, logging.INFO)
RECENT_MESSAGE_COUNT = 20

_LOGGER = logging.getLogger(__name__)


# -- FMI 2 log routing -----------------------------------------------------------------------
#
# The FMI 2 logger is variadic, so ctypes cannot receive it: fmpy's native proxy
# (``addLoggerProxy``) formats the message and forwards it to the *last* Python logger any
# caller handed it, for every FMU in the process that logs through a proxy, fmpy's default
# callbacks included. A per-instance logger would get other instances' messages, and once freed
# leave the proxy calling freed memory (a segfault in CI: a test FMU's logger was collected, the
# next FMU instantiated with fmpy's defaults logged through it). So the proxy is only ever given
# one logger that lives as long as the process; it routes each message by the instance's
# ``componentEnvironment`` to that instance's handler.

_FMI2_HANDLERS: dict[int, Callable[[], Callable[[int, bytes], None] | None]] = {}
_FMI2_KEYS = itertools.count(1)


def _route_fmi2_message(environment, instance_name, status, category, message) -> None:
    handler_ref = _FMI2_HANDLERS.get(environment or 0)
    handler = handler_ref() if handler_ref is not None else None
    if handler is None:
        # fmpy's default callbacks, or an instance whose handler is gone
        text = message.decode("utf-8", errors="replace") if message is not None else ""
        name = instance_name.decode("utf-8", errors="replace") if instance_name else "?"
        level = LOG_LEVELS[status] if 0 <= status < len(LOG_LEVELS) else logging.ERROR
        _LOGGER.log(level, "FMU %s: %s", name, text)
        return
    handler(status, message)


_FMI2_ROUTER = fmi2.fmi2CallbackLoggerTYPE(_route_fmi2_message)


def fmi2_callbacks(on_message: Callable[[int, bytes], None]) -> tuple[fmi2.fmi2CallbackFunctions, int]:
    """FMI 2 callback functions whose log messages reach ``on_message(status, message)``.

    Parameters
    ----------
    on_message : callable
        Called with the FMI status (int) and the formatted message (bytes). A bound method is
        held weakly, so the object it belongs to can still be collected.

    Returns
    -------
    callbacks : fmi2CallbackFunctions
        To pass to ``FMU2Slave.instantiate``; keep it alive as long as the instance.
    key : int
        The routing key (the callbacks' ``componentEnvironment``); hand it to
        :func:`release_fmi2_callbacks` after ``fmi2FreeInstance``.
    """
    from fmpy.logging import addLoggerProxy

    key = next(_FMI2_KEYS)
    callbacks = fmi2.fmi2CallbackFunctions()
    callbacks.logger = _FMI2_ROUTER
    callbacks.allocateMemory = fmi2.fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
    callbacks.freeMemory = fmi2.fmi2CallbackFreeMemoryTYPE(fmpy.free)
    callbacks.componentEnvironment = key
    addLoggerProxy(ctypes.byref(callbacks))
    _FMI2_HANDLERS[key] = weakref.WeakMethod(on_message) if hasattr(on_message, "__self__") else (lambda: on_message)
    return callbacks, key


def release_fmi2_callbacks(key: int) -> None:
    """Stop routing messages to the handler registered under ``key`` (unknown keys are ignored)."""
    _FMI2_HANDLERS.pop(key, None)


#: fmpy loads an FMU's library with os.chdir into its folder and back, the process's working
#: directory: two threads loading at once (wmr-cosim reproduce runs six) could leave the process
#: in one FMU's folder for good (the second saves the first's folder as the one to return to),
#: and a relative --out then pointed elsewhere. Loads take turns, and the directory is put back.
_LOAD_LOCK = threading.Lock()


def _load_slave(slave_class, kwargs: dict):
    """``slave_class(**kwargs)`` (fmpy's FMU2Slave / FMU3Slave), one thread at a time, cwd kept."""
    with _LOAD_LOCK:
        cwd = os.getcwd()
        try:
            return slave_class(**kwargs)
        finally:
            os.chdir(cwd)


class PlantError(RuntimeError):
    """An FMI call of the plant FMU failed.

    Attributes
    ----------
    function : str
        Name of the failing FMI function, e.g. ``"fmi2DoStep"``.
    status : int
        FMI status it returned (3 = error, 4 = fatal).
    messages : tuple of str
        The FMU's most recent log messages, oldest first.
    """

    def __init__(self, function: str, status: int, messages: tuple[str, ...]):
        label = STATUS_LABELS[status] if 0 <= status < len(STATUS_LABELS) else str(status)
        detail = "; ".join(messages) if messages else "no message logged"
        super().__init__(f"{function} returned {label}: {detail}")
        self.function = function
        self.status = status
        self.messages = messages


def extract_fmu(fmu_file: str | os.PathLike) -> pathlib.Path:
    """Extract an FMU once into the cache and return the directory.

    The directory is keyed by the SHA-256 of the archive, so a rebuilt FMU gets
    a fresh directory; extraction goes to a temporary directory that is renamed
    into place, so concurrent processes never see a partial tree.
    """
    data = pathlib.Path(fmu_file).read_bytes()
    key = hashlib.sha256(data).hexdigest()
    root = plant_fmu.cache_root() / "extracted"
    target = root / key
    if (target / "modelDescription.xml").is_file():
        return target
    root.mkdir(parents=True, exist_ok=True)
    work = pathlib.Path(tempfile.mkdtemp(dir=root, prefix=".extract-"))
    try:
        with zipfile.ZipFile(fmu_file) as archive:
            archive.extractall(work)
        try:
            os.rename(work, target)
        except OSError:
            # Another process won the race; its copy is identical.
            if not (target / "modelDescription.xml").is_file():
                raise
    finally:
        if work.exists():
            shutil.rmtree(work, ignore_errors=True)
    return target


class FmuPlant:
    """One instance of a plant FMU, initialized at t = 0 and stepped at a fixed step.

    Whatever the FMU calls them, :meth:`outputs` and :meth:`step` return the bench's 8-tuple
    ``(x, y, theta, phi, d1, d2, d3, d4)``; a ``d`` output the FMU does not map is the
    external disturbance last sent to it (zero when it takes none).

    Parameters
    ----------
    fmi : int
        FMI version of the FMU to build/locate, 2 or 3 (ignored for the build
        when ``fmu_path`` is given; the version is then read from the FMU).
    step : float
        Communication step in seconds; time after ``k`` steps is ``k * step``.
    parameters : dict of str to float, optional
        Parameter values by FMU variable name (e.g. ``{"l": 0.5, "d1_bias": 0.1}``),
        set before initialization.
    fmu_path : str or os.PathLike, optional
        Use this FMU instead of ``plant_fmu.fmu_path(fmi)``.
    variables : dict of str to str, optional
        Bench role -> FMU variable name (roles: ``v1 v2`` inputs, ``x y theta phi``
        outputs, both required; optional ``d1_ext..d4_ext`` inputs and ``d1..d4``
        outputs). Default: every role the FMU has a variable of that name for.
    start : dict of str to float, optional
        Start values of parameters or inputs by FMU variable name, set before
        initialization after ``parameters``.
    logger : logging.Logger or callable, optional
        Receives the FMU's log messages: a ``logging.Logger`` gets them at a
        level mapped from the FMI status, any other callable is called with
        ``(status: int, message: str)``. Default: this module's logger.

    Raises
    ------
    ValueError
        If a parameter name is unknown or not a parameter, a required role is not
        mapped, a mapped name is missing or of the wrong causality, or ``step <= 0``.
    PlantError
        If instantiation or initialization fails (e.g. an invalid parameter).
    """

    def __init__(
        self,
        *,
        fmi: int = 2,
        step: float = 1e-3,
        parameters: dict[str, float] | None = None,
        fmu_path: str | os.PathLike | None = None,
        variables: dict[str, str] | None = None,
        start: dict[str, float] | None = None,
        logger: logging.Logger | Callable[[int, str], Any] | None = None,
    ):
        if not (step > 0.0 and math.isfinite(step)):
            raise ValueError(f"step must be a positive finite number of seconds, got {step!r}")
        self.step_size = float(step)
        self.k = 0
        self._logger = _LOGGER if logger is None else logger
        self._recent_messages: collections.deque[str] = collections.deque(maxlen=RECENT_MESSAGE_COUNT)
        self._fmu = None
        self._closed = False
        self._failed = False

        path = pathlib.Path(fmu_path) if fmu_path is not None else plant_fmu.fmu_path(fmi)
        unzip_dir = extract_fmu(path)
        description = fmpy.read_model_description(str(unzip_dir), validate=False)
        self.fmi = 3 if description.fmiVersion.startswith("3") else 2
        variables_by_name = {v.name: v for v in description.modelVariables}
        self.parameter_names = tuple(v.name for v in description.modelVariables if v.causality == "parameter")

        parameters = dict(parameters or {})
        for name in parameters:
            if name not in variables_by_name:
                raise ValueError(f"unknown plant parameter {name!r}; parameters are: {', '.join(self.parameter_names)}")
            if variables_by_name[name].causality != "parameter":
                raise ValueError(f"{name!r} is a plant {variables_by_name[name].causality}, not a parameter")

        if variables is None:
            mapping = {role: role for role in (*COMMAND_NAMES, *EXTERNAL_DISTURBANCE_NAMES, *OUTPUT_NAMES)
                       if role in variables_by_name}
        else:
            mapping = dict(variables)
        expected = {**{r: "input" for r in COMMAND_NAMES + EXTERNAL_DISTURBANCE_NAMES},
                    **{r: "output" for r in OUTPUT_NAMES}}
        for role, name in mapping.items():
            if role not in expected:
                continue   # robot parameters are mapped through `parameters` by the caller
            if name not in variables_by_name:
                raise ValueError(f"role {role!r} is mapped to {name!r}, which the FMU does not have")
            if variables_by_name[name].causality != expected[role]:
                raise ValueError(f"role {role!r} is mapped to {name!r}, a plant "
                                 f"{variables_by_name[name].causality}, not an {expected[role]}")
        missing = [role for role in COMMAND_NAMES + STATE_NAMES if role not in mapping]
        if missing:
            raise ValueError(f"the plant FMU maps no variable to the required role(s) {', '.join(missing)}")
        self.variables = {role: mapping[role] for role in expected if role in mapping}
        self._real_references = {name: v.valueReference for name, v in variables_by_name.items()
                                 if v.type in ("Real", "Float64")}
        start = dict(start or {})
        for name in start:
            if name not in variables_by_name or variables_by_name[name].causality not in ("parameter", "input"):
                raise ValueError(f"start value for {name!r}: the FMU has no parameter or input of that name")

        def references(roles: tuple[str, ...]) -> ctypes.Array:
            return (ctypes.c_uint * len(roles))(*(variables_by_name[mapping[r]].valueReference for r in roles))

        self._command_refs = references(COMMAND_NAMES)
        self._command_values = (ctypes.c_double * 2)()
        # Only the mapped d_ext channels are sent; d outputs the FMU lacks are what was sent.
        self._d_ext_channels = tuple(i for i, r in enumerate(EXTERNAL_DISTURBANCE_NAMES) if r in mapping)
        self._d_ext_refs = references(tuple(EXTERNAL_DISTURBANCE_NAMES[i] for i in self._d_ext_channels))
        self._d_ext_values = (ctypes.c_double * len(self._d_ext_channels))()
        self._d_ext_last: tuple[float, ...] | None = (0.0, 0.0, 0.0, 0.0)
        self._d_sent = [0.0, 0.0, 0.0, 0.0]
        output_roles = tuple(r for r in OUTPUT_NAMES if r in mapping)
        self._complete_outputs = len(output_roles) == len(OUTPUT_NAMES)
        self._n_outputs = len(output_roles)
        self._output_refs = references(output_roles)
        self._output_values = (ctypes.c_double * self._n_outputs)()
        # Slot i of the 8-tuple: index into the FMU's outputs, or -(1 + channel) for a sent d_ext.
        self._output_slots = tuple(output_roles.index(r) if r in mapping else -1 - (i - 4)
                                   for i, r in enumerate(OUTPUT_NAMES))
        self._state_refs = references(STATE_NAMES)
        self._state_values = (ctypes.c_double * 4)()
        self._disturbance_roles = tuple(r for r in DISTURBANCE_NAMES if r in mapping)
        self._disturbance_refs = references(self._disturbance_roles)
        self._disturbance_values = (ctypes.c_double * len(self._disturbance_roles))()
        self._label = f"{description.coSimulation.modelIdentifier}.fmu"
        if not self._complete_outputs:
            # Bound per instance, so that step() of a complete FMU (the built-in wmr) stays the
            # plain per-step path it always was.
            self.step = self._step_assembled

        common = dict(
            guid=description.guid,
            unzipDirectory=str(unzip_dir),
            modelIdentifier=description.coSimulation.modelIdentifier,
            instanceName="wmr_plant",
        )
        try:
            if self.fmi == 2:
                self._fmu = _load_slave(fmi2.FMU2Slave, common)
                self._instantiate_fmi2()
                fmu = self._fmu
                self._set = fmu.fmi2SetReal
                self._get = fmu.fmi2GetReal
                fmu.setupExperiment(startTime=0.0)
                self._set_parameters({**parameters, **start}, variables_by_name)
                fmu.enterInitializationMode()
                fmu.exitInitializationMode()
            else:
                self._fmu = _load_slave(fmi3.FMU3Slave, common)
                self._fmu.instantiate(logMessage=self._on_fmi3_message)
                fmu = self._fmu
                set64, get64 = fmu.fmi3SetFloat64, fmu.fmi3GetFloat64
                # FMI 3 takes an extra nValues argument; bind it so step() is version-agnostic.
                self._set = lambda instance, refs, n, values: set64(instance, refs, n, values, n)
                self._get = lambda instance, refs, n, values: get64(instance, refs, n, values, n)
                self._set_parameters({**parameters, **start}, variables_by_name)
                fmu.enterInitializationMode(startTime=0.0)
                fmu.exitInitializationMode()
                self._event = fmi3.fmi3Boolean()
                self._terminate = fmi3.fmi3Boolean()
                self._early_return = fmi3.fmi3Boolean()
                self._last_time = fmi3.fmi3Float64()
        except FMICallException as error:
            self._failed = True
            failure = self._plant_error(error)
            self.close()
            raise failure from error
        except BaseException:
            self._failed = True
            self.close()
            raise
        self._component = self._fmu.component
        # The per-step calls go straight to the ctypes functions fmpy bound (its library and
        # argtypes), their status checked in _advance as fmpy's wrapper would: the wrapper's
        # call-logging hook cost a third of the step.
        if self.fmi == 2:
            self._names = ("fmi2SetReal", "fmi2DoStep", "fmi2GetReal")
            self._advance = self._advance_fmi2
        else:
            self._names = ("fmi3SetFloat64", "fmi3DoStep", "fmi3GetFloat64")
            self._advance = self._advance_fmi3
        functions = self._fmu._functions
        self._set_real, self._do_step, self._get_real = (functions[name] for name in self._names)

    # -- logging -------------------------------------------------------------------------

    def _instantiate_fmi2(self) -> None:
        self._callbacks, self._log_key = fmi2_callbacks(self._on_fmi2_message)
        self._fmu.instantiate(callbacks=self._callbacks)

    def _on_fmi2_message(self, status: int, message: bytes) -> None:
        self._record_message(status, message)

    def _on_fmi3_message(self, environment, status, category, message) -> None:
        self._record_message(status, message)

    def _record_message(self, status: int, message: bytes) -> None:
        text = message.decode("utf-8", errors="replace") if message is not None else ""
        self._recent_messages.append(text)
        if isinstance(self._logger, logging.Logger):
            level = LOG_LEVELS[status] if 0 <= status < len(LOG_LEVELS) else logging.ERROR
            self._logger.log(level, "%s: %s", self._label, text)
        else:
            self._logger(status, text)

    @property
    def recent_messages(self) -> tuple[str, ...]:
        """The FMU's most recent log messages, oldest first."""
        return tuple(self._recent_messages)

    def _plant_error(self, error: FMICallException) -> PlantError:
        self._failed = True
        return PlantError(error.function, error.status, tuple(self._recent_messages))

    def _set_parameters(self, parameters: dict[str, float], variables: dict) -> None:
        if not parameters:
            return
        names = list(parameters)
        refs = (ctypes.c_uint * len(names))(*(variables[name].valueReference for name in names))
        values = (ctypes.c_double * len(names))(*(float(parameters[name]) for name in names))
        self._set(self._fmu.component, refs, len(names), values)

    # -- stepping ------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Current time, ``k * step`` (an integer step count, not a float sum)."""
        return self.k * self.step_size

    def state(self) -> tuple[float, float, float, float]:
        """Return ``(x, y, theta, phi)`` now."""
        self._call(self._get, self._component, self._state_refs, 4, self._state_values)
        return tuple(self._state_values[:])

    def disturbance(self) -> tuple[float, float, float, float]:
        """Return ``(d1, d2, d3, d4)`` in force now (including d_ext; a d the FMU lacks: the d_ext sent)."""
        n = len(self._disturbance_roles)
        if n:
            self._call(self._get, self._component, self._disturbance_refs, n, self._disturbance_values)
        got = dict(zip(self._disturbance_roles, self._disturbance_values[:]))
        return tuple(got.get(role, self._d_sent[i]) for i, role in enumerate(DISTURBANCE_NAMES))

    def outputs(self) -> tuple[float, ...]:
        """Return the 8 outputs ``(x, y, theta, phi, d1, d2, d3, d4)`` from one get call."""
        self._call(self._get, self._component, self._output_refs, self._n_outputs, self._output_values)
        if self._complete_outputs:
            return tuple(self._output_values[:])   # slicing first: 5x faster than tuple() of a ctypes array
        return self._assemble()

    def _step_assembled(self, v1: float, v2: float,
                        d_ext: tuple[float, float, float, float] | None = None) -> tuple[float, ...]:
        # step() of an FMU without all 8 outputs: fill in the d it lacks (see __init__).
        FmuPlant.step(self, v1, v2, d_ext)
        return self._assemble()

    def _assemble(self) -> tuple[float, ...]:
        values, sent = self._output_values[:], self._d_sent
        return tuple(values[slot] if slot >= 0 else sent[-1 - slot] for slot in self._output_slots)

    def read(self, *names: str) -> tuple[float, ...]:
        """Current values of any Real / Float64 variables, by FMU variable name (not per-step fast).

        Raises
        ------
        ValueError
            If the FMU has no Real / Float64 variable of one of the names.
        """
        unknown = [name for name in names if name not in self._real_references]
        if unknown:
            raise ValueError(f"the plant FMU has no Real/Float64 variable {', '.join(map(repr, unknown))}")
        refs = (ctypes.c_uint * len(names))(*(self._real_references[name] for name in names))
        values = (ctypes.c_double * len(names))()
        self._call(self._get, self._component, refs, len(names), values)
        return tuple(values[:])

    def _call(self, function, *args) -> None:
        try:
            function(*args)
        except FMICallException as error:
            raise self._plant_error(error) from error

    def step(
        self, v1: float, v2: float, d_ext: tuple[float, float, float, float] | None = None
    ) -> tuple[float, ...]:
        """Hold ``(v1, v2)`` (and ``d_ext`` if given) over one step and advance.

        Parameters
        ----------
        v1, v2 : float
            Linear velocity (m/s) and steering rate (rad/s) for ``[k*step, (k+1)*step)``.
        d_ext : tuple of 4 float, optional
            External disturbance added to d; sent to the FMU only when it changed.

        Returns
        -------
        tuple of float
            The 8 outputs after the step, as :meth:`outputs`.

        Raises
        ------
        PlantError
            If the FMU refuses an input (e.g. NaN) or the step.
        """
        values = self._command_values
        values[0] = v1
        values[1] = v2
        try:
            if d_ext is not None and d_ext != self._d_ext_last:
                self._set_d_ext(d_ext)
            self._advance()
        except FMICallException as error:
            raise self._plant_error(error) from error
        return tuple(self._output_values[:])   # slicing first: 5x faster than tuple() of a ctypes array

    def _set_d_ext(self, d_ext: tuple[float, float, float, float]) -> None:
        d_values, channels = self._d_ext_values, self._d_ext_channels
        if len(channels) == 4:
            d_values[0], d_values[1], d_values[2], d_values[3] = d_ext
        else:
            for i in range(4):
                if i not in channels and d_ext[i] != 0.0:
                    raise ValueError(f"d{i + 1}_ext = {d_ext[i]!r}: the plant FMU maps no input to d{i + 1}_ext")
            for j, i in enumerate(channels):
                d_values[j] = d_ext[i]
        if channels:
            self._set(self._component, self._d_ext_refs, len(channels), d_values)
        self._d_ext_last = tuple(d_ext)
        self._d_sent = [float(v) for v in d_ext]

    def _refused(self, index: int, status: int) -> None:
        # fmiOK = 0, fmiWarning = 1; anything above is an error, as in fmpy's own wrapper
        if status > 1:
            raise FMICallException(function=self._names[index], status=status)

    def _advance_fmi2(self) -> None:
        # Set v, doStep, get outputs: three calls on preallocated arrays.
        component = self._component
        status = self._set_real(component, self._command_refs, 2, self._command_values)
        if status > 1:
            self._refused(0, status)
        status = self._do_step(component, self.k * self.step_size, self.step_size, 1)
        if status > 1:
            self._refused(1, status)
        self.k += 1
        status = self._get_real(component, self._output_refs, self._n_outputs, self._output_values)
        if status > 1:
            self._refused(2, status)

    def _advance_fmi3(self) -> None:
        component = self._component
        status = self._set_real(component, self._command_refs, 2, self._command_values, 2)
        if status > 1:
            self._refused(0, status)
        status = self._do_step(component, self.k * self.step_size, self.step_size, True, self._event,
                               self._terminate, self._early_return, self._last_time)
        if status > 1:
            self._refused(1, status)
        self.k += 1
        n = self._n_outputs
        status = self._get_real(component, self._output_refs, n, self._output_values, n)
        if status > 1:
            self._refused(2, status)

    # -- FMU state ---------------------------------------------------------------------

    def save_state(self) -> bytes:
        """Return the FMU state serialized to bytes (restore it with :meth:`restore_state`)."""
        fmu = self._fmu
        try:
            state = fmu.getFMUState()
            try:
                return fmu.serializeFMUState(state)
            finally:
                fmu.freeFMUState(state)
        except FMICallException as error:
            raise self._plant_error(error) from error

    def restore_state(self, data: bytes, k: int) -> None:
        """Restore a state from :meth:`save_state` taken after ``k`` steps."""
        fmu = self._fmu
        try:
            if self.fmi == 2:
                state = fmu.deSerializeFMUstate(data)
            else:
                state = fmu.deserializeFMUState(data)
            try:
                fmu.setFMUState(state)
            finally:
                fmu.freeFMUState(state)
        except FMICallException as error:
            raise self._plant_error(error) from error
        self.k = int(k)
        self._failed = False
        # The restored FMU holds the d_ext of the snapshot; resend the next one given.
        self._d_ext_last = None

    # -- lifetime ----------------------------------------------------------------------

    def close(self) -> None:
        """Terminate and free the FMU instance; calling it again does nothing."""
        if self._closed:
            return
        self._closed = True
        fmu, self._fmu = self._fmu, None
        if fmu is None or not fmu.component:
            release_fmi2_callbacks(getattr(self, "_log_key", 0))
            return
        if not self._failed:
            try:
                fmu.terminate()
            except FMICallException:
                # Freeing is still right after a refused terminate.
                _LOGGER.debug("terminate failed while closing the plant", exc_info=True)
        fmu.freeInstance()
        release_fmi2_callbacks(getattr(self, "_log_key", 0))

    def __enter__(self) -> "FmuPlant":
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        self.close()

    def __del__(self) -> None:
        # Best effort only: an explicit close() / with-block is the supported way.
        if getattr(self, "_closed", True) is False:
            try:
                self.close()
            except Exception:  # noqa: BLE001 - nothing may escape __del__
                pass
