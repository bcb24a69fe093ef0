"""Fixtures of the simulator tests (one phantom and one mesh per session: the mesh takes about a second)."""

from __future__ import annotations

import os

import pytest

from app.sim.phantom import VesselTree, default_phantom

TIMEOUT_FACTOR = float(os.environ.get("TELECATH_TEST_TIMEOUT_FACTOR", "1"))


@pytest.fixture(scope="session")
def tree() -> VesselTree:
    return default_phantom()
