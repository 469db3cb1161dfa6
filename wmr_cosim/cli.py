"""``wmr-cosim``: run a scenario, reproduce the paper, run a sweep, check an H∞ design.

A thin layer over the Python API (``wmr_cosim``, docs/api.md): parse the arguments, call it,
print, map the outcome to an exit status.

Exit status: 0 ok; 1 a run that failed (diverged, plant error); 2 bad input (scenario file,
command-line value), before anything runs; 3 the controller was lost, timed out or went stale,
or no controller service answered (then nothing ran).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from controller_service.logs import configure_logging
from controller_service.argtypes import (LIVE_HOST, LIVE_PORT, host_port, log_level, non_negative_int, positive_int,
                                         positive_number, seconds, service_id)
from controller_service.realtime import DEFAULT_PRIORITY, add_realtime_arguments
from controller_service.ros2.wire import domain_argument
from controller_service.zenoh_config import add_zenoh_arguments

import wmr_cosim
from orchestration.links.connection import DEFAULT_CONTROL_TIMEOUT
from orchestration.scenario import apply_overrides

__all__ = ["main"]

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_CONTROLLER = 0, 1, 2, 3

#: The modules of the ``[bench]`` extra (pyproject.toml) by the distribution that installs them:
#: a controller host installs the base package only, where these are missing.
BENCH_MODULES = {"fmpy": "fmpy", "control": "control", "slycot": "slycot", "matplotlib": "matplotlib",
                 "PIL": "pillow", "tomli_w": "tomli-w", "distributed": "distributed", "orjson": "orjson",
                 "mcap": "mcap", "foxglove": "foxglove-sdk"}


def missing_bench_modules() -> list[str]:
    """The distributions of the ``[bench]`` extra that are not installed, in a stable order."""
    from importlib.util import find_spec

    missing = []
    for module, distribution in BENCH_MODULES.items():
        try:
            found = find_spec(module) is not None
        except (ImportError, ValueError):   # a module that is present but cannot be imported
            found = False
        if not found:
            missing.append(distribution)
    return missing


def _add_link_arguments(parser: argparse.ArgumentParser, *, ros2: bool = True) -> None:
    """The controller link's options; ``ros2``: also ``--link ros2`` and its options (``run`` only)."""
    group = parser.add_argument_group("controller link")
    links = ("zenoh", "inproc", "ros2") if ros2 else ("zenoh", "inproc")
    group.add_argument("--link", choices=links, default="zenoh",
                       help="zenoh (default): over the controller service; inproc: the same law in this process"
                            + ("; ros2: the plant as a ROS 2 robot for any ROS 2 controller (real time, docs/ros2.md)"
                               if ros2 else ""))
    if ros2:
        group.add_argument("--ros2-namespace", default="/", metavar="NS", help="--link ros2: the robot's namespace")
        group.add_argument("--ros2-domain", type=domain_argument, default=0, metavar="ID",
                           help="--link ros2: ROS domain id (default: 0)")
    group.add_argument("--service-id", type=service_id, default=None, metavar="ID",
                       help="the deployed service's --service-id; given, it means a deployed service "
                            "(default: 'default' for a deployed service)")
    group.add_argument("--control-timeout", type=seconds, default=DEFAULT_CONTROL_TIMEOUT, metavar="S",
                       help=f"seconds to wait for the service's control-plane answer "
                            f"(default: {DEFAULT_CONTROL_TIMEOUT:g})")
    group.add_argument("--step-timeout", type=seconds, default=None, metavar="S",
                       help="seconds to wait for a lockstep command (default: the scenario's link.step_timeout)")
    add_zenoh_arguments(
        parser, listen=False, scouting=False, low_latency_default=None, deprecated=False,
        connect_help="a deployed controller service's Zenoh endpoint (repeatable); an embedded service is "
                     "started only when no endpoint, --service-id or config names one",
        config_help="Zenoh JSON5 configuration (TLS, auth); its connect endpoints mean a deployed service; "
                    "--connect applies on top",
        low_latency_help="Zenoh's low-latency transport (the embedded service gets it too; a service reached "
                         "with --connect must run with --zenoh-low-latency). Default: on for an embedded "
                         "service of lockstep runs without --zenoh-config, else off")


