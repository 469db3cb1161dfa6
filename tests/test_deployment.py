"""The secure deployment of docs/deployment.md, followed step by step with the shipped files.

The module runs the walk-through's certificate and configuration steps with ``deploy/make-certs.sh``
on a directory per machine, installs ``deploy/controller.json5`` (mutual TLS, user/password,
access control) with the test's paths and runs ``wmr-controller`` on a ``tls/127.0.0.1`` endpoint
with the systemd unit's environment (its ``RUST_LOG``). Plant machines use ``deploy/plant.json5``:
the lab's client runs a co-simulation; each refused client differs from it in one thing only
(its certificate's CA, no certificate, its password, its name outside the access rules, the
name it connects by), so each refusal is that layer's doing, and the service's log carries the
line docs/deployment.md §5 promises for it.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import time

import pytest
import zenoh

from _deployment import (DEPLOY, ROOT, SERVICE_ID, deployed_service, doc_blocks, doc_table,
                         installed_config, log_pattern, make_certs, make_pki, plant_config, unit_environment,
                         unprivileged)
from _zenoh_helpers import reference, wait_until
from controller_service.protocol import SessionCipher, encode_measurement, session_tag
from controller_service.robot import RobotGeometry
from controller_service.zenoh_config import make_config
from orchestration.links import ControllerTimeout, ZenohLink, open_zenoh_session

#: The refusal of a run no service answers.
REFUSED = (rf"no controller service (?:'{SERVICE_ID}' )?answered on wmr/ctl/{SERVICE_ID}/control "
           r"within \d+(\.\d+)? s")
#: What ``wmr-cosim run`` says then: the service, the endpoints tried and the likely causes.
REFUSED_RUN = (rf"no controller service '{SERVICE_ID}' answered on wmr/ctl/{SERVICE_ID}/control within 2 s "
               r"\(endpoints tried: {endpoint}; likely causes: the service is not running, a wrong endpoint, "
               r"or its TLS certificate or credentials were refused\)")
SCENARIO = str(ROOT / "scenarios" / "paper_c1.toml")
REMOTE = zenoh.Locality.REMOTE   # a subscriber that does not see its own session's puts
START = (-2.0, -1.0, math.atan(math.pi), 0.0)
ANSI = "\x1b["
#: docs/deployment.md §5: the service's log lines at every start, and for each refused client.
START_LINES = doc_table("5.", "start")
REFUSAL_LINES = doc_table("5.", "client")
#: The refused client of §5 that the certificate's name refuses; it needs its own service.
MISNAMED = "controller certificate without the name or address the plant connects to"


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("pki"))


def _service(pki, directory, replace=None):
    """deploy/controller.json5 installed as §3 says (with ``replace`` applied), run as the unit runs it."""
    config = installed_config("controller.json5", directory / "controller.json5", etc=pki.etc, replace=replace)
    return deployed_service(config, env=unit_environment())


@pytest.fixture(scope="module")
def secure_service(pki, tmp_path_factory):
    """deploy/controller.json5, installed as docs/deployment.md §3 says, serving id ``lab``."""
    with _service(pki, tmp_path_factory.mktemp("svc")) as service:
        yield service


@pytest.fixture(scope="module")
def misnamed_service(pki, tmp_path_factory):
    """The same service with a certificate for DNS:controller.lab.example alone (§2's command as
    written), which the plant machines reach by 127.0.0.1."""
    replace = {f"{pki.etc}/controller.pem": f"{pki.etc}/byname.pem",
               f"{pki.etc}/controller.key": f"{pki.etc}/byname.key"}
    with _service(pki, tmp_path_factory.mktemp("misnamed"), replace) as service:
        yield service


def _run(config, out, *extra: str) -> subprocess.CompletedProcess:
    """``wmr-cosim run`` of a short scenario against the deployed service, as a plant machine runs it."""
    command = [sys.executable, "-m", "wmr_cosim", "run", SCENARIO, "--out", str(out), "--no-figures",
               "--set", "simulation.duration=0.2", "--zenoh-config", str(config), "--service-id", SERVICE_ID,
               *extra]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=ROOT)


CLIENTS = {
    # name (a refused one's as in the §5 table): (plant_config keyword arguments, expected to run)
    "lab certificate and password": (dict(), True),
    "certificate from another CA": (dict(cert_dir="other"), False),
    "no certificate": (dict(certificate=False), False),
    "wrong password": (dict(password="not-the-password"), False),
    "outside the access rules": (dict(plant="lab2-plant"), False),
}


def test_the_log_table_has_a_row_for_each_refused_client():
    assert set(REFUSAL_LINES) == {name for name, (_, runs) in CLIENTS.items() if not runs} | {MISNAMED}


def _assert_refused(result, service, since: int, client: str) -> None:
    """The run exited 3 naming the service and endpoint, and the service logged §5's line for ``client``."""
    assert result.returncode == 3, result.stdout + result.stderr
    assert re.search(REFUSED_RUN.format(endpoint=re.escape(service.endpoint)), result.stderr), result.stderr
    pattern = log_pattern(REFUSAL_LINES[client])
    assert wait_until(lambda: service.logged(pattern, since), timeout=5.0), \
        f"no {pattern.pattern!r} in the service's log:\n" + "\n".join(service.lines[since:])
    assert not any(ANSI in line for line in service.lines), "colour codes in the service's log"


