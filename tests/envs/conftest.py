"""Fixtures of the env tests (this directory is not a package: see envs_testing.py)."""

from typing import Any

import pytest
from envs_testing import CASES


@pytest.fixture(params=sorted(CASES))
def case(request: pytest.FixtureRequest) -> tuple[str, dict[str, Any]]:
    """(id, kwargs) of every env flavour."""
    return CASES[request.param]
