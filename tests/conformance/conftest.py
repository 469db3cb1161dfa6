"""Start a pool of two real controller service subprocesses for the conformance suite (stdlib and zenoh only)."""

from __future__ import annotations

import time

import pytest
import zenoh

from service_process import IDLE_TIMEOUT, ServiceProcess, write_pool_key
from wmr_client import PREFIX, Client, zenoh_config


@pytest.fixture(scope="module")
def pool_key(tmp_path_factory) -> str:
    return write_pool_key(str(tmp_path_factory.mktemp("pool") / "pool.key"))


@pytest.fixture(scope="module")
def service(pool_key):
    """The pool's first instance: the suite's clients open on it."""
    process = ServiceProcess("--idle-timeout", str(IDLE_TIMEOUT), pool_key=pool_key, instance_id="first")
    try:
        yield process
    finally:
        process.stop()


@pytest.fixture(scope="module")
def standby(service, pool_key):
    """A second instance of the same pool (same id, same key), connected to the first: where sessions move (§4.7)."""
    process = ServiceProcess("--idle-timeout", str(IDLE_TIMEOUT), "--connect", service.endpoint,
                             service_id=service.service_id, pool_key=pool_key, instance_id="second")
    try:
        yield process
    finally:
        process.stop()


@pytest.fixture(scope="module")
def zsession(service, standby):
    with zenoh.open(zenoh_config(service.endpoint, standby.endpoint)) as session:
        for instance in (service.instance_id, standby.instance_id):
            alive = f"{PREFIX}/{service.service_id}/i/{instance}/alive"   # §2: the instance's token, once it serves
            deadline = time.monotonic() + 10
            while not any(r.ok is not None for r in session.liveliness().get(alive, timeout=1.0)):
                assert time.monotonic() < deadline, f"no liveliness token on {alive}"
                time.sleep(0.05)
        yield session


@pytest.fixture()
def client(zsession, service):
    """A fresh client per test, on the first instance; its sessions' tokens go at the end."""
    c = Client(zsession, service.service_id, service.instance_id)
    yield c
    c.undeclare_tokens()
