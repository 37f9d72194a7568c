"""Fixtures shared by the scenario runs of tests/sim."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.support import FleetQueue


@pytest.fixture(scope="session")
def ahead(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FleetQueue]:
    """Fleet runs computed ahead, in the background of the centralized run (see
    test_centralized_scenario), for the modules that judge them."""
    queue = FleetQueue(tmp_path_factory)
    yield queue
    queue.close()