def _set_overrides(args: argparse.Namespace) -> dict:
    """``--set`` pairs, then the real-time options ``--rt-priority``, ``--cpu``, ``--lock-memory``."""
    overrides = apply_overrides(args.set)
    for option, key in (("rt_priority", "realtime.priority"), ("cpu", "realtime.cpu"),
                        ("lock_memory", "realtime.lock_memory")):
        if getattr(args, option, None) is not None:
            overrides[key] = list(args.cpu) if option == "cpu" else getattr(args, option)
    return overrides


def _overrides(args: argparse.Namespace) -> dict:
    """:func:`_set_overrides`, then ``--mode`` and ``--seed`` (they win), for ``validate``."""
    overrides = _set_overrides(args)
    if getattr(args, "mode", None):
        overrides["simulation.mode"] = args.mode
    if getattr(args, "seed", None) is not None:
        overrides["simulation.seed"] = args.seed
    return overrides


def _controller_arguments(args: argparse.Namespace) -> dict:
    """The controller-link options as keyword arguments of ``wmr_cosim.run`` / ``reproduce``."""
    return dict(link=args.link, connect=args.connect, service_id=args.service_id, zenoh_config=args.zenoh_config,
                zenoh_mode=args.zenoh_mode, low_latency=args.zenoh_low_latency, step_timeout=args.step_timeout,
                control_timeout=args.control_timeout, log=print)


def _ros2_arguments(args: argparse.Namespace) -> dict:
    return dict(ros2_namespace=args.ros2_namespace, ros2_domain=args.ros2_domain)


def _add_live(parser: argparse.ArgumentParser, what: str, *, rate: bool) -> None:
    """``--live [HOST:]PORT`` (and ``--live-rate HZ`` for a run)."""
    group = parser.add_argument_group("live view (docs/live.md)")
    group.add_argument("--live", type=host_port, nargs="?", const=(LIVE_HOST, LIVE_PORT), default=None,
                       metavar="[HOST:]PORT",
                       help=f"serve {what} as it goes over the Foxglove WebSocket protocol (bare: "
                            f"{LIVE_HOST}:{LIVE_PORT}; HOST defaults to {LIVE_HOST}; unauthenticated)")
    if rate:
        group.add_argument("--live-rate", type=positive_number, default=50.0, metavar="HZ",
                           help="--live: states per second at most, of wall-clock time (default: 50); the steps "
                                "between are not streamed")


def _add_log_level(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log-level", type=log_level, default="WARNING", metavar="LEVEL",
                        help="Python log level of the bench's own log lines, any case (default: warning)")


def _cmd_run(args: argparse.Namespace) -> int:
    result = wmr_cosim.run(args.scenario, overrides=_set_overrides(args), mode=args.mode, seed=args.seed,
                           out=args.out, figures=not args.no_figures, record=args.record, keep_series=False,
                           live=args.live, live_rate=args.live_rate, **_controller_arguments(args),
                           **_ros2_arguments(args))
    m = result.metrics
    name = result.scenario.name
    iae = ", ".join(f"{k} {v:.4g}" for k, v in m["iae_paper"].items())
    print(f"{name}: {m['status']} after {m['steps']} steps "
          f"({m['timing']['steps_per_s'] or 0:.0f} steps/s over {m['link']}); IAE {iae}; ISV {m['isv_paper']:.4g}")
    if m["mode"] == "realtime":
        print(f"{name}: {realtime_summary(m['timing'], m['steps'])}")
    if m["status"] != "ok":
        print(f"{name}: {m['message']}", file=sys.stderr)
    print(Path(args.out))
    return result.exit_code


def realtime_summary(timing: dict, steps: int) -> str:
    """A real-time run's timing in a line: the scheduling both sides had, misses, lateness, staleness, locked memory."""
    def had(block: dict | None) -> str:
        if not block:
            return "in process"
        locked = f", {block['memory_locked_kb'] / 1024:.0f} MB locked" if block.get("memory_locked") else ""
        return f"{block['policy']} {block['priority']}{locked}"

    lateness = timing.get("lateness_us") or {}
    p99 = f"{lateness['p99']:.0f}" if lateness.get("p99") is not None else "-"
    misses = timing["deadline_misses"]
    return (f"real time at {had(timing.get('realtime'))} (service: {had(timing.get('service_realtime'))}); "
            f"{misses} deadline misses ({misses / max(1, steps):.2%}), lateness p99 {p99} µs, "
            f"{timing['stale_commands']} stale commands, {timing.get('loop_stalls', 0)} stalls of the loop "
            "longer than the watchdog")


