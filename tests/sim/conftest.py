"""Fixtures shared by the scenario runs of tests/sim."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.support import FleetQueue, ModuleRuns


@pytest.fixture(scope="session")
def ahead(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FleetQueue]:
    """Fleet runs computed ahead, in the background of the centralized run (see
    test_centralized_scenario), for the modules that judge them."""
    queue = FleetQueue(tmp_path_factory)
    yield queue
    queue.close()


@pytest.fixture(scope="module")
def runs(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory, ahead: FleetQueue
) -> Iterator[ModuleRuns]:
    """The scenario runs of one module (its ``run`` fixture computes each once)."""
    r = ModuleRuns(request, tmp_path_factory, ahead)
    yield r
    r.close()
