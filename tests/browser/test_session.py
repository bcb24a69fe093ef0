"""Joining with invitation links in Chromium: the instructor hands control to a trainee, who then drives;
an observer's keys move nothing and are answered with a refusal."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

pytestmark = pytest.mark.browser


def _open(browser: Any, url: str) -> Any:
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    page.goto(url)
    return page


def test_hand_off_in_the_browser(sites: Any, browser: Any, tmo: Callable[[float], float], wait: Any) -> None:
    t = int(tmo(10) * 1000)
    o = sites.operation
    inst = _open(browser, o.join_url("instructor"))
    inst.wait_for_function("() => telecath.role === 'instructor' && telecath.hasControl === true", timeout=t)
    trainee = _open(browser, o.join_url("trainee"))
    trainee.wait_for_function("() => telecath.role === 'trainee' && telecath.session", timeout=t)
    observer = _open(browser, o.join_url("observer"))
    observer.wait_for_function("() => telecath.role === 'observer' && telecath.framesReceived > 3", timeout=t)
    try:
        # Everyone sees who is connected.
        inst.wait_for_function("() => telecath.session.participants.filter(p => p.connected).length === 3", timeout=t)
        assert "EMERGENCY STOP" in inst.inner_text("#session-actions")
        assert observer.is_hidden("#estop") and trainee.is_hidden("#take-control")

        # The observer's keys are refused by the server, not just hidden.
        depth0 = sites.surgery.site.world.truth()["depth_mm"]
        observer.keyboard.down("ArrowUp")
        observer.wait_for_function("() => telecath.errors.some(e => e.code === 'forbidden')", timeout=t)
        observer.keyboard.up("ArrowUp")
        assert sites.surgery.site.world.truth()["depth_mm"] == pytest.approx(depth0, abs=0.01)

        # Hand-off: the instructor gives control to the trainee, who drives.
        trainee_id = trainee.evaluate("() => telecath.participantId")
        inst.click(f"button[data-grant='{trainee_id}']")
        trainee.wait_for_function("() => telecath.hasControl === true", timeout=t)
        inst.wait_for_function("() => telecath.hasControl === false", timeout=t)
        trainee.keyboard.down("ArrowUp")
        wait(lambda: sites.surgery.site.world.truth()["depth_mm"] > depth0 + 2, 10, "the trainee's insert to move")
        trainee.keyboard.up("ArrowUp")
        assert "control" in inst.inner_text("#participants")
    finally:
        for p in (inst, trainee, observer):
            p.context.close()
