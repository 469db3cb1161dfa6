"""The secure deployment of docs/deployment.md, followed step by step with the shipped files.

The module makes the lab's certificates with ``deploy/make-certs.sh``, installs
``deploy/controller.json5`` (mutual TLS, user/password, access control) with the test's paths and
runs ``wmr-controller`` on a ``tls/127.0.0.1`` endpoint. Plant machines use ``deploy/plant.json5``:
the lab's client runs a co-simulation; each refused client differs from it in one thing only
(its certificate's CA, no certificate, its password, its name outside the access rules), so each
refusal is that layer's doing.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
import time

import pytest
import zenoh

from _deployment import (ROOT, SERVICE_ID, deployed_service, installed_config, make_pki,
                         plant_config, unprivileged)
from _zenoh_helpers import reference, wait_until
from controller_service.protocol import SessionCipher, encode_measurement, session_tag
from controller_service.robot import RobotGeometry
from controller_service.zenoh_config import make_config
from orchestration.links import ControllerTimeout, ZenohLink, open_zenoh_session

#: The refusal of a run no service answers (issue #15 point 2).
REFUSED = (rf"no controller service (?:'{SERVICE_ID}' )?answered on wmr/ctl/{SERVICE_ID}/control "
           r"within \d+(\.\d+)? s")
#: What ``wmr-cosim run`` says then: the service, the endpoints tried and the likely causes.
REFUSED_RUN = (rf"no controller service '{SERVICE_ID}' answered on wmr/ctl/{SERVICE_ID}/control within 2 s "
               r"\(endpoints tried: {endpoint}; likely causes: the service is not running, a wrong endpoint, "
               r"or its TLS certificate or credentials were refused\)")
SCENARIO = str(ROOT / "scenarios" / "paper_c1.toml")
REMOTE = zenoh.Locality.REMOTE   # a subscriber that does not see its own session's puts
START = (-2.0, -1.0, math.atan(math.pi), 0.0)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def secure_service(pki, tmp_path_factory):
    """deploy/controller.json5, installed as docs/deployment.md §3 says, serving id ``lab``."""
    config = installed_config("controller.json5", tmp_path_factory.mktemp("svc") / "controller.json5", etc=pki.etc)
    with deployed_service(config) as service:
        yield service


def _run(config, out, *extra: str) -> subprocess.CompletedProcess:
    """``wmr-cosim run`` of a short scenario against the deployed service, as a plant machine runs it."""
    command = [sys.executable, "-m", "wmr_cosim", "run", SCENARIO, "--out", str(out), "--no-figures",
               "--set", "simulation.duration=0.2", "--zenoh-config", str(config), "--service-id", SERVICE_ID,
               *extra]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=ROOT)


CLIENTS = {
    # name: (plant_config keyword arguments, expected to run)
    "lab certificate and password": (dict(), True),
    "certificate signed by another CA": (dict(cert_dir="other"), False),
    "no client certificate": (dict(certificate=False), False),
    "wrong password": (dict(password="not-the-password"), False),
    "lab2-plant, outside the access rules": (dict(plant="lab2-plant"), False),
}


@pytest.mark.parametrize("kwargs, runs", CLIENTS.values(), ids=CLIENTS.keys())
def test_only_the_labs_plant_machine_runs_a_cosimulation(pki, secure_service, tmp_path, kwargs, runs):
    if kwargs.get("cert_dir") == "other":
        kwargs = {**kwargs, "cert_dir": pki.other}
    config = plant_config(pki, tmp_path / "plant.json5", secure_service.endpoint, **kwargs)
    result = _run(config, tmp_path / "out", "--control-timeout", "2")
    if runs:
        assert result.returncode == 0, result.stdout + result.stderr + secure_service.log()
        metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
        assert metrics["status"] == "ok" and metrics["steps"] == 200
        # The deployed service answered, not an embedded one (issue #15 point 2).
        assert f"controller: deployed service '{SERVICE_ID}' answered on {secure_service.endpoint}" in result.stdout
        assert metrics["service"]["id"] == SERVICE_ID and metrics["service"]["embedded"] is False
    else:
        assert result.returncode == 3, result.stdout + result.stderr
        assert re.search(REFUSED_RUN.format(endpoint=re.escape(secure_service.endpoint)), result.stderr), result.stderr
        assert not (tmp_path / "out" / "timeseries.csv").exists() or metrics_status(tmp_path) != "ok"


def metrics_status(tmp_path) -> str | None:
    path = tmp_path / "out" / "metrics.json"
    return json.loads(path.read_text())["status"] if path.exists() else None


# -- access control: what a client outside wmr/ctl/lab/** can and cannot do ------------------------

def _session(config):
    return open_zenoh_session(make_config(mode=None, config_file=config))


def _health(session) -> dict:
    return ZenohLink(session, SERVICE_ID).request({"op": "health"}, timeout=5.0)


@pytest.fixture(scope="module")
def lab_and_outsider(pki, secure_service, tmp_path_factory):
    """A lab plant machine with an open lockstep session that took 5 steps, and lab2-plant: a
    client the CA signed and the credentials know, but whom the access rules leave out."""
    tmp = tmp_path_factory.mktemp("acl")
    lab_cfg = plant_config(pki, tmp / "lab.json5", secure_service.endpoint)
    outsider_cfg = plant_config(pki, tmp / "outsider.json5", secure_service.endpoint, plant="lab2-plant")
    with _session(lab_cfg) as lab, _session(outsider_cfg) as outsider:
        link = ZenohLink(lab, SERVICE_ID, step_timeout=5.0)
        link.open(kind="hc", gains=None, geometry=RobotGeometry(), h=1e-3)
        for k in range(5):
            link.step(k, START, reference(k * 1e-3))
        yield lab, outsider, link
        link.close()


def _steps(session, sid: str) -> int:
    return _health(session)["sessions"][session_tag(sid)]["steps"]


def test_a_client_outside_the_rules_cannot_open_a_session(lab_and_outsider):
    _, outsider, _ = lab_and_outsider
    with pytest.raises(ControllerTimeout, match=REFUSED):
        ZenohLink(outsider, SERVICE_ID, open_timeout=2.0).open(kind="hc", gains=None, geometry=RobotGeometry(),
                                                              h=1e-3)
    with pytest.raises(ControllerTimeout, match=REFUSED):
        _health(outsider)


@pytest.mark.parametrize("key", ["exact", "wildcard"])
def test_a_client_outside_the_rules_cannot_publish_into_a_lab_session(lab_and_outsider, key):
    lab, outsider, link = lab_and_outsider
    # The worst case: the outsider even holds the session id (and seals with its key).
    target = link.keys.meas if key == "exact" else f"wmr/ctl/{SERVICE_ID}/slot/*/meas"
    seal = SessionCipher(link.sid, link.keys).sealer("meas")
    before = _steps(lab, link.sid)
    replies = []
    sub = outsider.declare_subscriber(f"wmr/ctl/{SERVICE_ID}/**", replies.append, allowed_origin=REMOTE)
    for seq in range(1, 21):
        outsider.put(target, seal(encode_measurement(link._seq + seq, 5 + seq, START, reference(0.0))))
    # The lab's own client, publishing the same way, is served: the check above can fail. Its
    # record continues the session (protocol §6.1): k one more than the last, seq after the last.
    lab.put(link.keys.meas, seal(encode_measurement(before + 1, before, START, reference(0.0))))
    assert wait_until(lambda: _steps(lab, link.sid) == before + 1, timeout=5.0)
    time.sleep(0.3)
    assert _steps(lab, link.sid) == before + 1
    assert replies == []   # no command, no error document, nothing of the lab's keys reached it
    sub.undeclare()


# -- health checks (docs/deployment.md §5) --------------------------------------------------------

def _health_command(config) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "controller_service.health", "--service-id", SERVICE_ID,
                           "--zenoh-config", str(config), "--control-timeout", "3"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)


def test_wmr_health_answers_the_labs_plant_machine(pki, secure_service, tmp_path):
    result = _health_command(plant_config(pki, tmp_path / "plant.json5", secure_service.endpoint))
    assert result.returncode == 0, result.stderr
    document = json.loads(result.stdout)
    assert document["ok"] is True and document["service"] == SERVICE_ID
    assert document["uptime_s"] > 0 and isinstance(document["open_sessions"], int)


def test_wmr_health_says_who_did_not_answer_and_why(pki, secure_service, tmp_path):
    config = plant_config(pki, tmp_path / "plant.json5", secure_service.endpoint, password="wrong")
    result = _health_command(config)
    assert result.returncode == 1
    assert result.stdout == ""
    assert re.search(rf"no controller service '{SERVICE_ID}' answered on wmr/ctl/{SERVICE_ID}/control within 3 s "
                     rf"\(endpoints tried: {re.escape(secure_service.endpoint)}; likely causes: the service is not "
                     r"running, a wrong endpoint, or its TLS certificate or credentials were refused\)", result.stderr)


# -- a configuration its user cannot read (docs/deployment.md §3) ----------------------------------

TOOLS = {
    # name: the command line before the configuration file
    "wmr-health": [sys.executable, "-m", "controller_service.health", "--service-id", SERVICE_ID, "--timeout", "1",
                   "--zenoh-config"],
    "wmr-cosim run": [sys.executable, "-m", "wmr_cosim", "run", SCENARIO, "--no-figures",
                      "--service-id", SERVICE_ID, "--control-timeout", "1", "--zenoh-config"],
}


def _unreadable_setup(pki, tmp_path, what: str):
    """deploy/plant.json5 and lab1-plant's certificate in ``tmp_path``, with ``what`` made unreadable;
    returns (the configuration, the file the message must name)."""
    certs = tmp_path / "etc"
    certs.mkdir()
    for name in ("lab1-plant.pem", "lab1-plant.key"):
        shutil.copy(pki.etc / name, certs / name)
    config = plant_config(pki, certs / "plant.json5", "tls/127.0.0.1:9", cert_dir=certs)
    if what == "the file":
        config.chmod(0)
        return config, config
    if what == "its directory":   # /etc/wmr 0750 root:wmr, seen by a user outside group wmr
        certs.chmod(0)
        return config, config
    key = certs / "lab1-plant.key"
    key.chmod(0)
    return config, key


@pytest.mark.parametrize("what", ["the file", "its directory", "the key it names"])
@pytest.mark.parametrize("tool", TOOLS)
def test_an_unreadable_configuration_is_named_not_a_traceback(pki, tmp_path, tool, what):
    config, named = _unreadable_setup(pki, tmp_path, what)
    command = [*TOOLS[tool], str(config)] + (["--out", str(tmp_path / "out")] if tool == "wmr-cosim run" else [])
    try:
        result = subprocess.run(unprivileged(command), capture_output=True, text=True, timeout=60, cwd=ROOT)
    finally:
        (tmp_path / "etc").chmod(0o700)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    assert f"{named}: cannot read: Permission denied" in result.stderr, result.stderr
    if what == "the key it names":   # which setting of which file named it
        assert f"(transport/link/tls/connect_private_key in {config})" in result.stderr, result.stderr


def test_the_service_names_its_unreadable_key(pki, tmp_path):
    etc = tmp_path / "etc"
    shutil.copytree(pki.etc, etc)
    config = installed_config("controller.json5", etc / "controller.json5", etc=etc)
    (etc / "controller.key").chmod(0)
    result = subprocess.run(unprivileged([sys.executable, "-m", "controller_service", "--service-id", SERVICE_ID,
                                          "--zenoh-config", str(config), "--listen", "tls/127.0.0.1:0"]),
                            capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert result.returncode == 2, result.stdout + result.stderr
    assert (f"{etc}/controller.key: cannot read: Permission denied "
            f"(transport/link/tls/listen_private_key in {config})") in result.stderr, result.stderr
