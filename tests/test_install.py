"""make install-controller / install-plant refuse a Python that other users cannot run
(docs/deployment.md §1): the service's user and a plant machine's run user must run it."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _make(target: str, python: Path | str, venv: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["make", "--no-print-directory", "-C", str(ROOT), target, f"PYTHON={python}",
                           f"VENV={venv}"], capture_output=True, text=True, timeout=120)


def test_install_controller_refuses_a_python_other_users_cannot_run(tmp_path):
    private = tmp_path / "private"
    private.mkdir(mode=0o700)
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(private / "python")], check=True, timeout=120)
    python = private / "python" / "bin" / "python3"
    result = _make("install-controller", python, tmp_path / "venv")
    assert result.returncode != 0
    assert re.search(rf"make: {re.escape(str(python))}: \S+ \(drwx------\) cannot be entered by other users, so the "
                     r"service's user \(or a plant machine's run user\) could not use this Python", result.stderr), \
        result.stderr
    assert not (tmp_path / "venv").exists()   # refused before anything was made


def test_the_python_the_walkthrough_names_passes_the_check(tmp_path):
    python = Path("/usr/bin/python3")
    assert python.exists(), "docs/deployment.md §1 installs with PYTHON=/usr/bin/python3: this machine has none"
    result = _make("check-python", python, tmp_path / "venv")
    assert result.returncode == 0, result.stderr