def _cmd_reproduce(args: argparse.Namespace) -> int:
    out = Path(args.out)
    results = wmr_cosim.reproduce(out, overrides=apply_overrides(args.set), progress=not args.quiet,
                                  keep_series=False, **_controller_arguments(args))
    print((out / "table1.md").read_text(encoding="utf-8"))
    print((out / "claims.md").read_text(encoding="utf-8"))
    print(out)
    return max(r.exit_code for r in results.values())


def _cmd_sweep(args: argparse.Namespace) -> int:
    result = wmr_cosim.sweep(args.sweep, args.out, workers=args.workers, scheduler=args.scheduler,
                             keep_runs=args.keep_runs, progress=not args.quiet, record=args.record, live=args.live,
                             log=print)
    total = len(result.records)
    print(f"{args.sweep}: {total} runs ({result.ran} run now, {total - result.ran} already in results.jsonl); "
          f"{result.failed} not ok")
    print(Path(args.out))
    # failed runs are results of a campaign; only runs left unfinished make it exit 1
    return EXIT_OK if result.complete else EXIT_FAILED


def _cmd_design(argv: Sequence[str]) -> int:
    from controller_service.design import main as design_main

    return design_main(list(argv))


def _cmd_export_controller(args: argparse.Namespace) -> int:
    path = wmr_cosim.export_controller(args.scenario, args.out, fmi_version=args.fmi_version,
                                       overrides=apply_overrides(args.set))
    print(path)
    return EXIT_OK


def _cmd_export_ssp(args: argparse.Namespace) -> int:
    path = wmr_cosim.export_ssp(args.scenario, args.out, fmi_version=args.fmi_version,
                                overrides=apply_overrides(args.set))
    print(path)
    return EXIT_OK


def _cmd_validate(args: argparse.Namespace) -> int:
    scenario = wmr_cosim.load_scenario(args.scenario, _overrides(args))
    if args.print:
        print(scenario.to_toml())
    else:
        print(f"{scenario.source}: ok ({scenario.controller_kind}, {scenario.n_steps} steps of {scenario.step:g} s, "
              f"{scenario.mode})")
    return EXIT_OK


