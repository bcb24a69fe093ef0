"""Master-handle controls in Chromium: the Gamepad API (a scripted pad) drives the catheter; Space stops it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

pytestmark = pytest.mark.browser

# A scripted gamepad (a fake, not a mock): the page polls navigator.getGamepads() every animation frame.
FAKE_PAD = """
window.__pad = {id: "scripted pad", index: 0, connected: true, mapping: "standard",
                axes: [0, 0, 0, 0], buttons: Array.from({length: 16}, () => ({pressed: false, value: 0}))};
navigator.getGamepads = () => [window.__pad];
"""


def _page_url(operation: Any) -> str:
    join = getattr(operation, "join_url", None)  # with sessions, the page needs an invitation
    return join() if callable(join) else operation.base_url + "/"


def test_gamepad_stick_inserts_and_space_stops(sites: Any, page: Any, tmo: Callable[[float], float]) -> None:
    t = int(tmo(10) * 1000)
    page.add_init_script(FAKE_PAD)
    page.goto(_page_url(sites.operation))
    page.wait_for_function("() => telecath.link === 'up' && telecath.tip !== null", timeout=t)
    assert page.evaluate("() => telecath.gamepad") == "scripted pad"
    depth0 = sites.surgery.site.world.truth()["depth_mm"]
    x0 = page.evaluate("() => telecath.tip[0]")

    page.evaluate("() => { window.__pad.axes[1] = -1; }")  # stick fully forward: insert
    page.wait_for_function(f"() => telecath.tip[0] > {x0 + 10}", timeout=t)
    assert page.evaluate("() => telecath.command.insert_mm_s") > 0
    page.evaluate("() => { window.__pad.axes[1] = 0; }")
    page.wait_for_function("() => telecath.command.insert_mm_s === 0", timeout=t)
    assert sites.surgery.site.world.truth()["depth_mm"] > depth0 + 2

    page.keyboard.press("Space")
    # The 'stop' event is broadcast by the surgery site when it applies the stop: it reached the manipulator.
    page.wait_for_function("() => telecath.events.some(e => e.startsWith('stop:'))", timeout=t)
    assert page.evaluate("() => telecath.stopsSent") == 1
    assert sites.surgery.site.world.update(0).commanded_insert_mm_s == 0
