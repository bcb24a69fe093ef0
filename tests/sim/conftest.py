"""Fixtures of the simulator tests (one phantom and one mesh per session: the mesh takes about a second)."""

from __future__ import annotations

import pytest

from app.sim.phantom import VesselTree, default_phantom


@pytest.fixture(scope="session")
def tree() -> VesselTree:
    return default_phantom()
