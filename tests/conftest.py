"""Fixtures shared by several test modules. A test that needs a service starts it here."""

from __future__ import annotations

import pytest

from _zenoh_helpers import client_config, running_service
from orchestration.links import open_zenoh_session


@pytest.fixture(scope="module")
def service():
    """A controller service subprocess on a free loopback port, for one test module."""
    with running_service() as embedded:
        yield embedded


@pytest.fixture(scope="module")
def zsession(service):
    """A Zenoh session connected to the module's service."""
    with open_zenoh_session(client_config(service.endpoint)) as session:
        yield session


@pytest.fixture(scope="module")
def private_fmu_cache(tmp_path_factory):
    """Build the FMU into a private cache, so a module's build tests never touch ~/.cache."""
    path = tmp_path_factory.mktemp("wmr-cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("WMR_COSIM_CACHE", str(path))
        yield path


@pytest.fixture
def embedded_started(monkeypatch):
    """Every EmbeddedService a run starts (it still starts; the test checks the list)."""
    from orchestration.links import EmbeddedService, connection

    started: list[EmbeddedService] = []

    class Recorded(EmbeddedService):
        def start(self):
            started.append(self)
            return super().start()

    monkeypatch.setattr(connection, "EmbeddedService", Recorded)
    return started
