"""A secure deployment as docs/deployment.md describes it, for the tests: certificates made by
``deploy/make-certs.sh``, the shipped ``deploy/*.json5`` with the test's paths, a service
subprocess on a ``tls/127.0.0.1`` endpoint.

The shipped files name ``/etc/wmr/`` for certificates and credentials, the host
``controller.lab.example:7447`` and the password ``CHANGE-ME``; :func:`installed_config` copies one
with those replaced, which is all an operator edits.
"""

from __future__ import annotations

import contextlib
import os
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
MAKE_CERTS = DEPLOY / "make-certs.sh"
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


def make_certs(kind: str, directory: Path, *args: str) -> None:
    """Run ``deploy/make-certs.sh KIND DIR ARGS`` (the commands of docs/deployment.md §2)."""
    subprocess.run(["bash", str(MAKE_CERTS), kind, str(directory), *args], check=True, capture_output=True,
                   text=True, timeout=60)


@dataclass(frozen=True)
class Pki:
    """``etc``: the lab's /etc/wmr as docs/deployment.md §2-3 make it (its CA, the controller's
    and lab1-plant's certificates, credentials.txt), plus lab2-plant (signed by the lab's CA,
    in credentials.txt, outside the access rules); ``other``: another CA with a lab1-plant
    certificate."""

    etc: Path
    other: Path

    def password(self, user: str) -> str:
        """``user``'s password in credentials.txt."""
        for line in (self.etc / "credentials.txt").read_text(encoding="utf-8").splitlines():
            name, _, password = line.partition(":")
            if name == user:
                return password
        raise KeyError(user)


def doc_commands(section: str) -> list[str]:
    """The shell lines of the ``sh`` blocks of docs/deployment.md section ``section`` ("2.")."""
    text = (ROOT / "docs" / "deployment.md").read_text(encoding="utf-8")
    body = text.split(f"\n## {section} ", 1)[1].split("\n## ", 1)[0]
    lines: list[str] = []
    for block in body.split("```sh\n")[1:]:
        lines += [line for line in block.split("```", 1)[0].splitlines() if line.strip()]
    assert lines, f"docs/deployment.md §{section}: no sh block"
    return lines


def make_pki(root: Path) -> Pki:
    """Run docs/deployment.md §2 and §3 (controller side) with ``root/etc-wmr`` for /etc/wmr.

    Only ``chgrp wmr`` is left out (the test has no wmr group), and the controller's certificate
    also names IP:127.0.0.1, where the test's service listens; the rest runs as written.
    """
    etc, other = root / "etc-wmr", root / "other-ca"
    etc.mkdir()
    commands = [line.replace("/etc/wmr", str(etc)).replace("/opt/wmr-cosim", str(ROOT))
                .replace(f"DNS:{CONTROLLER_NAME}", f"DNS:{CONTROLLER_NAME} IP:127.0.0.1")
                for line in doc_commands("2.") + doc_commands("3.")[:3]]
    commands = [line for line in commands if not line.startswith("chgrp ")]
    subprocess.run(["bash", "-euo", "pipefail", "-c", "\n".join(commands)], cwd=etc, check=True,
                   capture_output=True, text=True, timeout=120)
    make_certs("client", etc, "lab2-plant")
    with open(etc / "credentials.txt", "a", encoding="utf-8") as credentials:
        credentials.write("lab2-plant:lab2-secret\n")
    make_certs("ca", other)
    make_certs("client", other, "lab1-plant")
    return Pki(etc, other)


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


def plant_config(pki: Pki, dest: Path, endpoint: str, *, plant: str = "lab1-plant", password: str | None = None,
                 cert_dir: Path | None = None, certificate: bool = True) -> Path:
    """deploy/plant.json5 for ``plant`` (its certificate from ``cert_dir``, default the lab's)."""
    cert_dir = cert_dir or pki.etc
    replace = {f'"{pki.etc}/lab1-plant.pem"': f'"{cert_dir}/{plant}.pem"',
               f'"{pki.etc}/lab1-plant.key"': f'"{cert_dir}/{plant}.key"',
               'user: "lab1-plant"': f'user: "{plant}"'}
    if not certificate:   # the same file without the client certificate: TLS, no identity
        replace[f'connect_certificate: "{cert_dir}/{plant}.pem",'] = ""
        replace[f'connect_private_key: "{cert_dir}/{plant}.key",'] = ""
        replace["enable_mtls: true,"] = ""
    path = installed_config("plant.json5", dest, etc=pki.etc, endpoint=endpoint,
                            password=pki.password(plant) if password is None else password)
    text = path.read_text(encoding="utf-8")
    for old, new in replace.items():
        assert old in text, f"{dest}: no {old!r}"
        text = text.replace(old, new)
    path.write_text(text, encoding="utf-8")
    return path


class DeployedService:
    """``wmr-controller --id lab --config FILE --listen tls/127.0.0.1:PORT`` as a subprocess.

    Ready when it logs ``wmr-controller ready``; stopped with SIGTERM, as systemd stops it.
    """

    def __init__(self, config: Path, *, service_id: str = SERVICE_ID, ready_timeout: float = 30.0) -> None:
        self.config = config
        self.service_id = service_id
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
                                        env={**os.environ, "PYTHONUNBUFFERED": "1"})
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


@contextlib.contextmanager
def deployed_service(config: Path, **kwargs) -> Iterator[DeployedService]:
    service = DeployedService(config, **kwargs).start()
    try:
        yield service
    finally:
        service.stop()