def _add_scenario_arguments(parser: argparse.ArgumentParser) -> None:
    """The scenario file and what may override it (``run``, ``validate``)."""
    parser.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default=None,
                        help="time algorithm (default: the scenario's simulation.mode)")
    parser.add_argument("--seed", type=non_negative_int, default=None,
                        help="noise seed (default: the scenario's simulation.seed)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a dotted scenario key, e.g. --set controller.kind=fc (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    """The ``wmr-cosim`` command line (``design`` has its own: ``controller_service.design``)."""
    parser = argparse.ArgumentParser(prog="wmr-cosim", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {wmr_cosim.__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run one scenario")
    _add_scenario_arguments(run)
    run.add_argument("--out", required=True, metavar="DIR", help="output directory")
    run.add_argument("--no-figures", action="store_true", help="skip the figures")
    add_realtime_arguments(run, default_help=f"default: the scenario's realtime.priority, {DEFAULT_PRIORITY} unless "
                                             "it says otherwise; 0: the normal scheduler")
    run.add_argument("--record", choices=("mcap",), default=None,
                     help="also write run.mcap, a rosbag2 MCAP file of standard ROS 2 messages (docs/ros2.md)")
    _add_live(run, "the run", rate=True)
    _add_link_arguments(run)
    _add_log_level(run)
    run.set_defaults(handler=_cmd_run)

    rep = sub.add_parser("reproduce", help="reproduce the paper's Table I, claims and Figs. 3-5")
    rep.add_argument("--out", default="results/reproduce", metavar="DIR",
                     help="output directory (default: results/reproduce)")
    rep.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scenario key in all six runs (e.g. simulation.duration=5)")
    rep.add_argument("--quiet", action="store_true", help="no progress display")
    _add_link_arguments(rep, ros2=False)
    _add_log_level(rep)
    rep.set_defaults(handler=_cmd_reproduce)

    val = sub.add_parser("validate", help="validate a scenario file (and overrides) without running it")
    _add_scenario_arguments(val)
    val.add_argument("--print", action="store_true", help="print the resolved scenario as TOML")
    val.set_defaults(handler=_cmd_validate)

    exp = sub.add_parser("export", help="export a scenario for other tools: its controller as an FMU, the case as "
                                        "an SSP (docs/fmi.md)")
    targets = exp.add_subparsers(dest="target", required=True, metavar="WHAT")
    ctl = targets.add_parser("controller", help="the scenario's built-in law, gains, robot model and reference as "
                                                "an FMI co-simulation FMU")
    ctl.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    ctl.add_argument("--out", required=True, metavar="FILE.fmu", help="the FMU to write")
    ctl.add_argument("--fmi-version", type=int, choices=(2, 3), default=2, help="FMI version (default: 2)")
    ctl.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a dotted scenario key first (repeatable)")
    ctl.set_defaults(handler=_cmd_export_controller)
    ssp = targets.add_parser("ssp", help="the scenario as an SSP 1.0 archive: plant, sensor and controller FMUs, "
                                         "connected, with its parameter sets")
    ssp.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    ssp.add_argument("--out", required=True, metavar="FILE.ssp", help="the archive to write")
    ssp.add_argument("--fmi-version", type=int, choices=(2, 3), default=None,
                     help="FMI version of the FMUs (default: the scenario's simulation.fmi)")
    ssp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a dotted scenario key first (repeatable)")
    ssp.set_defaults(handler=_cmd_export_ssp)

    swp = sub.add_parser("sweep", help="run a campaign: a base scenario over axes of scenario keys")
    swp.add_argument("sweep", metavar="SWEEP", help="sweep TOML file (see docs/campaigns.md)")
    swp.add_argument("--out", required=True, metavar="DIR",
                     help="output directory; run again into the same DIR to resume")
    swp.add_argument("--workers", type=positive_int, default=None, metavar="N",
                     help="local worker processes (default: the number of CPUs)")
    swp.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="a Dask distributed scheduler, tcp://HOST:PORT, instead of local processes")
    swp.add_argument("--keep-runs", action="store_true", help="keep each run's files under DIR/runs/<id>/")
    swp.add_argument("--record", choices=("mcap",), default=None,
                     help="with --keep-runs: also write each run's run.mcap (rosbag2 MCAP)")
    swp.add_argument("--quiet", action="store_true", help="no progress display")
    _add_live(swp, "the sweep's progress and each finished run's metrics", rate=False)
    _add_log_level(swp)
    swp.set_defaults(handler=_cmd_sweep)

    sub.add_parser("design", help="H-infinity design check (see `wmr-cosim design --help`)", add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not (argv and argv[0] == "design"):
        args = parser.parse_args(argv)   # --help and --version answer without the bench
    missing = missing_bench_modules()
    if missing:   # a controller host's install (the base package): say what is missing, run nothing
        print(f"wmr-cosim: the bench's dependencies are not installed (missing: {', '.join(missing)}); "
              "install them with: pip install 'wmr-cosim[bench]' (docs/deployment.md)", file=sys.stderr)
        return EXIT_BAD_INPUT
    if argv and argv[0] == "design":
        return _cmd_design(argv[1:])
    if getattr(args, "log_level", None):
        configure_logging(args.log_level)
    try:
        return args.handler(args)
    except wmr_cosim.ScenarioError as exc:   # SweepError and ControllerOptionError too
        print(f"wmr-cosim: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except wmr_cosim.LinkError as exc:   # NoControllerService: nothing ran
        print(f"wmr-cosim: {exc}", file=sys.stderr)
        if getattr(exc, "detail", ""):
            print(f"wmr-cosim: zenoh: {exc.detail}", file=sys.stderr)
        return EXIT_CONTROLLER
    except KeyboardInterrupt:
        print("wmr-cosim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
