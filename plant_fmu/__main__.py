"""Command line: ``python -m plant_fmu build --out DIR [--fmi 2|3] [--model wmr|dynamic_car]``.

Prints the path of the built FMU as the last line of stdout.
"""

from __future__ import annotations

import argparse
import sys

from plant_fmu.build import MODELS, PlantBuildError, build_fmu


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the process exit code."""
    parser = argparse.ArgumentParser(prog="python -m plant_fmu", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    build = commands.add_parser("build", help="compile and package a plant FMU (WMR.fmu by default)")
    build.add_argument("--out", required=True, help="output directory")
    build.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    build.add_argument("--model", choices=tuple(MODELS), default="wmr", help="built-in model (default wmr)")
    arguments = parser.parse_args(argv)

    try:
        path = build_fmu(arguments.out, arguments.fmi, model=arguments.model)
    except PlantBuildError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(path.resolve())
    return 0


if __name__ == "__main__":
    sys.exit(main())
