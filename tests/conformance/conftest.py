"""Start a real controller service subprocess for the conformance suite (stdlib and zenoh only)."""

from __future__ import annotations

import time

import pytest
import zenoh

from service_process import IDLE_TIMEOUT, ServiceProcess
from wmr_client import PREFIX, Client, zenoh_config


@pytest.fixture(scope="module")
def service():
    process = ServiceProcess("--idle-timeout", str(IDLE_TIMEOUT))
    try:
        yield process
    finally:
        process.stop()


@pytest.fixture(scope="module")
def zsession(service):
    with zenoh.open(zenoh_config(service.endpoint)) as session:
        alive = f"{PREFIX}/{service.service_id}/alive"   # §2: the service's token, once it serves
        deadline = time.monotonic() + 10
        while not any(r.ok is not None for r in session.liveliness().get(alive, timeout=1.0)):
            assert time.monotonic() < deadline, f"no liveliness token on {alive}"
            time.sleep(0.05)
        yield session


@pytest.fixture()
def client(zsession, service):
    """A fresh client per test; its sessions' tokens go at the end."""
    c = Client(zsession, service.service_id)
    yield c
    c.undeclare_tokens()
