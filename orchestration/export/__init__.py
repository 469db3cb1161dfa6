"""Exports of a scenario for other tools: its controller as an FMU, the whole case as an SSP.

- :mod:`.controller`: :func:`export_controller`, the scenario's built-in law with its gains,
  robot model and reference as an FMI 2.0 / 3.0 co-simulation FMU (``wmr-cosim export
  controller``);
- :mod:`.ssp`: :func:`export_ssp`, an SSP 1.0 archive of plant, sensor and controller
  (``wmr-cosim export ssp``).

See docs/fmi.md.
"""

from .controller import ExportError, export_controller
from .ssp import export_ssp

__all__ = ["ExportError", "export_controller", "export_ssp"]