@pytest.mark.parametrize("kwargs, runs", CLIENTS.values(), ids=CLIENTS.keys())
def test_only_the_labs_plant_machine_runs_a_cosimulation(pki, secure_service, tmp_path, request, kwargs, runs):
    if kwargs.get("cert_dir") == "other":
        kwargs = {**kwargs, "cert_dir": pki.other}
    config = plant_config(pki, tmp_path / "plant.json5", secure_service.endpoint, **kwargs)
    since = len(secure_service.lines)
    result = _run(config, tmp_path / "out", "--control-timeout", "2")
    if runs:
        assert result.returncode == 0, result.stdout + result.stderr + secure_service.log()
        metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
        assert metrics["status"] == "ok" and metrics["steps"] == 200
        # The deployed service answered, not an embedded one.
        assert f"controller: deployed service '{SERVICE_ID}' answered on {secure_service.endpoint}" in result.stdout
        assert metrics["service"]["id"] == SERVICE_ID and metrics["service"]["embedded"] is False
    else:
        _assert_refused(result, secure_service, since, request.node.callspec.id)
        assert not (tmp_path / "out" / "timeseries.csv").exists() or metrics_status(tmp_path) != "ok"


def test_every_start_logs_the_lines_of_the_table(secure_service):
    lines = secure_service.lines
    start = lines[:next(i for i, line in enumerate(lines) if "wmr-controller ready" in line)]
    for what, line in START_LINES.items():
        assert any(log_pattern(line).search(logged) for logged in start), \
            f"{what}: no {line!r} before the ready line:\n" + "\n".join(start)


def test_a_controller_certificate_without_the_plants_name_is_refused_and_the_plant_says_which(
        pki, misnamed_service, tmp_path):
    config = plant_config(pki, tmp_path / "plant.json5", misnamed_service.endpoint)
    since = len(misnamed_service.lines)
    _assert_refused(_run(config, tmp_path / "out", "--control-timeout", "2"), misnamed_service, since, MISNAMED)
    # What §5 tells the plant machine to run, and what it prints
    result = subprocess.run([sys.executable, "-m", "controller_service.health", "--service-id", SERVICE_ID,
                             "--zenoh-config", str(config), "--control-timeout", "2"],
                            env={**os.environ, "RUST_LOG": "zenoh::net::runtime::orchestrator=debug"},
                            capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert result.returncode == 1, result.stderr
    assert ('invalid peer certificate: certificate not valid for name "127.0.0.1"; certificate is only valid for '
            'DnsName("controller.lab.example")') in result.stdout, result.stdout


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
    target = link.keys.meas if key == "exact" else f"wmr/ctl/{SERVICE_ID}/i/*/slot/*/meas"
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
    assert isinstance(document["open_sessions"], int)
    (instance,) = document["instances"].values()   # the pool's one instance, its own health
    assert instance["uptime_s"] > 0 and instance["service"] == SERVICE_ID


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
    "wmr-health": [sys.executable, "-m", "controller_service.health", "--service-id", SERVICE_ID,
                   "--control-timeout", "1", "--zenoh-config"],
    "wmr-cosim run": [sys.executable, "-m", "wmr_cosim", "run", SCENARIO, "--no-figures",
                      "--service-id", SERVICE_ID, "--control-timeout", "1", "--zenoh-config"],
}


