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


def test_instructor_revokes_a_link_and_ends_the_session_on_the_page(
    sites: Any, browser: Any, tmo: Callable[[float], float], wait: Any
) -> None:
    """Issue 15, items 8 and 9: the page reads /api/views with its invitation as bearer (the dashboard link
    appears), and an instructor revokes the trainee link (the trainee is disconnected) and ends the session."""
    from app.sessions.registry import Unauthorized

    t = int(tmo(10) * 1000)
    o = sites.operation
    inst = _open(browser, o.join_url("instructor"))
    trainee = _open(browser, o.join_url("trainee"))
    try:
        inst.wait_for_function("() => telecath.role === 'instructor' && telecath.session", timeout=t)
        trainee.wait_for_function("() => telecath.role === 'trainee'", timeout=t)
        inst.wait_for_selector("#view-dashboard:not([hidden])", timeout=t)  # /api/views answered the page
        assert trainee.is_hidden("button[data-revoke='trainee']") and trainee.is_hidden("#end-session")
        inst.click("button[data-revoke='trainee']")
        admin = "document.getElementById('session-admin').textContent"
        inst.wait_for_function(f"() => /revoked the trainee link; 1 disconnected/.test({admin})", timeout=t)
        wait(
            lambda: not [p for p in o.site.participants.values() if p[0].role.value == "trainee"],
            10,
            "the trainee to go",
        )
        with pytest.raises(Unauthorized):
            o.site.sessions.registry.authenticate(o.tokens["trainee"])
        inst.click("#end-session")
        wait(lambda: not o.site.participants, 10, "everyone to be disconnected")
        assert o.site.sessions.registry.sessions() == []
    finally:
        for p in (inst, trainee):
            p.context.close()
