"""Fixtures for the scene tests (the fakes and builders live in ``scene_fakes``)."""

from __future__ import annotations

import pytest

from tests.scene.scene_fakes import FakeSite, identity_hello


@pytest.fixture
def fake_site() -> FakeSite:
    return FakeSite(identity_hello())
