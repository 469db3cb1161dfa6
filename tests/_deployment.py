"""A secure deployment as docs/deployment.md describes it, for the tests: the walk-through's
``sh`` blocks run on three directories standing for the CA machine, the controller and a plant
machine (certificates made by ``deploy/make-certs.sh``), the shipped ``deploy/*.json5`` with the
test's paths, a service subprocess on a ``tls/127.0.0.1`` endpoint with the systemd unit's
environment.

The shipped files name ``/etc/wmr/`` for certificates and credentials, the host
``controller.lab.example:7447`` and the password ``CHANGE-ME``; :func:`installed_config` copies one
with those replaced, which is all an operator edits.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
DOC = ROOT / "docs" / "deployment.md"
MAKE_CERTS = DEPLOY / "make-certs.sh"
UNIT = DEPLOY / "wmr-controller.service"
SERVICE_ID = "lab"
CONTROLLER_NAME = "controller.lab.example"


def stop_process(process: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGTERM a service subprocess, wait up to ``timeout`` s, SIGKILL if needed; its exit code."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


def make_certs(kind: str, directory: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``deploy/make-certs.sh KIND DIR ARGS`` (the commands of docs/deployment.md §2)."""
    return subprocess.run(["bash", str(MAKE_CERTS), kind, str(directory), *args], check=check,
                          capture_output=True, text=True, timeout=60)


@dataclass(frozen=True)
class Pki:
    """The lab as docs/deployment.md §2-3 make it, one directory per machine.

    ``ca``: the CA machine's ``~/wmr-ca`` (ca.pem, ca.key, the requests carried in, the signed
    certificates); ``etc``: the controller's /etc/wmr (ca.pem, its key and certificate,
    controller.json5, credentials.txt, and ``byname.pem``/``.key``: a certificate for
    DNS:controller.lab.example alone, as §2's command makes it without the test's IP);
    ``plant``: the plant machine's /etc/wmr (ca.pem, lab1-plant's key and certificate, and
    lab2-plant's: signed by the lab's CA, in credentials.txt, outside the access rules);
    ``other``: another CA with a lab1-plant certificate.
    """

    ca: Path
    etc: Path
    plant: Path
    other: Path

    def password(self, user: str) -> str:
        """``user``'s password in credentials.txt."""
        for line in (self.etc / "credentials.txt").read_text(encoding="utf-8").splitlines():
            name, _, password = line.partition(":")
            if name == user:
                return password
        raise KeyError(user)


#: Where each machine of the walk-through keeps its files, as docs/deployment.md names it.
HOMES = {"CA machine": "~/wmr-ca", "controller": "/etc/wmr", "plant machine": "/etc/wmr"}
_ON = re.compile(r"^# on the (CA machine|controller|plant machine)\b")
_CARRY = re.compile(r"^# carry (.+) to the (CA machine|controller|plant machine)'s (\S+)$")


def doc_section(section: str) -> str:
    """The text of docs/deployment.md section ``section`` ("2."), up to the next section."""
    text = DOC.read_text(encoding="utf-8")
    assert f"\n## {section} " in text, f"docs/deployment.md: no section {section}"
    return text.split(f"\n## {section} ", 1)[1].split("\n## ", 1)[0]


def doc_blocks(section: str, first_line: re.Pattern = _ON) -> list[list[str]]:
    """The ``sh`` blocks of docs/deployment.md section ``section`` whose first line matches
    ``first_line`` (default: ``# on the MACHINE``, the walk-through's steps), as lists of lines."""
    blocks = []
    for block in doc_section(section).split("```sh\n")[1:]:
        lines = [line.strip() for line in block.split("```", 1)[0].splitlines() if line.strip()]
        if lines and first_line.match(lines[0]):
            blocks.append(lines)
    assert blocks, f"docs/deployment.md §{section}: no sh block starting {first_line.pattern!r}"
    return blocks


