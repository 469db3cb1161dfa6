"""The bench as functions: load or build a scenario, run it, reproduce the paper, run a sweep.

Each function delegates to ``orchestration`` (the machinery stays there); ``wmr-cosim`` is a
thin command line over these. See ``docs/api.md``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from controller_service.realtime import realtime_request_line
from orchestration.campaigns import SweepResult, SweepSpec
from orchestration.links.connection import DEFAULT_CONTROL_TIMEOUT, ControllerOptionError, ControllerOptions, open_controller
from orchestration.run import RunResult
from orchestration.scenario import Scenario, ScenarioError, load_scenario, scenario_from_dict

__all__ = ["RunResult", "as_scenario", "run", "reproduce", "sweep", "export_controller", "export_ssp"]

ScenarioLike = Scenario | str | os.PathLike | Mapping[str, Any]


def as_scenario(scenario: ScenarioLike, overrides: Mapping[str, Any] | None = None, *, mode: str | None = None,
                seed: int | None = None) -> Scenario:
    """A validated scenario from a Scenario, a TOML file or a table, with overrides applied.

    Parameters
    ----------
    scenario : Scenario, path or mapping
        A loaded scenario, a scenario file, or a (partial) scenario table as ``dict``.
    overrides : mapping, optional
        Dotted keys and values, as ``--set`` (``{"controller.kind": "fc"}``).
    mode : {"lockstep", "realtime"} or None, default None
        ``simulation.mode``; None keeps the scenario's.
    seed : int or None, default None
        ``simulation.seed``; None keeps the scenario's.

    Raises
    ------
    ScenarioError
        ``FILE: key: got X, expected Y`` for anything that cannot run.
    TypeError
        If ``scenario`` is none of the above.
    """
    extra = dict(overrides or {})
    if mode is not None:
        extra["simulation.mode"] = mode
    if seed is not None:
        extra["simulation.seed"] = seed
    if isinstance(scenario, Scenario):
        return scenario.with_overrides(extra) if extra else scenario
    if isinstance(scenario, (str, os.PathLike)):
        return load_scenario(scenario, extra)
    if isinstance(scenario, Mapping):
        return scenario_from_dict(scenario, overrides=extra)
    raise TypeError(f"scenario: got {type(scenario).__name__}, expected a Scenario, a file path or a dict")


def _controller_options(link: str | None, connect: Sequence[str], service_id: str | None,
                        zenoh_config: str | os.PathLike | None, zenoh_mode: str | None, low_latency: bool | None,
                        control_timeout: float, embedded_args: Sequence[str] = (), ros2_namespace: str = "/",
                        ros2_domain: int = 0) -> ControllerOptions:
    if isinstance(connect, str):   # one endpoint given as a string, not a list of characters
        connect = (connect,)
    return ControllerOptions(link=link, connect=tuple(connect), service_id=service_id, zenoh_config=zenoh_config,
                             zenoh_mode=zenoh_mode, low_latency=low_latency, control_timeout=control_timeout,
                             embedded_args=tuple(embedded_args), ros2_namespace=ros2_namespace,
                             ros2_domain=ros2_domain)


def _source(scenario: ScenarioLike) -> str:
    """How errors name the scenario before it is loaded."""
    if isinstance(scenario, Scenario):
        return scenario.source
    return str(scenario) if isinstance(scenario, (str, os.PathLike)) else "<scenario>"


def _embedded_service_arguments(scenario: Scenario) -> list[str]:
    """What the run's embedded service needs for this scenario: its own law allowed (a user
    law) and, in real time, the run's real-time privileges."""
    from controller_service.realtime import service_arguments
    from orchestration.links import law_service_arguments

    realtime = service_arguments(scenario.realtime_settings()) if scenario.mode == "realtime" else []
    return [*law_service_arguments(scenario.controller_kind, scenario.base_dir), *realtime]


