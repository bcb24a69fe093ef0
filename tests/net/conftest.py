"""Fixtures of the net tests: timeouts scaled by TELECATH_TEST_TIMEOUT_FACTOR."""

from __future__ import annotations

import os
from collections.abc import Callable

import pytest

FACTOR = float(os.environ.get("TELECATH_TEST_TIMEOUT_FACTOR", "1"))


@pytest.fixture
def tmo() -> Callable[[float], float]:
    """``tmo(seconds)``: a timeout scaled by TELECATH_TEST_TIMEOUT_FACTOR."""
    return lambda seconds: seconds * FACTOR
