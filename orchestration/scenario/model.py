"""The scenario: the typed description of one co-simulation run, and every default of it.

Every default of ``WMR-SPEC.md`` §9 is in :data:`DEFAULTS`: the run's tables here, the
controller's (``[robot]``, ``[reference]``, ``[controller]``) from
``controller_service.scenario_tables``, which the ROS 2 controller node reads too. A scenario
file only states what differs from the defaults.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller_service.design import DEFAULT_EPSILON, DEFAULT_GAMMA, DEFAULT_RHO
from controller_service.laws import ControlLaw, resolve_law
from controller_service.realtime import DEFAULT_PRIORITY
from controller_service.robot import RobotGeometry
from controller_service.scenario_tables import CONTROLLER_DEFAULTS, REFERENCE_DEFAULTS, ROBOT_DEFAULTS, geometry_of

from ..faults import FAULT_DEFAULTS

__all__ = ["Scenario", "DEFAULTS", "PAPER_DISTURBANCE", "CHANNELS", "COUPLINGS"]

#: How the controller's command reaches the plant in lockstep (``simulation.coupling``,
#: docs/fmi.md "Coupling"): ``feedthrough``, the command of step k from the measurement of
#: step k, held over [t_k, t_k+1) (a discrete controller in Simulink); ``jacobi``, as a
#: fixed-step Jacobi master couples the exported plant, sensor and controller FMUs (libcosim,
#: Ecos): each connection delivers what its source gave one communication step before.
COUPLINGS = ("feedthrough", "jacobi")

CHANNELS = ("x", "y", "theta", "phi")

#: The paper's disturbance of case C2 (spec §1) as per-channel sinusoid profiles:
#: d1 = 0.1 + 0.1 sin 2t, d2 = −0.1 − 0.1 cos 2t = −0.1 + 0.1 sin(2t − π/2), d3 = 0.1, d4 = −0.1.
PAPER_DISTURBANCE = {
    "d1": {"bias": 0.1, "amp": 0.1, "omega": 2.0, "phase": 0.0},
    "d2": {"bias": -0.1, "amp": 0.1, "omega": 2.0, "phase": -math.pi / 2},
    "d3": {"bias": 0.1, "amp": 0.0, "omega": 0.0, "phase": 0.0},
    "d4": {"bias": -0.1, "amp": 0.0, "omega": 0.0, "phase": 0.0},
}

_ZERO_PROFILE = {"bias": 0.0, "amp": 0.0, "omega": 0.0, "phase": 0.0}

#: Every default in one place (spec §9). Source of each: paper (P) or ours (O).
DEFAULTS: dict[str, Any] = {
    "name": "",
    "description": "",
    "simulation": {
        "duration": 20.0,        # O: fits Table I's ISV magnitudes
        "step": 1e-3,            # P: ode4 at 1 ms
        "mode": "lockstep",      # O
        "seed": 0,               # O
        "fmi": 2,                # O: FMI version of the plant FMU
        "coupling": "feedthrough",   # O: how the command reaches the plant in lockstep (loops.COUPLINGS)
    },
    "robot": dict(ROBOT_DEFAULTS),          # l, delta, phi_max, x0, y0, theta0, phi0
    "reference": dict(REFERENCE_DEFAULTS),  # P: x_d = t, y_d = sin(πt)
    "disturbance": {
        "kind": "none",          # "none" | "paper" | "sinusoid" (per channel d1…d4 tables)
        "step_time": None,       # a step added to d from this time on (s) ...
        "step_value": [0.0, 0.0, 0.0, 0.0],   # ... of this size per channel
    },
    "noise": {
        "kind": "none",          # "none" | "band_limited" (Simulink's block) | "gaussian"
        "power": 1e-4,           # P: noise power per channel (band_limited)
        "sample_time": 1e-3,     # P: 1 ms
        "std": 0.0,              # gaussian: standard deviation per channel
    },
    "controller": copy.deepcopy(CONTROLLER_DEFAULTS),   # P: gains default to the paper's, per law
    # O: the paper gives no γ, ρ, ε; these are the design check's (`wmr-cosim design`)
    "metrics": {"gamma": DEFAULT_GAMMA, "rho": DEFAULT_RHO, "epsilon": DEFAULT_EPSILON},
    "realtime": {
        "watchdog": 0.02,        # O: a command older than this (s) is stale
        "on_stale": "stop",      # "stop" (safe stop, v = 0) | "hold" the last command
        # O: SCHED_FIFO priority of the loop, 0 = normal; ros2_control's 50 (docs/realtime.md)
        "priority": DEFAULT_PRIORITY,
        "cpu": [],               # O: CPUs of every thread of the run, [] = any
        "lock_memory": True,     # O: mlockall with priority > 0 (ros2_control's lock_memory)
    },
    # O: lockstep command wait (s); over a deployed pool, a checkpoint every N steps (0: none, no
    # failover) and, in real time, how long without a fresh command moves the session (s)
    "link": {"step_timeout": 0.5, "checkpoint_every": 50, "failover_after": 0.01},
    "faults": dict(FAULT_DEFAULTS),  # O: none unless asked (orchestration/faults.py)
    # O: the plant; model None and fmu None: the built-in "wmr" (orchestration/plant_spec.py)
    "plant": {"model": None, "fmu": None, "variables": {}, "start": {}},
}


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``data`` is the resolved nested table (defaults filled in)."""

    data: dict
    source: str = "<scenario>"
    base_dir: Path = Path(".")

    # Convenience views of the fields the master reads on every run.
    @property
    def name(self) -> str:
        return self.data["name"] or Path(self.source).stem

    @property
    def step(self) -> float:
        return self.data["simulation"]["step"]

    @property
    def n_steps(self) -> int:
        """Number of steps: duration / step, rounded (time is k·h with integer k)."""
        sim = self.data["simulation"]
        return int(round(sim["duration"] / sim["step"]))

    @property
    def mode(self) -> str:
        return self.data["simulation"]["mode"]

    @property
    def coupling(self) -> str:
        """``simulation.coupling``: ``feedthrough`` or ``jacobi`` (``orchestration.loops.COUPLINGS``)."""
        return self.data["simulation"]["coupling"]

    @property
    def seed(self) -> int:
        return self.data["simulation"]["seed"]

    @property
    def controller_kind(self) -> str:
        return self.data["controller"]["kind"]

    @property
    def gains(self) -> dict:
        return dict(self.data["controller"]["gains"])

    def law_class(self) -> type[ControlLaw]:
        """The class ``controller.kind`` names; a user law is imported from ``base_dir`` or the Python path."""
        return resolve_law(self.controller_kind, search_path=(self.base_dir,))

    @property
    def geometry(self) -> RobotGeometry:
        return geometry_of(self.data)

    def reference(self):
        """The reference trajectory of the ``[reference]`` table (a new object each call)."""
        from controller_service.references import reference_from_table

        return reference_from_table(self.data["reference"], base_dir=self.base_dir)

    def initial_state(self) -> tuple[float, float, float, float]:
        r = self.data["robot"]
        return (r["x0"], r["y0"], r["theta0"], r["phi0"])

    def disturbance_profiles(self) -> dict[str, dict[str, float]]:
        """Per-channel sinusoid profiles d_i(t) = bias + amp sin(ω t + phase) for the FMU."""
        dist = self.data["disturbance"]
        if dist["kind"] == "paper":
            return copy.deepcopy(PAPER_DISTURBANCE)
        if dist["kind"] == "sinusoid":
            return {f"d{i}": {**_ZERO_PROFILE, **dist.get(f"d{i}", {})} for i in range(1, 5)}
        return {f"d{i}": dict(_ZERO_PROFILE) for i in range(1, 5)}

    def disturbance_step(self) -> tuple[int, tuple[float, float, float, float]] | None:
        """(step index from which it applies, value per channel), or None."""
        dist = self.data["disturbance"]
        if dist["step_time"] is None:
            return None
        return int(round(dist["step_time"] / self.step)), tuple(dist["step_value"])

    def realtime_settings(self):
        """The real-time privileges the run asks for (``realtime.priority``, ``.cpu``, ``.lock_memory``)."""
        from controller_service.realtime import RealtimeSettings

        rt = self.data["realtime"]
        return RealtimeSettings(priority=rt["priority"], cpus=tuple(rt["cpu"]), lock_memory=rt["lock_memory"])

    def plant(self):
        """The plant to run: FMU, role mapping and start values (:class:`orchestration.plant_spec.PlantSetup`)."""
        from ..plant_spec import plant_setup

        return plant_setup(self.data)

    def fmu_parameters(self) -> dict[str, float]:
        """Values set in the plant FMU before initialization, by FMU variable name."""
        return self.plant().parameters

    def to_toml(self) -> str:
        """The resolved scenario as TOML (keys whose value is None are left out)."""
        import tomli_w

        return tomli_w.dumps(_drop_none(self.data))

    def with_overrides(self, overrides: Mapping[str, Any]) -> "Scenario":
        """A new scenario: this one with dotted-key ``overrides`` applied, validated again."""
        from .loading import scenario_from_dict
        from .overrides import set_dotted

        data = copy.deepcopy(self.data)
        for key, value in overrides.items():
            set_dotted(data, key, value)
        return scenario_from_dict(data, source=self.source, base_dir=self.base_dir)


def _drop_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    return value