def _unreadable_setup(pki, tmp_path, what: str):
    """deploy/plant.json5 and lab1-plant's certificate in ``tmp_path``, with ``what`` made unreadable;
    returns (the configuration, the file the message must name)."""
    certs = tmp_path / "etc"
    certs.mkdir()
    for name in ("lab1-plant.pem", "lab1-plant.key"):
        shutil.copy(pki.plant / name, certs / name)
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


# -- certificates: each machine's key stays where it was made (docs/deployment.md §2) --------------

def test_each_private_key_stays_on_the_machine_that_made_it(pki):
    assert sorted(path.name for path in pki.ca.glob("*.key")) == ["ca.key"]
    assert sorted(path.name for path in pki.etc.glob("*.key")) == ["byname.key", "controller.key"]
    assert sorted(path.name for path in pki.plant.glob("*.key")) == ["lab1-plant.key", "lab2-plant.key"]
    for key in (*pki.ca.glob("*.key"), *pki.etc.glob("*.key"), *pki.plant.glob("*.key")):
        assert key.stat().st_mode & 0o007 == 0, f"{key}: readable by others"   # controller.key: group wmr


def test_csr_prints_the_fingerprint_that_sign_shows_and_refuses_to_replace_a_key(pki, tmp_path):
    made = make_certs("csr", tmp_path, "lab3-plant")
    fingerprint = re.search(r"lab3-plant\.csr \(public key sha256 ([0-9a-f]{64})\); .*lab3-plant\.key stays here",
                            made.stdout)
    assert fingerprint, made.stdout
    signed = make_certs("sign", tmp_path / "ca", str(tmp_path / "lab3-plant.csr"), check=False)
    assert signed.returncode == 2 and "expected 'make-certs.sh ca" in signed.stderr, signed.stderr
    shutil.copytree(pki.ca, tmp_path / "ca", ignore=shutil.ignore_patterns("*.csr", "*.pem"), dirs_exist_ok=True)
    shutil.copy(pki.ca / "ca.pem", tmp_path / "ca")
    signed = make_certs("sign", tmp_path / "ca", str(tmp_path / "lab3-plant.csr"))
    shown = f"signing {tmp_path}/lab3-plant.csr: CN=lab3-plant, public key sha256 {fingerprint.group(1)}"
    assert shown in signed.stderr, signed.stderr
    assert (tmp_path / "ca" / "lab3-plant.pem").is_file()
    again = make_certs("csr", tmp_path, "lab3-plant", check=False)
    assert again.returncode == 2
    assert f"{tmp_path}/lab3-plant.key: exists, expected no key of that name" in again.stderr, again.stderr


@pytest.mark.parametrize("content, message", [
    ("lab1-plant", "its common name is 'lab1-plant', expected 'renamed' (the file's name)"),
    ("garbage", "not a certificate request signed by its own key"),
])
def test_sign_refuses_a_request_it_cannot_vouch_for(pki, tmp_path, content, message):
    csr = tmp_path / "renamed.csr"
    if content == "garbage":
        csr.write_text("-----BEGIN CERTIFICATE REQUEST-----\nAAAA\n-----END CERTIFICATE REQUEST-----\n")
    else:
        shutil.copy(pki.plant / "lab1-plant.csr", csr)
    result = make_certs("sign", pki.ca, str(csr), check=False)
    assert result.returncode == 2
    assert f"make-certs.sh: {csr}: {message}" in result.stderr, result.stderr
    assert not (pki.ca / "renamed.pem").exists()


# -- access rules: one subject per plant machine (docs/deployment.md §3) -----------------------------