def live_address(live: str | int | tuple[str, int]) -> tuple[str, int]:
    """``(host, port)`` of a ``live`` argument: ``"[HOST:]PORT"``, a port, or a ``(host, port)`` pair.

    Raises
    ------
    LiveError
        ``--live: got 'abc', expected [HOST:]PORT with PORT in 1..65535``.
    """
    import argparse

    from controller_service.argtypes import host_port
    from orchestration.live import LiveError

    if isinstance(live, tuple) and len(live) == 2:   # (host, port): port 0 is any free port
        host, port = live
        if isinstance(host, str) and host and isinstance(port, int) and 0 <= port <= 65535:
            return host, port
    text = str(live) if isinstance(live, (str, int)) and not isinstance(live, bool) else repr(live)
    try:
        return host_port(text)
    except argparse.ArgumentTypeError as exc:
        raise LiveError(str(exc)) from None


def _start_live(address: tuple[str, int], rate: float, kind: str, name: str, log: Callable[[str], None] | None,
                **scenario):
    """Bind the live stream's server (before anything runs: a port in use is an error now) and say where it is."""
    from orchestration.live import SUBPROTOCOL, LiveStream
    from orchestration.live.stream import is_loopback

    stream = LiveStream(*address, kind=kind, rate_hz=rate, name=f"wmr-cosim {kind} {name}", **scenario)
    if log is not None:
        log(f"live: {stream.url} (Foxglove WebSocket, {SUBPROTOCOL}; layout docs/foxglove/wmr-cosim-layout.json)")
        if not is_loopback(address[0]):
            log(f"live: {address[0]} is not loopback: the stream is unauthenticated, anyone who can reach port "
                f"{stream.port} there sees the run")
    return stream


