"""Issue 15 on the page, in Chromium: the trainee holding control sees the emergency-stop button and Esc stops
and disarms the rig, the surgery site's log naming the trainee (item 2); a crowd of observers is counted, not
listed (item 4: the session state names at most 20 observers; the page adds "… and N more observers")."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import pytest

from app.sessions.registry import LISTED_OBSERVERS
from tests.wsutil import join

pytestmark = pytest.mark.browser


def _open(browser: Any, url: str) -> Any:
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    page.goto(url)
    return page


def test_the_mover_can_emergency_stop_and_observers_are_counted(
    sites: Any, browser: Any, tmo: Callable[[float], float], wait: Any
) -> None:
    t = int(tmo(10) * 1000)
    o, s = sites.operation, sites.surgery
    inst = _open(browser, o.join_url("instructor") + "&name=Dr%20I")
    inst.wait_for_function("() => telecath.role === 'instructor' && telecath.hasControl === true", timeout=t)
    trainee = _open(browser, o.join_url("trainee") + "&name=Tess")
    trainee.wait_for_function("() => telecath.role === 'trainee' && telecath.session", timeout=t)
    with contextlib.ExitStack() as crowd:
        try:
            assert trainee.is_hidden("#estop")  # without control a trainee may not emergency-stop
            trainee_id = trainee.evaluate("() => telecath.participantId")
            inst.click(f"button[data-grant='{trainee_id}']")
            trainee.wait_for_function("() => telecath.hasControl === true", timeout=t)
            trainee.wait_for_selector("#estop", state="visible", timeout=t)
            wait(lambda: s.site.supervisor.armed, 5, "the rig armed")
            trainee.keyboard.press("Escape")
            wait(lambda: not s.site.supervisor.armed, 10, "the trainee's emergency stop to disarm the rig")
            ev = next(e for e in reversed(s.site.stops) if e.kind == "emergency_stop")
            assert "Tess" in ev.reason and "trainee" in ev.reason, ev.reason

            # More observers than the state lists: the page counts the rest.
            for i in range(LISTED_OBSERVERS + 3):
                c, _ = join(o.ws_url, o.tokens["observer"], f"obs{i}", tmo(5), max_queue=None)
                crowd.enter_context(c)
            inst.wait_for_function("() => (telecath.session.observers || 0) === 23", timeout=t)
            inst.wait_for_function(
                "() => document.querySelector('#participants').innerText.includes('… and 3 more observers')",
                timeout=t,
            )
            listed = inst.evaluate("() => telecath.session.participants.filter(p => p.role === 'observer').length")
            assert listed == LISTED_OBSERVERS
        finally:
            for p in (inst, trainee):
                p.context.close()
