"""Fixtures shared by stlfleet's tests."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from tests.support import PythonChild


@pytest.fixture
def spawn() -> Iterator[Callable[..., PythonChild]]:
    """Start ``python -c CODE ARGS…`` children; every one is killed at the end of the test."""
    children: list[PythonChild] = []

    def start(code: str, *args: str) -> PythonChild:
        child = PythonChild(code, *args)
        children.append(child)
        return child

    yield start
    for child in children:
        child.close()