def run(scenario: ScenarioLike, *, overrides: Mapping[str, Any] | None = None, out: str | os.PathLike | None = None,
        link: str | None = None, mode: str | None = None, seed: int | None = None, connect: Sequence[str] = (),
        service_id: str | None = None, zenoh_config: str | os.PathLike | None = None, zenoh_mode: str | None = None,
        low_latency: bool | None = None, figures: bool = True, step_timeout: float | None = None,
        control_timeout: float = DEFAULT_CONTROL_TIMEOUT, keep_series: bool = True, record: str | None = None,
        ros2_namespace: str = "/", ros2_domain: int = 0, progress: Callable[[int], None] | None = None,
        log: Callable[[str], None] | None = None, live: str | tuple[str, int] | None = None,
        live_rate: float = 50.0) -> RunResult:
    """Run one scenario, lockstep or real time, over any link.

    Parameters
    ----------
    scenario : Scenario, path or mapping
        What to run (see :func:`as_scenario`).
    overrides : mapping, optional
        Dotted scenario keys, as ``--set``.
    out : path or None, default None
        Output directory (``timeseries.csv``, ``metrics.json``, ``scenario.toml``, ``figures/``);
        None writes nothing and keeps the result in memory only.
    link : {"inproc", "zenoh", "ros2"} or None, default None
        ``inproc``: the law in this process. ``zenoh``: a controller service — a deployed one if
        ``connect``, ``service_id`` or ``zenoh_config``'s connect endpoints name it, else an
        embedded one started for this run. ``ros2``: the plant as a ROS 2 robot for a ROS 2
        controller, over rmw_zenoh's router (``connect``, default ``tcp/localhost:7447``), in
        real time (docs/ros2.md). None: ``zenoh`` if any of ``connect``,
        ``service_id``, ``zenoh_config``, ``zenoh_mode``, ``low_latency`` is given, else
        ``inproc``. (``wmr-cosim run`` defaults to ``zenoh``.)
    mode : {"lockstep", "realtime"} or None, default None
        Time algorithm; None keeps the scenario's ``simulation.mode`` (``realtime`` with ``ros2``).
    seed : int or None, default None
        Noise seed; None keeps the scenario's ``simulation.seed``.
    connect : sequence of str, default ()
        Endpoints of a deployed service (``tcp/192.0.2.10:7447``).
    service_id : str or None, default None
        The deployed service's id (None: ``default`` when a service is deployed).
    zenoh_config : path or None, default None
        Zenoh JSON5 configuration of this side (TLS, authentication, endpoints).
    zenoh_mode : {"peer", "client"} or None, default None
        Session mode; None keeps the configuration's (``peer``).
    low_latency : bool or None, default None
        Zenoh's low-latency transport (a deployed service must use it too). None: on for an
        embedded service of a lockstep run without ``zenoh_config``, else off
        (``ControllerOptions``); the ``service`` block of metrics.json says which.
    figures : bool, default True
        Draw the figures into ``out/figures`` (only with ``out``).
    step_timeout : float or None, default None
        Seconds a lockstep step waits for its command; None: the scenario's ``link.step_timeout``.
    control_timeout : float, default 5.0
        Seconds to wait for the service's control-plane answers.
    keep_series : bool, default True
        Keep every row in memory as ``series`` (8 bytes per column and step, about 7 MB for
        20 s at 1 kHz); False for long runs whose rows only need to reach ``out``.
    record : {"mcap"} or None, default None
        Also write ``out/run.mcap``, a rosbag2 MCAP file of standard ROS 2 messages (needs ``out``).
    ros2_namespace : str, default "/"
        ``ros2``: the robot's namespace.
    ros2_domain : int, default 0
        ``ros2``: the ROS domain id.
    progress : callable, optional
        Called with the step index about 100 times per run.
    log : callable, optional
        Called with one line saying which controller answered, before the run starts (and,
        with ``live``, one saying where the stream is).
    live : str or (host, port) or None, default None
        Serve the run as it goes over the Foxglove WebSocket protocol on ``"[HOST:]PORT"``
        (HOST defaults to 127.0.0.1; docs/live.md). The port is bound before anything runs.
    live_rate : float, default 50.0
        States per second of the stream at most (the steps between are not streamed).

    Returns
    -------
    RunResult
        Also when the run failed: see ``status`` and ``metrics["message"]``.

    Raises
    ------
    ScenarioError
        A bad scenario, override or controller option (``ControllerOptionError``), before
        anything runs.
    NoControllerService
        No controller service answered (the message names the id, the endpoints tried and the
        likely causes); nothing ran.
    LinkError
        ``ros2``: no Zenoh session towards the router could be opened; nothing ran.
    TypeError
        If ``scenario`` is not a Scenario, a path or a mapping.
    """
    from orchestration.figures import run_figures
    from orchestration.run import run_scenario

    if record not in (None, "mcap"):
        raise ScenarioError.from_message("--record", f"got {record!r}, expected 'mcap' or None")
    if record is not None and out is None:
        raise ScenarioError.from_message("--record", f"got {record!r} without an output directory, expected out")
    if link == "ros2":   # a ROS 2 robot runs in real time
        if mode == "lockstep":
            raise ScenarioError(_source(scenario), "simulation.mode (--mode)", "lockstep",
                                "'realtime' with --link ros2")
        mode = "realtime"
    address = live_address(live) if live is not None else None
    if isinstance(live_rate, bool) or not isinstance(live_rate, (int, float)) or not math.isfinite(live_rate) \
            or live_rate <= 0:
        raise ScenarioError.from_message("--live-rate", f"got {live_rate!r}, expected a number > 0")
    scenario = as_scenario(scenario, overrides, mode=mode, seed=seed)
    options = _controller_options(link, connect, service_id, zenoh_config, zenoh_mode, low_latency, control_timeout,
                                  _embedded_service_arguments(scenario), ros2_namespace, ros2_domain)
    if step_timeout is None:
        step_timeout = scenario.data["link"]["step_timeout"]
    stream = _start_live(address, live_rate, "run", scenario.name, log, scenario=scenario) \
        if address is not None else None
    if log is not None and scenario.mode == "realtime":   # what the run asks for, before anything starts
        log(f"real time: {realtime_request_line(scenario.realtime_settings())}")
    link_table = scenario.data["link"]
    try:
        with open_controller(options, step_timeout=step_timeout, lockstep=scenario.mode == "lockstep",
                             checkpoint_every=link_table["checkpoint_every"],
                             failover_after=link_table["failover_after"]) as controller:
            if log is not None:
                log(controller.describe())
            raw = run_scenario(scenario, out, controller.factory(), link_name=controller.link, progress=progress,
                               on_crash=controller.kill, keep_series=keep_series, service=controller.service,
                               live=stream)
    finally:
        if stream is not None:
            stream.close()
    if record == "mcap":   # every step recorded, even of a run that stopped early
        from orchestration.recorders.mcap import write_run_mcap

        rows = {"columns": raw.columns, "rows": raw.series} if raw.series is not None else {}
        write_run_mcap(raw.out_dir, **rows)
    if figures and raw.out_dir is not None and raw.figure_rows:
        run_figures(raw.figure_rows, raw.out_dir / "figures",
                    title=f"{scenario.controller_kind.upper()} {scenario.name}",
                    gamma=scenario.data["metrics"]["gamma"])
    return raw