def run_walkthrough(section: str, homes: dict[str, Path], *, machines: tuple[str, ...] = tuple(HOMES),
                    skip: tuple[str, ...] = ("chgrp ", "chown ")) -> None:
    """Run the walk-through's blocks of docs/deployment.md ``section`` for ``machines``.

    Each block runs in bash (``-euo pipefail``) in its machine's directory, with that directory
    for the machine's ``/etc/wmr`` or ``~/wmr-ca`` and this checkout for ``/opt/wmr-cosim``; a
    ``# carry FILES to the MACHINE's DIR`` line copies the files (relative to the block's
    directory) there. Lines starting with ``skip`` (a group or user the test does not have) are
    left out; the controller's certificate also names IP:127.0.0.1, where the test's service
    listens.
    """

    def here(text: str, machine: str) -> str:
        return (text.replace(HOMES[machine], str(homes[machine])).replace("~/wmr-ca", str(homes["CA machine"]))
                .replace("/opt/wmr-cosim", str(ROOT))
                .replace(f"DNS:{CONTROLLER_NAME}", f"DNS:{CONTROLLER_NAME} IP:127.0.0.1"))

    def run(commands: list[str], machine: str) -> None:
        if commands:
            subprocess.run(["bash", "-euo", "pipefail", "-c", "\n".join(commands)], cwd=homes[machine], check=True,
                           capture_output=True, text=True, timeout=120)

    for lines in doc_blocks(section):
        machine = _ON.match(lines[0]).group(1)
        if machine not in machines:
            continue
        commands: list[str] = []
        for line in lines:
            carry = _CARRY.match(line)
            if carry is None:
                if not line.startswith(skip):
                    commands.append(here(line, machine))
                continue
            run(commands, machine)
            commands = []
            files, to, where = carry.groups()
            assert where == HOMES[to], f"docs/deployment.md: {line!r}: the {to}'s files are in {HOMES[to]}"
            for name in files.split():
                source = Path(here(name, machine))
                shutil.copy(source if source.is_absolute() else homes[machine] / source, homes[to])
        run(commands, machine)


def make_pki(root: Path) -> Pki:
    """Run docs/deployment.md §2 and §3 (the controller's block) with a directory per machine.

    Then, beside the walk-through: lab2-plant's request made on the plant machine and signed by
    the CA machine, its line in credentials.txt; another CA with a lab1-plant certificate; and a
    controller certificate for DNS:controller.lab.example alone (``byname``).
    """
    ca, etc, plant, other = root / "ca-machine", root / "controller-etc", root / "plant-etc", root / "other-ca"
    for directory in (ca, etc, plant):
        directory.mkdir()
    homes = {"CA machine": ca, "controller": etc, "plant machine": plant}
    run_walkthrough("2.", homes)
    run_walkthrough("3.", homes, machines=("controller",))
    for name, machine, sans in (("lab2-plant", plant, ()), ("byname", etc, (f"DNS:{CONTROLLER_NAME}",))):
        make_certs("csr", machine, name)
        shutil.copy(machine / f"{name}.csr", ca)
        make_certs("sign", ca, str(ca / f"{name}.csr"), *sans)
        shutil.copy(ca / f"{name}.pem", machine)
    with open(etc / "credentials.txt", "a", encoding="utf-8") as credentials:
        credentials.write("lab2-plant:lab2-secret\n")
    make_certs("ca", other)
    make_certs("client", other, "lab1-plant")
    return Pki(ca, etc, plant, other)


def unit_environment() -> dict[str, str]:
    """The ``Environment=`` settings of deploy/wmr-controller.service (RUST_LOG, PYTHONUNBUFFERED)."""
    settings = dict(line.removeprefix("Environment=").split("=", 1)
                    for line in UNIT.read_text(encoding="utf-8").splitlines() if line.startswith("Environment="))
    assert "RUST_LOG" in settings, f"{UNIT}: no Environment=RUST_LOG=..."
    return settings


def doc_table(section: str, header: str) -> dict[str, str]:
    """The table of docs/deployment.md ``section`` whose first column is ``header``: each row's
    first cell and its last cell's code span."""
    rows: dict[str, str] = {}
    lines = iter(doc_section(section).splitlines())
    for line in lines:
        if line.startswith(f"| {header} |"):
            break
    else:
        raise AssertionError(f"docs/deployment.md §{section}: no table with the column {header!r}")
    next(lines)   # |---|---|
    for line in lines:
        if not line.startswith("|"):
            break
        cells = [cell.strip() for cell in line.strip().strip("|").split(" | ")]
        code = re.fullmatch(r"``\s?(.+?)\s?``|`([^`]+)`", cells[-1])
        assert code, f"docs/deployment.md §{section}: {line!r}: the last cell is not one code span"
        rows[cells[0]] = code.group(1) or code.group(2)
    return rows


def log_pattern(line: str) -> re.Pattern:
    """A log line as docs/deployment.md writes it, as a pattern: ``…`` for anything, ``<zid>`` a Zenoh id."""
    parts = [re.escape(part).replace(re.escape("<zid>"), "[0-9a-f]+") for part in line.split("…")]
    return re.compile(".*?".join(parts))


