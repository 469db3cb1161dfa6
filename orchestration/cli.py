"""``wmr-cosim``: run a scenario, reproduce the paper, run a sweep, check an H∞ design.

Exit status: 0 ok; 1 a run that failed (diverged, plant error); 2 bad input (scenario file,
command-line value), before anything runs; 3 the controller was lost, timed out or went stale.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller_service.realtime import add_realtime_arguments, service_arguments
from controller_service.ros2.wire import domain_argument
from controller_service.zenoh_config import config_file_argument, endpoint_argument

from .scenario import ScenarioError, apply_overrides, load_scenario

__all__ = ["main"]

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_CONTROLLER = 0, 1, 2, 3


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"got {text!r}, expected an integer >= 0") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"got {value}, expected an integer >= 0")
    return value


def _add_link_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("controller link")
    group.add_argument("--link", choices=("zenoh", "inproc", "ros2"), default="zenoh",
                       help="zenoh (default): over the controller service; inproc: the same law in this process; "
                            "ros2: the plant as a ROS 2 robot for any ROS 2 controller (real time, docs/ros2.md)")
    group.add_argument("--ros2-namespace", default="/", metavar="NS", help="--link ros2: the robot's namespace")
    group.add_argument("--ros2-domain", type=domain_argument, default=0, metavar="ID",
                       help="--link ros2: ROS domain id (default: 0)")
    group.add_argument("--connect", action="append", default=[], type=endpoint_argument, metavar="ENDPOINT",
                       help="a deployed controller service's Zenoh endpoint (repeatable); "
                            "without it an embedded service is started on a free loopback port")
    group.add_argument("--service-id", default="default", metavar="ID",
                       help="the deployed service's --id (default: default)")
    group.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                       help="Zenoh session mode towards a deployed service (default: peer)")
    group.add_argument("--zenoh-config", type=config_file_argument, default=None, metavar="FILE.json5",
                       help="Zenoh JSON5 configuration (TLS, auth); --connect applies on top")
    group.add_argument("--zenoh-low-latency", action="store_true",
                       help="Zenoh's low-latency transport (the embedded service gets it too; a service "
                            "reached with --connect must run with --low-latency)")
    group.add_argument("--step-timeout", type=float, default=None, metavar="S",
                       help="seconds to wait for a lockstep command (default: the scenario's link.step_timeout)")


@dataclass
class _Links:
    """How this invocation reaches its controller."""

    factory: Callable[[], Any]          # a new, unopened ControllerLink per call
    name: str                           # "inproc" or "zenoh"
    kill_controller: Callable[[], None] | None = None   # for the controller-crash fault


@contextlib.contextmanager
def _links(args: argparse.Namespace, step_timeout: float, service_args: Sequence[str] = ()) -> Iterator[_Links]:
    """Owns the embedded service (started with ``service_args``) and the Zenoh session for the command."""
    from .links import EmbeddedService, InprocLink, ZenohLink, open_zenoh_session

    if args.link == "inproc":
        yield _Links(InprocLink, "inproc")
        return
    from controller_service.zenoh_config import make_config

    if args.link == "ros2":
        from .links.ros2 import Ros2RobotLink

        # without --connect: rmw_zenoh_cpp's router on localhost (docs/ros2.md)
        config = make_config(mode=args.zenoh_mode, connect=args.connect or ["tcp/localhost:7447"],
                             config_file=args.zenoh_config)
        with contextlib.ExitStack() as stack:
            session = open_zenoh_session(config)
            stack.callback(_close_session, session)
            yield _Links(lambda: Ros2RobotLink(session, namespace=args.ros2_namespace, domain=args.ros2_domain), "ros2")
        return

    with contextlib.ExitStack() as stack:
        kill = None
        if args.connect:
            service_id = args.service_id
            config = make_config(mode=args.zenoh_mode, connect=args.connect, config_file=args.zenoh_config,
                                 low_latency=args.zenoh_low_latency)
        else:
            service = stack.enter_context(
                EmbeddedService(extra_args=[*(["--low-latency"] if args.zenoh_low_latency else []), *service_args]))
            service_id = service.service_id
            config = make_config(mode="peer", connect=[service.endpoint], low_latency=args.zenoh_low_latency)
            kill = lambda: service.process.kill()   # noqa: E731 - a real crash: SIGKILL
        session = open_zenoh_session(config)
        stack.callback(_close_session, session)
        yield _Links(lambda: ZenohLink(session, service_id, step_timeout=step_timeout), "zenoh", kill)


def _close_session(session, timeout: float = 0.5) -> None:
    """Close a Zenoh session without waiting on an unreachable peer.

    With the peer partitioned away and data queued, ``close()`` waits out Zenoh's own 10 s
    timeout and then raises; the run's results are on disk by then, so close in a daemon
    thread and move on after ``timeout`` (a healthy close takes milliseconds).
    """
    import zenoh

    def close() -> None:
        try:
            session.close()
        except zenoh.ZError:
            pass   # the peer is gone; nothing left to flush to it

    closer = threading.Thread(target=close, name="zenoh-close", daemon=True)
    closer.start()
    closer.join(timeout)


def _load(args: argparse.Namespace):
    overrides = apply_overrides(args.set)
    if getattr(args, "link", None) == "ros2":   # a ROS 2 robot runs in real time
        if args.mode == "lockstep":
            raise ScenarioError(args.scenario, "simulation.mode (--mode)", "lockstep", "'realtime' with --link ros2")
        args.mode = "realtime"
    if getattr(args, "mode", None):
        overrides["simulation.mode"] = args.mode
    if getattr(args, "seed", None) is not None:
        overrides["simulation.seed"] = args.seed
    for option, key in (("rt_priority", "realtime.priority"), ("cpu", "realtime.cpu"),
                        ("lock_memory", "realtime.lock_memory")):
        if getattr(args, option, None) is not None:
            overrides[key] = list(args.cpu) if option == "cpu" else getattr(args, option)
    return load_scenario(args.scenario, overrides)


def _cmd_run(args: argparse.Namespace) -> int:
    from .figures import run_figures
    from .master import run_scenario

    scenario = _load(args)
    step_timeout = args.step_timeout if args.step_timeout is not None else scenario.data["link"]["step_timeout"]
    out = Path(args.out)
    from .links import law_service_arguments

    # the embedded service inherits the run's real-time privileges
    service_args = [*law_service_arguments(scenario.controller_kind, scenario.base_dir),
                    *(service_arguments(scenario.realtime_settings()) if scenario.mode == "realtime" else ())]
    with _links(args, step_timeout, service_args) as links:
        result = run_scenario(scenario, out, links.factory(), link_name=links.name, on_crash=links.kill_controller)
    link_name = links.name
    if args.record == "mcap":   # every step recorded, even of a run that stopped early
        from .recorders.mcap import write_run_mcap

        write_run_mcap(out, **({"columns": result.columns, "rows": result.series} if result.series is not None else {}))
    if not args.no_figures and result.figure_rows:
        run_figures(result.figure_rows, out / "figures", title=f"{scenario.controller_kind.upper()} {scenario.name}",
                    gamma=scenario.data["metrics"]["gamma"])
    m = result.metrics
    iae = ", ".join(f"{k} {v:.4g}" for k, v in m["iae_paper"].items())
    print(f"{scenario.name}: {m['status']} after {m['steps']} steps "
          f"({m['timing']['steps_per_s'] or 0:.0f} steps/s over {link_name}); IAE {iae}; ISV {m['isv_paper']:.4g}")
    if m["status"] != "ok":
        print(f"{scenario.name}: {m['message']}", file=sys.stderr)
    print(out)
    return result.exit_code


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from .reproduce import reproduce, scenario_path

    overrides = apply_overrides(args.set)
    # validate both cases before anything starts
    for case in ("c1", "c2"):
        load_scenario(scenario_path(case), overrides)
    out = Path(args.out)
    step_timeout = args.step_timeout if args.step_timeout is not None else 0.5
    with _links(args, step_timeout) as links:
        results = reproduce(out, links.factory, link_name=links.name, overrides=overrides, progress=not args.quiet)
    print((out / "table1.md").read_text(encoding="utf-8"))
    print((out / "claims.md").read_text(encoding="utf-8"))
    print(out)
    return max(r.exit_code for r in results.values())


def _cmd_sweep(args: argparse.Namespace) -> int:
    from .sweep import SweepError, run_sweep

    if args.record and not args.keep_runs:
        print("wmr-cosim: --record: got mcap without --keep-runs, expected --keep-runs (the bag is a run's file)",
              file=sys.stderr)
        return EXIT_BAD_INPUT

    try:
        result = run_sweep(args.sweep, args.out, workers=args.workers, scheduler=args.scheduler,
                           keep_runs=args.keep_runs, progress=not args.quiet, record=args.record)
    except SweepError as exc:
        print(f"wmr-cosim: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    total = len(result.records)
    print(f"{args.sweep}: {total} runs ({result.ran} run now, {total - result.ran} already in results.jsonl); "
          f"{result.failed} not ok")
    print(Path(args.out))
    # failed runs are results of a campaign; only runs left unfinished make it exit 1
    return EXIT_OK if result.complete else EXIT_FAILED


def _cmd_design(argv: Sequence[str]) -> int:
    from controller_service.design import main as design_main

    return design_main(list(argv))


def _cmd_validate(args: argparse.Namespace) -> int:
    scenario = _load(args)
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
    parser.add_argument("--seed", type=_seed, default=None,
                        help="noise seed (default: the scenario's simulation.seed)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a dotted scenario key, e.g. --set controller.kind=fc (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wmr-cosim", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run one scenario")
    _add_scenario_arguments(run)
    run.add_argument("--out", required=True, metavar="DIR", help="output directory")
    run.add_argument("--no-figures", action="store_true", help="skip the figures")
    add_realtime_arguments(run)
    run.add_argument("--record", choices=("mcap",), default=None,
                     help="also write run.mcap, a rosbag2 MCAP file of standard ROS 2 messages (docs/ros2.md)")
    _add_link_arguments(run)
    run.set_defaults(handler=_cmd_run)

    rep = sub.add_parser("reproduce", help="reproduce the paper's Table I, claims and Figs. 3-5")
    rep.add_argument("--out", default="results/reproduce", metavar="DIR",
                     help="output directory (default: results/reproduce)")
    rep.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scenario key in all six runs (e.g. simulation.duration=5)")
    rep.add_argument("--quiet", action="store_true", help="no progress display")
    _add_link_arguments(rep)
    rep.set_defaults(handler=_cmd_reproduce)

    val = sub.add_parser("validate", help="validate a scenario file (and overrides) without running it")
    _add_scenario_arguments(val)
    val.add_argument("--print", action="store_true", help="print the resolved scenario as TOML")
    val.set_defaults(handler=_cmd_validate)

    swp = sub.add_parser("sweep", help="run a campaign: a base scenario over axes of scenario keys")
    swp.add_argument("sweep", metavar="SWEEP", help="sweep TOML file (see docs/campaigns.md)")
    swp.add_argument("--out", required=True, metavar="DIR",
                     help="output directory; run again into the same DIR to resume")
    swp.add_argument("--workers", type=int, default=None, metavar="N",
                     help="local worker processes (default: the number of CPUs)")
    swp.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="a Dask distributed scheduler, tcp://HOST:PORT, instead of local processes")
    swp.add_argument("--keep-runs", action="store_true", help="keep each run's files under DIR/runs/<id>/")
    swp.add_argument("--record", choices=("mcap",), default=None,
                     help="with --keep-runs: also write each run's run.mcap (rosbag2 MCAP)")
    swp.add_argument("--quiet", action="store_true", help="no progress display")
    swp.set_defaults(handler=_cmd_sweep)

    sub.add_parser("design", help="H-infinity design check (see `wmr-cosim design --help`)", add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "design":
        return _cmd_design(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except ScenarioError as exc:
        print(f"wmr-cosim: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("wmr-cosim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