def reproduce(out: str | os.PathLike = "results/reproduce", *, overrides: Mapping[str, Any] | None = None,
              link: str | None = None, connect: Sequence[str] = (), service_id: str | None = None,
              zenoh_config: str | os.PathLike | None = None, zenoh_mode: str | None = None,
              low_latency: bool | None = None, step_timeout: float | None = None,
              control_timeout: float = DEFAULT_CONTROL_TIMEOUT, progress: bool = False,
              log: Callable[[str], None] | None = None, keep_series: bool = True) -> dict[tuple[str, str], RunResult]:
    """Reproduce the paper: HC, FTC and FC in cases C1 and C2, Table I, the claims, Figs. 3–5.

    Writes ``table1.md``, ``table1.csv``, ``claims.md``, ``figures/`` and ``runs/<kind>_<case>/``
    into ``out`` (docs/reproduction.md).

    Parameters
    ----------
    out : path, default "results/reproduce"
        Output directory.
    overrides : mapping, optional
        Scenario overrides applied to all six runs (``{"simulation.duration": 5.0}``).
    link, connect, service_id, zenoh_config, zenoh_mode, low_latency, control_timeout
        As :func:`run` (the link defaults to ``inproc`` unless a Zenoh option is given;
        ``wmr-cosim reproduce`` defaults to ``zenoh``, six sessions on one embedded service).
    step_timeout : float or None, default None
        Seconds a lockstep step waits; None: the scenarios' ``link.step_timeout``.
    progress : bool, default False
        Show a progress line on stderr.
    log : callable, optional
        Called with one line saying which controller answered.
    keep_series : bool, default True
        Keep each run's rows in memory (``result["e_y"]``, ~7 MB a run); False (as
        ``wmr-cosim reproduce``): the CSV writer processes derive the rows on the other core.

    Returns
    -------
    dict
        ``{(controller, case): RunResult}``, e.g. ``results[("hc", "c2")]``.

    Raises
    ------
    ScenarioError, NoControllerService
        As :func:`run`; both cases are validated before anything starts.
    """
    from orchestration import reproduce as paper

    if link == "ros2":
        raise ControllerOptionError("--link", link, "inproc or zenoh (the paper's runs are lockstep)")
    options = _controller_options(link, connect, service_id, zenoh_config, zenoh_mode, low_latency, control_timeout)
    # the drawing processes first: their second of imports overlaps the checks and the service's start
    with paper.figure_pool() as drawing:
        scenarios = paper.paper_scenarios(overrides)   # all six validated before anything starts
        link_table = scenarios[("hc", "c1")].data["link"]
        if step_timeout is None:
            step_timeout = link_table["step_timeout"]
        lockstep = all(s.mode == "lockstep" for s in scenarios.values())
        with open_controller(options, step_timeout=step_timeout, lockstep=lockstep,
                             checkpoint_every=link_table["checkpoint_every"],
                             failover_after=link_table["failover_after"]) as controller:
            if log is not None:
                log(controller.describe())
            raw = paper.reproduce(out, controller.factory, link_name=controller.link, overrides=overrides,
                                  progress=progress, service=controller.service, scenarios=scenarios,
                                  keep_series=keep_series, group=controller.group, drawing=drawing)
    return raw