def unprivileged(command: list[str]) -> list[str]:
    """``command``, run without the power to read what file permissions keep from it.

    The tests run as root, who reads any file. Running the tool as ``nobody`` is not possible
    where the interpreter lives under a home directory others cannot enter (a pyenv Python in
    /root), so root runs it with the two capabilities that bypass permission checks dropped from
    its bounding set (``CAP_DAC_OVERRIDE``, ``CAP_DAC_READ_SEARCH``): the kernel then refuses to
    open a mode-000 file, or to enter a mode-000 directory, with ``EACCES``, exactly as for an
    ordinary user. A non-root caller is such a user already.
    """
    if os.geteuid() != 0:
        return command
    return ["setpriv", "--bounding-set=-dac_override,-dac_read_search", *command]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def installed_config(shipped: str, dest: Path, *, etc: Path, endpoint: str | None = None,
                     password: str | None = None, replace: dict[str, str] | None = None) -> Path:
    """Copy ``deploy/<shipped>`` to ``dest`` with the test's /etc/wmr, endpoint and password.

    Parameters
    ----------
    shipped : str
        File name under ``deploy/``.
    etc : Path
        The directory standing for ``/etc/wmr``.
    endpoint : str, optional
        Replaces ``tls/controller.lab.example:7447``.
    password : str, optional
        Replaces ``CHANGE-ME``.
    replace : dict, optional
        Further exact text replacements, applied last (a certificate file name, a user name).
    """
    text = (DEPLOY / shipped).read_text(encoding="utf-8")
    substitutions = {"/etc/wmr/": f"{etc}/"}
    if endpoint is not None:
        substitutions[f"tls/{CONTROLLER_NAME}:7447"] = endpoint
    if password is not None:
        substitutions['"CHANGE-ME"'] = f'"{password}"'
    substitutions.update(replace or {})
    for old, new in substitutions.items():
        assert old in text, f"deploy/{shipped} no longer contains {old!r}"
        text = text.replace(old, new)
    dest.write_text(text, encoding="utf-8")
    dest.chmod(0o600)
    return dest


def plant_config(pki: Pki, dest: Path, endpoint: str, *, plant: str = "lab1-plant", user: str | None = None,
                 password: str | None = None, cert_dir: Path | None = None, certificate: bool = True) -> Path:
    """deploy/plant.json5 as the plant machine installs it (§3), for ``plant``.

    Its certificate and key from ``cert_dir`` (default the plant machine's /etc/wmr), its user
    ``user`` (default ``plant``) with that user's password in credentials.txt unless
    ``password`` is given; ``certificate`` False leaves the client certificate out.
    """
    cert_dir = cert_dir or pki.plant
    user = user or plant
    replace = {f'"{pki.plant}/lab1-plant.pem"': f'"{cert_dir}/{plant}.pem"',
               f'"{pki.plant}/lab1-plant.key"': f'"{cert_dir}/{plant}.key"',
               'user: "lab1-plant"': f'user: "{user}"'}
    if not certificate:   # the same file without the client certificate: TLS, no identity
        replace[f'connect_certificate: "{cert_dir}/{plant}.pem",'] = ""
        replace[f'connect_private_key: "{cert_dir}/{plant}.key",'] = ""
        replace["enable_mtls: true,"] = ""
    path = installed_config("plant.json5", dest, etc=pki.plant, endpoint=endpoint,
                            password=pki.password(user) if password is None else password)
    text = path.read_text(encoding="utf-8")
    for old, new in replace.items():
        assert old in text, f"{dest}: no {old!r}"
        text = text.replace(old, new)
    path.write_text(text, encoding="utf-8")
    return path


class DeployedService:
    """``wmr-controller --service-id lab --zenoh-config FILE --listen tls/127.0.0.1:PORT`` as a subprocess.

    Ready when it logs ``wmr-controller ready``; stopped with SIGTERM, as systemd stops it.
    """

    def __init__(self, config: Path, *, service_id: str = SERVICE_ID, ready_timeout: float = 30.0,
                 env: dict[str, str] | None = None) -> None:
        self.config = config
        self.service_id = service_id
        self.env = {"PYTHONUNBUFFERED": "1", **(env or {})}
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        self.ready_timeout = ready_timeout
        self.lines: list[str] = []
        self._ready = threading.Event()
        self.process: subprocess.Popen | None = None

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))
            if "wmr-controller ready" in line:
                self._ready.set()

    def start(self) -> "DeployedService":
        command = [sys.executable, "-m", "controller_service", "--service-id", self.service_id,
                   "--zenoh-config", str(self.config), "--listen", self.endpoint]
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                        env={**os.environ, **self.env})
        threading.Thread(target=self._read, daemon=True).start()
        deadline = time.monotonic() + self.ready_timeout
        while not self._ready.wait(0.05):
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise AssertionError("the deployed service did not get ready:\n" + "\n".join(self.lines))
        return self

    def stop(self) -> int:
        return stop_process(self.process)

    def log(self) -> str:
        return "\n".join(self.lines)

    def logged(self, pattern: re.Pattern, since: int = 0) -> list[str]:
        """The log lines from ``since`` on that ``pattern`` finds."""
        return [line for line in self.lines[since:] if pattern.search(line)]


@contextlib.contextmanager
def deployed_service(config: Path, **kwargs) -> Iterator[DeployedService]:
    service = DeployedService(config, **kwargs).start()
    try:
        yield service
    finally:
        service.stop()