LAB1_SUBJECT = '{ id: "lab1-plant", cert_common_names: ["lab1-plant"], usernames: ["lab1-plant"] },'
LAYOUTS = {
    # name: (the subjects, the policy's subjects, lab1-plant's certificate with lab2-plant's password admitted)
    "one subject per machine": (LAB1_SUBJECT + '\n{ id: "lab2-plant", cert_common_names: ["lab2-plant"], '
                                'usernames: ["lab2-plant"] },', '["lab1-plant", "lab2-plant"]', False),
    "both machines in one subject": ('{ id: "lab1-plant", cert_common_names: ["lab1-plant", "lab2-plant"], '
                                     'usernames: ["lab1-plant", "lab2-plant"] },', '["lab1-plant"]', True),
}


def _health_of(config, timeout: float = 2.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "controller_service.health", "--service-id", SERVICE_ID,
                           "--zenoh-config", str(config), "--control-timeout", str(timeout)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)


@pytest.mark.parametrize("subjects, policy, admitted", LAYOUTS.values(), ids=LAYOUTS.keys())
def test_a_certificate_is_bound_to_its_user_only_by_a_subject_of_its_own(pki, tmp_path, subjects, policy,
                                                                         admitted):
    replace = {LAB1_SUBJECT: subjects, 'subjects: ["lab1-plant"] }': f"subjects: {policy} }}"}
    with _service(pki, tmp_path, replace) as service:
        own = _health_of(plant_config(pki, tmp_path / "lab2.json5", service.endpoint, plant="lab2-plant"))
        mixed = _health_of(plant_config(pki, tmp_path / "mixed.json5", service.endpoint, user="lab2-plant"))
    assert own.returncode == 0, own.stderr   # lab2-plant itself is let in: the rules do admit it
    assert mixed.returncode == (0 if admitted else 1), mixed.stdout + mixed.stderr


# -- revoking a plant machine (docs/deployment.md §6) ---------------------------------------------

def test_a_revoked_plant_machine_is_refused(pki, tmp_path):
    etc = tmp_path / "etc"
    shutil.copytree(pki.etc, etc)
    credentials = etc / "credentials.txt"
    lines = credentials.read_text(encoding="utf-8").splitlines(keepends=True)
    credentials.write_text("".join(line for line in lines if not line.startswith("lab1-plant:")), encoding="utf-8")
    # the last machine of the rules: no subject, no policy left
    text = (DEPLOY / "controller.json5").read_text(encoding="utf-8")
    subjects = text[text.index("    subjects: ["):text.index("  },\n}")]
    config = installed_config("controller.json5", etc / "controller.json5", etc=etc,
                              replace={subjects: "    subjects: [],\n    policies: [],\n"})
    with deployed_service(config, env=unit_environment()) as service:
        since = len(service.lines)
        config = plant_config(pki, tmp_path / "plant.json5", service.endpoint, password=pki.password("lab1-plant"))
        result = _run(config, tmp_path / "out", "--control-timeout", "2")
        assert result.returncode == 3, result.stdout + result.stderr
        assert wait_until(lambda: service.logged(log_pattern("UsrPwd extension - Recv OpenSyn. Invalid user."), since),
                          timeout=5.0), service.log()


# -- the password typed per run (docs/deployment.md §6) ---------------------------------------------

def test_a_run_with_the_password_typed_in_and_not_stored(pki, secure_service, tmp_path):
    (block,) = doc_blocks("6.", re.compile(r"^# per run, on the plant machine$"))
    template = plant_config(pki, tmp_path / "plant.json5", secure_service.endpoint, password="CHANGE-ME")
    script = "\n".join(block).replace("/etc/wmr/plant.json5", str(template)).replace("/opt/wmr-cosim", str(ROOT))
    script = script.replace("~/results/lab", str(tmp_path / "out")).replace(
        "wmr-cosim run", f"{sys.executable} -m wmr_cosim run --no-figures --set simulation.duration=0.2")
    result = subprocess.run(["bash", "-eu", "-c", script], input=pki.password("lab1-plant") + "\n",
                            capture_output=True, text=True, timeout=120, cwd=ROOT,
                            env={**os.environ, "TMPDIR": str(tmp_path)})
    assert result.returncode == 0, result.stdout + result.stderr
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["status"] == "ok"
    assert "CHANGE-ME" in template.read_text()   # the stored file never held the password
    assert sorted(path.name for path in tmp_path.glob("tmp.*")) == []   # the copy is gone