def sweep(spec: SweepSpec | str | os.PathLike, out: str | os.PathLike, *, workers: int | None = None,
          scheduler: str | None = None, keep_runs: bool = False, progress: bool = False,
          max_runs: int | None = None, record: str | None = None, live: str | tuple[str, int] | None = None,
          log: Callable[[str], None] | None = None) -> SweepResult:
    """Run a campaign: a base scenario over axes of scenario keys (docs/campaigns.md).

    Parameters
    ----------
    spec : SweepSpec or path
        A sweep file (TOML) or a loaded one (``orchestration.campaigns.load_sweep``).
    out : path
        Output directory; a second call into the same directory resumes.
    workers : int or None, default None
        Local worker processes; None: the number of CPUs.
    scheduler : str or None, default None
        A Dask scheduler ``tcp://HOST:PORT`` instead of local processes.
    keep_runs : bool, default False
        Keep each run's files under ``out/runs/<run id>/``.
    progress : bool, default False
        Show a progress line on stderr.
    max_runs : int or None, default None
        Run at most this many of the pending runs (the next call finishes the sweep).
    record : {"mcap"} or None, default None
        Also write each kept run's ``run.mcap`` (needs ``keep_runs``).
    live : str or (host, port) or None, default None
        Serve the sweep's progress and each finished run's record over the Foxglove WebSocket
        protocol on ``"[HOST:]PORT"`` (docs/live.md).
    log : callable, optional
        Called with one line saying where the live stream is.

    Returns
    -------
    SweepResult
        ``records`` (one per run, with its metrics), ``complete``, ``failed``, ``out_dir``.

    Raises
    ------
    SweepError
        A bad sweep file or run, before anything runs (a ``ScenarioError``).
    """
    from orchestration.campaigns import SweepError, run_sweep

    if record not in (None, "mcap"):
        raise SweepError.from_message("--record", f"got {record!r}, expected 'mcap' or None")
    if record and not keep_runs:
        raise SweepError.from_message("--record", f"got {record} without --keep-runs, expected --keep-runs "
                                                  "(the bag is a run's file)")
    address = live_address(live) if live is not None else None
    name = spec.name if isinstance(spec, SweepSpec) else Path(spec).stem   # the server's name, as a run's
    stream = _start_live(address, 1.0, "sweep", name, log) if address is not None else None
    try:
        return run_sweep(spec, out, workers=workers, scheduler=scheduler, keep_runs=keep_runs, progress=progress,
                         max_runs=max_runs, record=record, live=stream)
    finally:
        if stream is not None:
            stream.close()



def export_controller(scenario: ScenarioLike, out: str | os.PathLike, *, fmi_version: int = 2,
                      overrides: Mapping[str, Any] | None = None) -> Path:
    """Write the scenario's built-in law, gains, robot model and reference as a controller FMU.

    Parameters
    ----------
    scenario : Scenario, path or mapping
        As for :func:`run`.
    out : path
        The ``.fmu`` file to write.
    fmi_version : {2, 3}, default 2
        FMI version of the co-simulation FMU.
    overrides : mapping, optional
        Dotted scenario keys to override first.

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    ScenarioError
        A bad scenario, or one that cannot be exported (a user law: ``ExportError``).
    """
    from orchestration.export import export_controller as export

    return export(as_scenario(scenario, overrides), out, fmi_version=fmi_version)


def export_ssp(scenario: ScenarioLike, out: str | os.PathLike, *, fmi_version: int | None = None,
               overrides: Mapping[str, Any] | None = None) -> Path:
    """Write the scenario as an SSP 1.0 archive: plant, sensor, controller (and disturbance) FMUs.

    Parameters
    ----------
    scenario : Scenario, path or mapping
        As for :func:`run`.
    out : path
        The ``.ssp`` file to write.
    fmi_version : {2, 3}, optional
        FMI version of the FMUs; default the scenario's ``simulation.fmi``.
    overrides : mapping, optional
        Dotted scenario keys to override first.

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    ScenarioError
        A bad scenario, or one that cannot be exported (a user law, faults: ``ExportError``).
    """
    from orchestration.export import export_ssp as export

    return export(as_scenario(scenario, overrides), out, fmi_version=fmi_version)
