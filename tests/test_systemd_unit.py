"""deploy/wmr-controller.service and the pool's template unit: systemd accepts them, and their command lines are
ones wmr-controller takes.

``systemd-analyze verify`` loads the unit offline (no running systemd needed) and reports every
unknown key, bad value and missing executable; it exits 0 even for some of those, so any output
at all fails. The unit's ExecStart names the install location of docs/deployment.md, so the test
points it at this environment's ``wmr-controller``. .ci/run installs systemd's tools.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from _deployment import DEPLOY, installed_config
from controller_service.cli import build_parser

UNIT = DEPLOY / "wmr-controller.service"
POOL_UNIT = DEPLOY / "wmr-controller@.service"   # one instance of the pool per instance name (docs/deployment.md §8)
INSTALLED = "/opt/wmr-cosim/.venv/bin/wmr-controller"


class UnitError(ValueError):
    """systemd-analyze verify complained about a unit."""


def verify_unit(path: Path) -> None:
    """Run ``systemd-analyze verify``; raise :class:`UnitError` with its output if it says anything."""
    result = subprocess.run(["systemd-analyze", "verify", str(path)], capture_output=True, text=True, timeout=60)
    output = (result.stdout + result.stderr).strip()
    if result.returncode != 0 or output:
        raise UnitError(f"{path.name}: exit {result.returncode}: {output}")


def _installed_unit(tmp_path: Path, replace: dict[str, str] | None = None) -> Path:
    text = UNIT.read_text(encoding="utf-8")
    assert INSTALLED in text
    executable = Path(sys.executable).with_name("wmr-controller")
    assert executable.exists(), f"{executable}: the project is not installed in this environment"
    text = text.replace(INSTALLED, str(executable))
    for old, new in (replace or {}).items():
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "wmr-controller.service"
    path.write_text(text, encoding="utf-8")
    return path


needs_systemd = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                   reason="systemd-analyze is not installed (.ci/run installs it: apt-get install systemd)")


@needs_systemd
def test_systemd_verifies_the_shipped_unit(tmp_path):
    verify_unit(_installed_unit(tmp_path))


BROKEN = {
    "misspelt key": ({"Restart=on-failure": "Restrat=on-failure"}, "Unknown key 'Restrat'"),
    "bad signal": ({"KillSignal=SIGTERM": "KillSignal=SIGTREM"}, "Failed to parse signal name"),
}


@needs_systemd
@pytest.mark.parametrize("replace, match", BROKEN.values(), ids=BROKEN.keys())
def test_verify_unit_reports_what_systemd_rejects(tmp_path, replace, match):
    with pytest.raises(UnitError, match=match):
        verify_unit(_installed_unit(tmp_path, replace))


@needs_systemd
def test_verify_unit_reports_a_missing_executable(tmp_path):
    unit = tmp_path / "wmr-controller.service"
    unit.write_text(UNIT.read_text(encoding="utf-8"), encoding="utf-8")   # /opt/wmr-cosim is not installed here
    with pytest.raises(UnitError, match="is not executable"):
        verify_unit(unit)


def test_the_units_command_line_is_one_wmr_controller_accepts(tmp_path):
    exec_start = next(line for line in UNIT.read_text(encoding="utf-8").splitlines() if line.startswith("ExecStart="))
    argv = shlex.split(exec_start.removeprefix("ExecStart="))
    assert argv[0] == INSTALLED
    config = installed_config("controller.json5", tmp_path / "controller.json5", etc=tmp_path)
    args = build_parser().parse_args([str(config) if a == "/etc/wmr/controller.json5" else a for a in argv[1:]])
    assert (args.service_id, args.zenoh_config) == ("lab", str(config))


@needs_systemd
def test_systemd_verifies_the_pools_template_unit(tmp_path):
    text = POOL_UNIT.read_text(encoding="utf-8").replace(INSTALLED, str(Path(sys.executable).with_name("wmr-controller")))
    path = tmp_path / "wmr-controller@a.service"   # an instance of the template, as systemctl names it
    path.write_text(text, encoding="utf-8")
    verify_unit(path)


def test_the_pool_units_command_line_is_one_wmr_controller_accepts(tmp_path):
    exec_start = next(line for line in POOL_UNIT.read_text(encoding="utf-8").splitlines()
                      if line.startswith("ExecStart="))
    argv = [a.replace("%i", "a") for a in shlex.split(exec_start.removeprefix("ExecStart="))]
    assert argv[0] == INSTALLED
    config = installed_config("controller.json5", tmp_path / "controller-a.json5", etc=tmp_path)
    args = build_parser().parse_args([str(config) if a == "/etc/wmr/controller-a.json5" else a for a in argv[1:]])
    assert (args.service_id, args.instance_id, args.zenoh_config) == ("lab", "a", str(config))
    assert str(args.pool_key) == "/etc/wmr/pool.key"
