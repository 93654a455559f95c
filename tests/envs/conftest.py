from typing import Any

import pytest

from .helpers import CASES


@pytest.fixture(params=sorted(CASES))
def case(request: pytest.FixtureRequest) -> tuple[str, dict[str, Any]]:
    """(id, kwargs) of every env flavour."""
    return CASES[request.param]
