"""Fixtures of the experiment-runner tests."""

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def source_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A source-dataset cache shared by the tests of one session (smoke-size datasets are built once)."""
    return tmp_path_factory.mktemp("source-cache")
