"""wmr-cosim as a Python API: the whole test bench for scripts and notebooks.

>>> import wmr_cosim
>>> result = wmr_cosim.run("scenarios/paper_c2.toml", overrides={"controller.kind": "fc"})  # doctest: +SKIP
>>> result.status, result.metrics["iae_paper"]["y"], result["e_y"][-1]                       # doctest: +SKIP

* :func:`load_scenario` (a TOML file) and :func:`scenario_from_dict` (a table), both with
  overrides; :class:`Scenario` is the validated result (``.with_overrides``).
* :func:`run`: one run, lockstep or real time, in process, over Zenoh (an embedded service
  or a deployed one) or as a ROS 2 robot; returns a :class:`RunResult` with status, metrics and the time series
  as NumPy arrays by column name.
* :func:`reproduce`: the paper's six runs, Table I, the claims and figures.
* :func:`sweep`: a campaign over axes of scenario keys.

Errors are the command line's: :class:`ScenarioError` (``FILE: key: got X, expected Y``;
:class:`SweepError` and :class:`ControllerOptionError` are ones), :class:`NoControllerService`
and the :class:`LinkError` family. See ``docs/api.md``.
"""

from importlib.metadata import PackageNotFoundError, version

from orchestration.links.connection import ControllerOptionError, NoControllerService
from orchestration.links import ControllerLost, ControllerTimeout, LinkError
from orchestration.scenario import Scenario, ScenarioError, load_scenario, scenario_from_dict
from orchestration.campaigns import SweepError, SweepResult, load_sweep

from .api import RunResult, as_scenario, export_controller, export_ssp, reproduce, run, sweep

try:
    __version__ = version("wmr-cosim")
except PackageNotFoundError:   # a source tree that was never installed
    __version__ = "unknown"

__all__ = [
    "__version__", "Scenario", "load_scenario", "scenario_from_dict", "as_scenario", "load_sweep",
    "run", "reproduce", "sweep", "export_controller", "export_ssp", "RunResult", "SweepResult",
    "ScenarioError", "SweepError", "ControllerOptionError", "NoControllerService", "LinkError",
    "ControllerTimeout", "ControllerLost",
]
