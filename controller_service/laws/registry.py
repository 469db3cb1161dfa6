"""The one resolver from a ``controller.kind`` to a control-law class.

A kind is one of

* a built-in name: ``"hc"``, ``"fc"``, ``"ftc"`` (:data:`BUILTIN_LAWS`);
* an import path ``"package.module:ClassName"``, imported from the given folders (a scenario's
  own folder, a service's ``--law-path``) or else from the Python path;
* a name an installed package registers under the entry-point group :data:`ENTRY_POINT_GROUP`
  (``[project.entry-points."wmr_cosim.laws"]`` in its ``pyproject.toml``).

:func:`resolve_law` imports whatever it is asked to: it is for the operator's own process (the
orchestrator, the service at startup). The controller service never calls it for a network
request; it looks the kind up in the table of laws its operator allowed (:func:`allowed_laws`)
and refuses anything else with :class:`LawNotAllowedError` before any import.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import keyword
import sys
import threading
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from importlib import metadata

from .base import DIAGNOSTIC_FIELDS, ControlLaw, GainError
from .feedback_linearization import FeedbackLinearizationController
from .finite_time import FiniteTimeController
from .hinf import HInfController

__all__ = ["BUILTIN_LAWS", "ENTRY_POINT_GROUP", "LawSpecError", "LawNotAllowedError", "resolve_law",
           "allowed_laws", "lookup_allowed", "is_builtin", "law_step_error", "check_diagnostics"]

#: The laws of the paper, by kind. A user law may not take these names.
BUILTIN_LAWS: dict[str, type[ControlLaw]] = {
    HInfController.kind: HInfController,
    FeedbackLinearizationController.kind: FeedbackLinearizationController,
    FiniteTimeController.kind: FiniteTimeController,
}

#: Entry-point group under which installed packages register laws by name.
ENTRY_POINT_GROUP = "wmr_cosim.laws"

_FIELD = "controller.kind"
# Laws resolved in this process, by kind: later lookups (the in-process link) need no folder.
_resolved: dict[str, type[ControlLaw]] = {}
# Held while sys.path carries a law folder, so two resolutions do not see each other's folders.
_import_lock = threading.RLock()


class LawSpecError(GainError):
    """A ``controller.kind`` that names no usable law; the message reads ``controller.kind: got X, expected Y``.

    A :class:`GainError` (so a :class:`ValueError`): every caller that refuses bad gains refuses
    a bad law name the same way.
    """

    def __init__(self, kind: Any, expected: str) -> None:
        super().__init__(f"{_FIELD}: got {kind!r}, expected {expected}")
        self.kind = kind


class LawNotAllowedError(LawSpecError):
    """A kind that is not built in and not among the laws the operator allowed; nothing was imported."""


def is_builtin(kind: Any) -> bool:
    """True for ``"hc"``, ``"fc"``, ``"ftc"``."""
    return isinstance(kind, str) and kind in BUILTIN_LAWS


def _expected_kinds() -> str:
    return ("one of " + ", ".join(repr(k) for k in BUILTIN_LAWS)
            + f", an import path 'package.module:ClassName' or a law registered under the entry-point group "
              f"{ENTRY_POINT_GROUP!r}")


def _is_dotted_name(text: str) -> bool:
    return bool(text) and all(part.isidentifier() and not keyword.iskeyword(part) for part in text.split("."))


def _entry_points() -> dict[str, "metadata.EntryPoint"]:
    from importlib import metadata   # here: imports that only a user law's lookup needs

    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _import_module(kind: str, module: str, search_path: Sequence[Path]) -> Any:
    with _import_lock:
        folders = [str(Path(p).resolve()) for p in search_path]
        sys.path[:0] = folders
        try:
            return importlib.import_module(module)
        except ModuleNotFoundError as exc:
            # Only the named module (or a parent package) missing is "not found"; a module the
            # law itself imports being missing is the law's import failing.
            if exc.name is not None and (module == exc.name or module.startswith(exc.name + ".")):
                where = ", ".join(folders + ["the Python path"])
                raise LawSpecError(kind, f"an importable module: no module {module!r} in {where}") from None
            raise LawSpecError(kind, f"a law whose module imports cleanly: importing {module!r} raised "
                                     f"{type(exc).__name__}: {exc}") from exc
        except Exception as exc:   # the law's own module raising while it is imported
            raise LawSpecError(kind, f"a law whose module imports cleanly: importing {module!r} raised "
                                     f"{type(exc).__name__}: {exc}") from exc
        finally:
            for folder in folders:   # the copies inserted above come first; others' entries stay
                sys.path.remove(folder)


def _load_entry_point(kind: str, entry_point: "metadata.EntryPoint") -> Any:
    try:
        return entry_point.load()
    except Exception as exc:
        raise LawSpecError(kind, f"a law whose module imports cleanly: loading entry point {entry_point.value!r} "
                                 f"of {ENTRY_POINT_GROUP!r} raised {type(exc).__name__}: {exc}") from exc


def _check_law_class(kind: str, obj: Any, where: str) -> type[ControlLaw]:
    if not (isinstance(obj, type) and issubclass(obj, ControlLaw)):
        what = f"a {type(obj).__name__}" if not isinstance(obj, type) else f"the class {obj.__name__}"
        raise LawSpecError(kind, f"a ControlLaw subclass (controller_service.laws.ControlLaw), {where} is {what}")
    if inspect.isabstract(obj):
        missing = ", ".join(sorted(obj.__abstractmethods__))
        raise LawSpecError(kind, f"a ControlLaw that implements every method, {where} does not implement {missing}")
    gains = getattr(obj, "Gains", None)
    if not (isinstance(gains, type) and dataclasses.is_dataclass(gains)):
        raise LawSpecError(kind, f"a ControlLaw with a Gains dataclass, {where}.Gains is {gains!r}")
    law_kind = getattr(obj, "kind", None)
    if not isinstance(law_kind, str) or not law_kind:
        raise LawSpecError(kind, f"a ControlLaw with a kind (a short name for messages), {where}.kind is {law_kind!r}")
    return obj


def resolve_law(kind: Any, *, search_path: Sequence[str | Path] = ()) -> type[ControlLaw]:
    """The law class a ``controller.kind`` names, importing it if needed.

    Parameters
    ----------
    kind : str
        A built-in name, ``"package.module:ClassName"`` or an entry-point name (module docstring).
    search_path : sequence of path, default ()
        Folders tried before the Python path for an import path (only while importing it).

    Returns
    -------
    type[ControlLaw]
        The class; resolving the same kind again in this process returns it without importing.

    Raises
    ------
    LawSpecError
        For a malformed import path, a missing module or attribute, an import that raises, an
        object that is not a concrete ``ControlLaw`` subclass, or an unknown name.
    """
    if not isinstance(kind, str):
        raise LawSpecError(kind, _expected_kinds())
    builtin = BUILTIN_LAWS.get(kind)
    if builtin is not None:
        return builtin
    cached = _resolved.get(kind)
    if cached is not None:
        return cached
    if ":" in kind:
        module, _, attribute = kind.partition(":")
        if not _is_dotted_name(module) or not _is_dotted_name(attribute):
            raise LawSpecError(kind, "an import path 'package.module:ClassName'")
        obj: Any = _import_module(kind, module, [Path(p) for p in search_path])
        for part in attribute.split("."):
            if not hasattr(obj, part):
                raise LawSpecError(kind, f"module {module!r} to define {attribute!r}")
            obj = getattr(obj, part)
        law = _check_law_class(kind, obj, repr(kind))
    else:
        entry_point = _entry_points().get(kind)
        if entry_point is None:
            raise LawSpecError(kind, _expected_kinds() + f" (registered: {', '.join(sorted(_entry_points())) or 'none'})")
        law = _check_law_class(kind, _load_entry_point(kind, entry_point), f"entry point {entry_point.value!r}")
    _resolved[kind] = law
    return law


def allowed_laws(kinds: Collection[str] = (), *, search_path: Sequence[str | Path] = ()
                 ) -> dict[str, type[ControlLaw]]:
    """The table of laws a controller service serves: the built-ins plus ``kinds``, resolved now.

    Raises
    ------
    LawSpecError
        For the first kind that does not resolve (the operator's mistake, reported at startup).
    """
    table = dict(BUILTIN_LAWS)
    for kind in kinds:
        table[kind] = resolve_law(kind, search_path=search_path)
    return table


def lookup_allowed(kind: Any, laws: Mapping[str, type[ControlLaw]]) -> type[ControlLaw]:
    """The class of ``kind`` in an allowed-laws table, importing nothing.

    Raises
    ------
    LawNotAllowedError
        For a string kind that is not in ``laws``.
    LawSpecError
        For a kind that is not a string.
    """
    if not isinstance(kind, str):
        raise LawSpecError(kind, "a law name (a string)")
    law = laws.get(kind)
    if law is None:
        raise LawNotAllowedError(kind, f"one of the laws this service's operator allowed: "
                                       f"{', '.join(repr(k) for k in laws)} (a user law needs "
                                       f"`wmr-controller --allow-law {kind}`)")
    return law


def law_step_error(kind: str, k: int, exc: BaseException) -> str:
    """The message of a ``law_error``, the same on every link."""
    return f"the law {kind!r} raised at step k={k}: {type(exc).__name__}: {exc}"


def check_diagnostics(diagnostics: Sequence[float]) -> Sequence[float]:
    """``diagnostics`` if it has the 10 fields of ``DIAGNOSTIC_FIELDS`` (the wire carries exactly those).

    Raises
    ------
    ValueError
        For any other length; both links report it as the law's ``law_error``.
    """
    if len(diagnostics) != len(DIAGNOSTIC_FIELDS):
        raise ValueError(f"diagnostics has {len(diagnostics)} fields, expected {len(DIAGNOSTIC_FIELDS)} "
                         f"({', '.join(DIAGNOSTIC_FIELDS)}; NaN where the law has none)")
    return diagnostics
